"""Benchmark layout, evaluation sets, training tuples, restricted pickles and the recall protocol."""
import pickle
from pathlib import Path

import numpy as np
import pytest

from minkunext.data.pnv import (AREAS, Area, TrainingSet, build_evaluation_sets,
                                build_training_tuples, export_pointnetvlad_pickle,
                                import_training_pickle, load_evaluation_sets, read_locations,
                                read_submap, save_evaluation_sets, write_locations, write_submap)
from minkunext.data.pnv.layout import Locations
from minkunext.data.safe_pickle import safe_load
from minkunext.evaluation import brute_force_search, evaluate_descriptors

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "pnv_eval_metadata"
needs_shared = pytest.mark.skipif(not SHARED.is_dir(), reason="../shared/data absent")


def _rebuild_root(tmp_path, db_sets, area):
    """Location CSVs + empty .bin placeholders from published database sets."""
    for d in db_sets:
        rows = [d[k] for k in sorted(d)]
        run_dir = tmp_path / Path(rows[0]["query"]).parent.parent
        stamps = [Path(r["query"]).stem for r in rows]
        write_locations(run_dir / area.test_csv, Locations(
            stamps, np.array([r["northing"] for r in rows]), np.array([r["easting"] for r in rows])))
        (run_dir / area.test_dir).mkdir(parents=True, exist_ok=True)
        for r in rows:
            (tmp_path / r["query"]).touch()


@needs_shared
@pytest.mark.shared_data
@pytest.mark.parametrize("area", ["oxford", "business", "residential"])
def test_evaluation_sets_reproduce_published(tmp_path, area):
    db_pub, q_pub = load_evaluation_sets(SHARED / f"{area}_evaluation_database.pickle",
                                         SHARED / f"{area}_evaluation_query.pickle")
    _rebuild_root(tmp_path, db_pub, AREAS[area])
    db, q = build_evaluation_sets(tmp_path, area)
    assert len(db) == len(db_pub) and len(q) == len(q_pub)
    assert db == db_pub
    for ours, pub in zip(q, q_pub):
        assert sorted(ours) == sorted(pub)
        for k in pub:
            a, b = ours[k], pub[k]
            assert a["query"] == b["query"] and a["northing"] == b["northing"]
            assert {r for r in a if isinstance(r, int)} == {r for r in b if isinstance(r, int)}
            for r in b:
                if isinstance(r, int):
                    assert sorted(a[r]) == sorted(b[r]), (k, r)
    if area == "oxford":
        assert sum(map(len, db)) == 9492 and sum(map(len, q)) == 3030
    # descriptors = positions: Recall@1 = 100 %
    dd = [np.array([[v["northing"], v["easting"]] for _, v in sorted(x.items())]) - [5.7e6, 6.2e5]
          for x in db]
    qd = [np.array([[v["northing"], v["easting"]] for _, v in sorted(x.items())]).reshape(-1, 2)
          - [5.7e6, 6.2e5] for x in q]
    res = evaluate_descriptors(db, q, dd, qd)
    assert res["ar@1"] == 100.0 and res["ar@1%"] == 100.0


def _toy_sets(rng, runs=4, n=40):
    db, q, dd, qd = [], [], [], []
    pos = rng.uniform(0, 300, (n, 2))
    for r in range(runs):
        p = pos + rng.normal(0, 3, pos.shape)
        db.append({i: {"query": f"r{r}/{i}.bin", "northing": p[i, 0], "easting": p[i, 1]}
                   for i in range(n)})
        dd.append(p + rng.normal(0, 8, p.shape))
    for j in range(runs):
        qs = {}
        for i in range(0, n, 2):
            e = dict(db[j][i])
            for r in range(runs):
                if r != j:
                    d = np.hypot(*(np.array([[v["northing"], v["easting"]] for v in db[r].values()])
                                   - [e["northing"], e["easting"]]).T)
                    e[r] = np.nonzero(d <= 25)[0].tolist()
            qs[len(qs)] = e
        q.append(qs)
        qd.append(dd[j][::2] + rng.normal(0, 5, (len(qs), 2)))
    return db, q, dd, qd


