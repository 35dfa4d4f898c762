"""The demo end to end on the tiny town and training preset; the top-down match map."""
import json

import numpy as np
import pytest

from minkunext.evaluation.match_map import match_segments
from minkunext.evaluation.recall import evaluate_descriptors


def _sets():
    """Two runs along a line, 5 places 20 m apart; run 1's queries are run 0's places shifted."""
    db, q = [], []
    for r in range(2):
        d = {k: {"query": f"r{r}/{k}.bin", "northing": 20.0 * k, "easting": 1.0 * r}
             for k in range(5)}
        db.append(d)
        q.append({k: {**v, 1 - r: [k]} for k, v in d.items()})
    return db, q


def test_match_segments_follow_the_nearest_descriptor():
    db, q = _sets()
    rng = np.random.default_rng(0)
    base = rng.normal(size=(5, 8))
    swapped = base[[1, 0, 2, 3, 4]]  # places 0 and 1 of run 1 look like each other's
    desc = [base, swapped]
    r = evaluate_descriptors(db, q, desc, desc, num_neighbours=3)
    seg = match_segments(db, q, r["hits"])
    n = len(seg["correct"])
    assert n == 10  # 5 queries of each run against the other
    assert seg["correct"].sum() == 6  # the swapped pair is wrong in both directions
    np.testing.assert_array_equal(seg["correct"], np.array(r["hits"]["rank"]) == 0)
    for qxy, mxy, ok in zip(seg["query"], seg["match"], seg["correct"]):
        assert (abs(qxy[0] - mxy[0]) < 1e-9) == ok  # a correct match is at the query's place
        assert abs(qxy[1] - mxy[1]) == 1.0  # always a submap of the other run
    wrong = seg["query"][~seg["correct"]][:, 0]
    assert sorted(wrong) == [0.0, 0.0, 20.0, 20.0]


def test_match_segments_refuse_hits_without_top1():
    db, q = _sets()
    desc = [np.eye(5, 8), np.eye(5, 8)]
    hits = evaluate_descriptors(db, q, desc, desc, num_neighbours=2)["hits"]
    del hits["top1"]
    with pytest.raises(ValueError, match="top-1"):
        match_segments(db, q, hits)


def test_demo_runs_end_to_end_and_reuses_its_work(tmp_path):
    pytest.importorskip("embreex")
    from minkunext.demo import run_demo
    lines = []
    cell = ["quantization_size=0.02"]  # not the default: both networks must use it
    r = run_demo(tmp_path, preset="tiny", seed=0, config="tiny", overrides=cell,
                 say=lines.append)
    assert r["status"] == "completed"
    res = json.loads((tmp_path / "results" / "results.json").read_text())
    names = list(res["methods"])
    assert len(names) == 4 and any("trained" in n and "untrained" not in n for n in names)
    made_by = res["provenance"]["methods"]
    nets = [n for n in names if n.lower().startswith("minkunext")]  # trained, untrained
    assert len(nets) == 2
    for n in nets:
        assert made_by[n]["contract"]["quantization_size"] == 0.02, n
    for m in res["methods"].values():
        assert m["ar@1"] == pytest.approx(m["recall_at_n"][0])
        assert len(m["recall_at_n"]) == 25
    trained = next(n for n in names if "trained (" in n)
    ranks = np.array(r["methods"][trained]["hits"]["rank"])
    assert any(f"top-1 map: {int((ranks == 0).sum())} correct, {int((ranks != 0).sum())} wrong"
               in line for line in lines)
    png = (tmp_path / "results" / "matches.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "train" / "model.pth").is_file()
    again = []
    r2 = run_demo(tmp_path, preset="tiny", seed=0, config="tiny", overrides=cell,
                  say=again.append)
    assert any("using the town already generated" in s for s in again)
    assert any("using the model already trained" in s for s in again)
    assert r2["methods"][trained]["ar@1"] == r["methods"][trained]["ar@1"]