def _naive_protocol(db, q, dd, qd):
    """A direct transcription of the published loop (for comparison)."""
    recall_sum, opr_sum, pairs = np.zeros(25), 0.0, 0
    for m in range(len(db)):
        for n in range(len(q)):
            if m == n:
                continue
            thr = max(int(round(len(dd[m]) / 100.0)), 1)
            rec, evaluated, one = np.zeros(25), 0, 0
            for i in range(len(qd[n])):
                true = q[n][i][m]
                if not true:
                    continue
                evaluated += 1
                d = ((dd[m] - qd[n][i]) ** 2).sum(1)
                idx = np.argsort(d, kind="stable")[:25]
                for j, v in enumerate(idx):
                    if v in true:
                        rec[j] += 1
                        break
                if set(idx[:thr]) & set(true):
                    one += 1
            if evaluated:
                recall_sum += np.cumsum(rec) / evaluated * 100
                opr_sum += one / evaluated * 100
                pairs += 1
    return recall_sum / pairs, opr_sum / pairs, pairs


def test_recall_matches_naive_loop(rng):
    db, q, dd, qd = _toy_sets(rng)
    res = evaluate_descriptors(db, q, dd, qd)
    ref = evaluate_descriptors(db, q, dd, qd, search=brute_force_search)
    rec, opr, pairs = _naive_protocol(db, q, dd, qd)
    assert np.allclose(res["recall_at_n"], rec) and np.allclose(ref["recall_at_n"], rec)
    assert np.isclose(res["ar@1%"], opr) and res["num_pairs"] == pairs == 12
    assert 0 < res["ar@1"] < 100  # noisy descriptors: neither trivial nor broken
    assert len(res["recall_at_n"]) == 25 and res["recall_at_n"][-1] >= res["ar@1"]


def test_recall_bad_input(rng):
    db, q, dd, qd = _toy_sets(rng)
    with pytest.raises(ValueError, match=r"database_descriptors\[1\]"):
        evaluate_descriptors(db, q, [dd[0], dd[1][:3], dd[2], dd[3]], qd)


def _toy_area(root, runs=3, per_run=30, seed=0):
    """A small Oxford-like area (test and training folders) under ``root``; the submap of track
    place i has the same content in every run (so identical descriptors mean the same place)."""
    rng = np.random.default_rng(seed)
    content = [np.random.default_rng([seed, i]).uniform(-1, 1, (4096, 3)) for i in range(per_run)]
    area = Area(name="toy", folder="toy", test_runs=None, test_dir="test", test_csv="test.csv",
                train_dir="train", train_csv="train.csv", test_centres=((100.0, 100.0),),
                test_half_size=60.0, drop_last_train_run=True)
    track = np.stack([np.linspace(0, 300, per_run), np.full(per_run, 100.0)], 1)
    for r in range(runs):
        for sub, csvname in (("test", "test.csv"), ("train", "train.csv")):
            p = track + rng.normal(0, 2, track.shape)
            stamps = [str(1000 * r + i) for i in range(per_run)]
            write_locations(root / "toy" / f"run{r}" / csvname, Locations(stamps, p[:, 0], p[:, 1]))
            for i, s in enumerate(stamps):
                write_submap(root / "toy" / f"run{r}" / sub / f"{s}.bin", content[i])
    return area


def test_toy_area_sets_and_tuples(tmp_path):
    area = _toy_area(tmp_path)
    db, q = build_evaluation_sets(tmp_path, area)
    assert [len(d) for d in db] == [30, 30, 30]
    assert all(0 < len(x) < 30 for x in q)
    for qs in q:
        for e in qs.values():
            assert abs(e["northing"] - 100) < 60
    out_db, out_q = save_evaluation_sets(db, q, tmp_path / "sets", "toy")
    assert load_evaluation_sets(out_db, out_q) == (db, q)
    from minkunext.data.pnv.tuples import area_training_tuples
    ts = area_training_tuples(tmp_path, area)
    assert len(ts) > 0 and all(not p.startswith("toy/run2/") for p in ts.paths)  # last run dropped
    for i in range(len(ts)):
        d = np.hypot(*(ts.positions - ts.positions[i]).T)
        assert sorted(ts.positives(i)) == sorted(set(np.nonzero(d <= 10)[0]) - {i})
        assert sorted(ts.non_negatives(i)) == sorted(np.nonzero(d <= 50)[0])
    keep = np.random.default_rng(1).permutation(len(ts))[: len(ts) // 2]
    sub = ts.subset(keep)  # the same tuples, computed again on the kept submaps alone
    assert sub.paths == [ts.paths[i] for i in keep]
    for j in range(len(sub)):
        d = np.hypot(*(sub.positions - sub.positions[j]).T)
        assert list(sub.positives(j)) == sorted(set(np.nonzero(d <= 10)[0]) - {j})
        assert list(sub.non_negatives(j)) == list(np.nonzero(d <= 50)[0])
    with pytest.raises(ValueError, match="repeated"):
        ts.subset([0, 0])
    with pytest.raises(ValueError, match="indices must lie"):
        ts.subset([len(ts)])
    ts.save(tmp_path / "t.npz")
    again = TrainingSet.load(tmp_path / "t.npz")
    assert again.paths == ts.paths and np.array_equal(again.pos_indices, ts.pos_indices)
    export_pointnetvlad_pickle(ts, tmp_path / "pnv.pickle")
    back = import_training_pickle(tmp_path / "pnv.pickle")
    assert np.array_equal(back.nn_indices, ts.nn_indices) and back.paths == ts.paths


def test_minkloc_training_tuple_pickle(tmp_path):
    # a MinkLoc-style pickle refers to its own TrainingTuple class; we rebuild it from attributes
    import sys
    import types
    mod = types.ModuleType("datasets_base_fake")

    class FakeTuple:  # stands in for datasets.base_datasets.TrainingTuple
        def __init__(self, **kw):
            self.__dict__.update(kw)
    FakeTuple.__module__ = mod.__name__
    FakeTuple.__qualname__ = FakeTuple.__name__ = "TrainingTuple"
    mod.TrainingTuple = FakeTuple
    sys.modules[mod.__name__] = mod
    try:
        recs = {i: FakeTuple(id=i, timestamp=100 + i, rel_scan_filepath=f"a/{i}.bin",
                             positives=np.array([1 - i]), non_negatives=np.array([0, 1]),
                             position=np.array([1.0 * i, 2.0])) for i in range(2)}
        (tmp_path / "ml.pickle").write_bytes(pickle.dumps(recs))
    finally:
        del sys.modules[mod.__name__]
    ts = import_training_pickle(tmp_path / "ml.pickle")
    assert ts.paths == ["a/0.bin", "a/1.bin"] and ts.positives(0).tolist() == [1]


def test_restricted_unpickler_refuses_code(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("owned",))
    (tmp_path / "evil.pickle").write_bytes(pickle.dumps([Evil()]))
    with pytest.raises(ValueError, match="evil.pickle.*builtins.print"):
        safe_load(tmp_path / "evil.pickle")
    with pytest.raises(ValueError, match="evil.pickle"):
        load_evaluation_sets(tmp_path / "evil.pickle", tmp_path / "evil.pickle")
    # a training pickle may name TrainingTuple (from any module) and nothing else
    import sys
    import types
    mod = types.ModuleType("some_fake_mod")

    class Other:
        pass
    Other.__module__, Other.__qualname__ = mod.__name__, "Other"
    mod.Other = Other
    sys.modules[mod.__name__] = mod
    try:
        (tmp_path / "other.pickle").write_bytes(pickle.dumps({0: Other()}))
    finally:
        del sys.modules[mod.__name__]
    with pytest.raises(ValueError, match="other.pickle.*some_fake_mod.Other"):
        import_training_pickle(tmp_path / "other.pickle")


def test_layout_bad_input(tmp_path):
    (tmp_path / "a.bin").write_bytes(b"\0" * 25)
    with pytest.raises(ValueError, match="a.bin: 25 bytes is not a multiple of 24"):
        read_submap(tmp_path / "a.bin")
    write_submap(tmp_path / "b.bin", np.zeros((10, 3)))
    with pytest.raises(ValueError, match="b.bin: 10 points, expected 4096"):
        read_submap(tmp_path / "b.bin")
    (tmp_path / "empty.bin").write_bytes(b"")
    with pytest.raises(ValueError, match=r"empty.bin: empty file \(0 bytes\)"):
        read_submap(tmp_path / "empty.bin", None)
    # a 6,144-point KITTI scan has a benchmark submap's size (98,304 bytes) but not its values
    rng = np.random.default_rng(0)
    np.c_[rng.uniform(-60, 60, (6144, 3)), rng.uniform(0, 1, 6144)].astype(np.float32).tofile(
        tmp_path / "kitti.bin")
    with pytest.raises(ValueError, match="kitti.bin: values up to .*not a normalised submap"):
        read_submap(tmp_path / "kitti.bin")
    (tmp_path / "c.csv").write_text("timestamp,northing\n1,2\n")
    with pytest.raises(ValueError, match=r"c.csv: missing column\(s\) \['easting'\]"):
        read_locations(tmp_path / "c.csv")
    (tmp_path / "e.csv").write_text("timestamp,northing,easting\n1,2,3\n5,2,3\n1,4,5\n")
    with pytest.raises(ValueError, match="e.csv: row 4: timestamp 1 repeats row 2"):
        read_locations(tmp_path / "e.csv")
    (tmp_path / "d.csv").write_text("timestamp,northing,easting\n1,2,abc\n")
    with pytest.raises(ValueError, match="d.csv: row 2"):
        read_locations(tmp_path / "d.csv")
    with pytest.raises(FileNotFoundError, match="toy"):
        build_evaluation_sets(tmp_path, Area(name="toy", folder="toy", test_runs=None,
                                             test_dir="t", test_csv="t.csv"))
    with pytest.raises(ValueError, match="protocol"):
        build_training_tuples(tmp_path, "nope")


def test_evaluate_model_end_to_end(tmp_path):
    from minkunext.evaluation.benchmark import evaluate_area
    from minkunext.evaluation.report import results_markdown, write_results
    from minkunext.models import create_model
    area = _toy_area(tmp_path, runs=3, per_run=12)
    bad = tmp_path / "toy" / "run1" / "test" / "1003.bin"
    bad.write_bytes(b"\0" * 48)
    model = create_model("minkunext", planes=(8, 8, 16, 16, 12, 12, 8, 8), init_dim=8,
                         descriptor_dim=16)
    with pytest.raises(ValueError, match="1003.bin"):
        evaluate_area(model, tmp_path, area, progress=False)
    res = evaluate_area(model, tmp_path, area, skip_bad=True, progress=False)
    assert len(res["skipped"]) == 1 and "1003.bin" in res["skipped"][0]
    # the same place has the same content in every run: identical descriptors, found first
    assert res["num_submaps"] == 35 and res["ar@1"] == 100.0 and res["ar@1%"] == 100.0
    results = {"oxford": res, "mean": {"ar@1": res["ar@1"], "ar@1%": res["ar@1%"],
                                       "recall_at_n": res["recall_at_n"]}}
    md = results_markdown(results)
    ours = [line for line in md.splitlines() if "100.0 / 100.0" in line]
    assert len(ours) >= 1 and "paper" not in ours[0]  # our row carries our numbers
    files = write_results(results, tmp_path / "out")
    assert files["plot"].read_bytes()[:4] == b"\x89PNG"


def test_descriptor_index_exact_and_ivfpq(tmp_path, rng):
    from minkunext.index import DescriptorIndex
    db = rng.normal(0, 1, (3000, 32)).astype(np.float32)
    q = db[:50] + 0.01
    flat = DescriptorIndex(32).add(db)
    _, idx = flat.search(q, 5)
    assert np.array_equal(idx, brute_force_search(db, q, 5))
    ivf = DescriptorIndex(32, "ivfpq", nlist=16, m=8, nbits=6, nprobe=16).add(db)
    _, approx = ivf.search(q, 5)
    assert np.mean(approx[:, 0] == np.arange(50)) > 0.8
    ivf.save(tmp_path / "i.faiss")
    again = DescriptorIndex.load(tmp_path / "i.faiss")
    assert len(again) == 3000 and again.kind == "ivfpq"
    with pytest.raises(ValueError, match="m: 5 does not divide"):
        DescriptorIndex(32, "ivfpq", m=5)


def test_ivfpq_learns_from_a_seeded_sample(rng):
    """Large maps train the quantisers on ``train_size`` sampled rows (not all of them): the
    centroids equal those of FAISS trained on exactly that seeded sample, and recall holds."""
    import faiss

    from minkunext.index import DescriptorIndex
    db = rng.normal(0, 1, (3000, 32)).astype(np.float32)
    ivf = DescriptorIndex(32, "ivfpq", nlist=16, m=8, nbits=6, train_size=700, seed=3).add(db)
    pick = np.sort(np.random.default_rng(3).choice(3000, 700, replace=False))
    ref = faiss.IndexIVFPQ(faiss.IndexFlatL2(32), 32, 16, 8, 6)
    ref.train(db[pick])
    got = ivf.index.quantizer.reconstruct_n(0, 16)
    assert np.array_equal(got, ref.quantizer.reconstruct_n(0, 16))
    everything = faiss.IndexIVFPQ(faiss.IndexFlatL2(32), 32, 16, 8, 6)
    everything.train(db)
    assert not np.allclose(got, everything.quantizer.reconstruct_n(0, 16))
    assert len(ivf) == 3000
    _, approx = ivf.search(db[:50] + 0.01, 5)
    assert np.mean(approx[:, 0] == np.arange(50)) > 0.8
    for bad in (-1, "many", 2.5):
        with pytest.raises(ValueError, match="train_size: expected a non-negative integer"):
            DescriptorIndex(32, "ivfpq", train_size=bad)


def test_minkloc_export_is_readable_as_their_class(tmp_path):
    import sys
    import types
    from minkunext.data.pnv.tuples import export_minkloc_pickle
    ts = TrainingSet.from_lists(["a/1.bin", "a/2.bin"], ["1", "2"], [[0.0, 0.0], [1.0, 0.0]],
                                [np.array([1]), np.array([0])], [np.array([0, 1])] * 2)
    export_minkloc_pickle(ts, tmp_path / "ml.pickle")
    # as the released code would see it: its own datasets.base_datasets.TrainingTuple
    pkg, mod = types.ModuleType("datasets"), types.ModuleType("datasets.base_datasets")

    class TheirTuple:
        pass
    mod.TrainingTuple = TheirTuple
    sys.modules["datasets"], sys.modules["datasets.base_datasets"] = pkg, mod
    try:
        recs = pickle.loads((tmp_path / "ml.pickle").read_bytes())
    finally:
        del sys.modules["datasets"], sys.modules["datasets.base_datasets"]
    assert isinstance(recs[0], TheirTuple) and recs[1].rel_scan_filepath == "a/2.bin"
    assert recs[0].positives.tolist() == [1] and recs[0].timestamp == 1
    back = import_training_pickle(tmp_path / "ml.pickle")
    assert back.paths == ts.paths and np.array_equal(back.nn_indices, ts.nn_indices)


def _training_csvs(root, area_name, runs_xy):
    """Training location CSVs of a benchmark area (runs -> positions), far from its test areas."""
    from minkunext.data.pnv import AREAS
    area = AREAS[area_name]
    for r, xy in enumerate(runs_xy):
        run = f"2015-01-0{r + 1}-00-00-00" if area_name == "oxford" else f"{area_name}_run{r + 1}"
        xy = np.asarray(xy, float)
        write_locations(root / area.folder / run / area.train_csv,
                        Locations([f"{r}{i:03d}" for i in range(len(xy))], xy[:, 0], xy[:, 1]))


def test_refined_protocol_uses_12_5_m_for_every_area_oxford_included(tmp_path):
    ox, un, re = (5736500.0, 621500.0), (363000.0, 142000.0), (360000.0, 144000.0)

    def pair(base, d):  # two runs: a place, and the same place d metres east (plus a far one)
        n, e = base
        return [[base, (n, e + 500)], [(n, e + d), (n, e + 900)]]
    _training_csvs(tmp_path, "oxford", pair(ox, 11.0) + [[ox]])  # the last run is dropped
    _training_csvs(tmp_path, "university", pair(un, 12.0))
    _training_csvs(tmp_path, "residential", pair(re, 13.0))
    refined = build_training_tuples(tmp_path, "refined")
    assert len(refined) == 12  # 4 per area: Oxford without its last run
    # 11 m (Oxford) and 12 m (University) are positives; 13 m is not
    assert [refined.positives(i).tolist() for i in range(12)] == [
        [2], [], [0], [], [6], [], [4], [], [], [], [], []]
    assert refined.paths[0].startswith("oxford/")
    assert refined.paths[4].startswith("inhouse_datasets/university_run1/")
    baseline = build_training_tuples(tmp_path, "baseline")
    assert len(baseline) == 4 and baseline.positives(0).tolist() == []  # 11 m > 10 m
    # non-negatives within 50 m in both
    assert refined.non_negatives(8).tolist() == [8, 10]
    assert baseline.non_negatives(0).tolist() == [0, 2]


def test_area_json_io_lives_with_the_areas(tmp_path):
    import subprocess
    import sys
    from minkunext.data.pnv.areas import area_to_json, find_area, get_area, load_area
    area = _toy_area(tmp_path, runs=1, per_run=2)
    (tmp_path / "toy" / "area.json").write_bytes(area_to_json(area))
    assert load_area(tmp_path / "toy" / "area.json") == area
    assert get_area(str(tmp_path / "toy" / "area.json")) == area == find_area(tmp_path, "toy")
    assert find_area(tmp_path, "nothing") is None
    (tmp_path / "bad.json").write_text('{"name": "x", "colour": 3}')
    with pytest.raises(ValueError, match=r"bad.json: not an area definition "
                                         r"\(unknown field\(s\) \['colour'\]\)"):
        load_area(tmp_path / "bad.json")
    # the benchmark package does not pull in the simulator (no cycle)
    code = ("import sys, minkunext.data.pnv as p; p.get_area('oxford'); "
            "print(any(m.startswith('minkunext.data.synth') for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
