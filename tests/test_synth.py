"""The synthetic town: geometry, ray casting, runs through the submap builder, difficulty."""
import os

import numpy as np
import pytest

pytest.importorskip("embreex")

from minkunext.data.pnv import build_evaluation_sets, read_submap  # noqa: E402
from minkunext.data.pnv.tuples import area_training_tuples  # noqa: E402
from minkunext.evaluation.difficulty import difficulty_report, overlap_score  # noqa: E402
from minkunext.data.pnv.areas import load_area  # noqa: E402
from minkunext.data.synth.generate import generate_town  # noqa: E402
from minkunext.data.synth.lidar import (Box, PushBroomLidar, RayCaster, SpinningLidar,  # noqa: E402
                                        objects_to_triangles, scan)
from minkunext.data.synth.town import make_town, run_objects  # noqa: E402


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    stats = generate_town(root, "tiny", progress=False)
    return root, stats


def test_ray_caster_hits_a_wall_at_the_right_distance():
    wall = Box((10.0, 0.0, 5.0), (0.2, 40.0, 10.0))
    caster = RayCaster(objects_to_triangles([wall]))
    o = np.zeros((3, 3))
    d = np.array([[1.0, 0, 0], [-1.0, 0, 0], [1.0, 1.0, 0] / np.sqrt(2)])
    t = caster.cast(o, d)
    assert abs(t[0] - 9.9) < 1e-4 and np.isinf(t[1]) and abs(t[2] - 9.9 * np.sqrt(2)) < 1e-3


def test_occlusion_and_sensor_frames():
    near = Box((5.0, 0.0, 2.0), (0.5, 4.0, 4.0))
    far = Box((20.0, 0.0, 5.0), (0.5, 60.0, 10.0))
    caster = RayCaster(objects_to_triangles([near, far], (-50, -50, 50, 50)))
    rng = np.random.default_rng(0)
    pts = scan(SpinningLidar(beams=16, azimuths=360, dropout=0.0), caster, np.eye(4), [], rng)
    ahead = pts[(np.abs(pts[:, 1]) < 0.5) & (pts[:, 0] > 0) & (pts[:, 2] > -1.0)]
    assert ahead[:, 0].max() < 6.0  # the near box hides the far wall straight ahead
    line = scan(PushBroomLidar(dropout=0.0), caster, np.eye(4), [], rng)
    assert len(line) > 50 and np.abs(line[:, 0]).max() < 0.5 * np.abs(line).max()


def test_town_is_deterministic_and_runs_differ():
    a, b = make_town(3, 2), make_town(3, 2)
    assert [o.centre for o in a.static] == [o.centre for o in b.static]
    r0, r1 = run_objects(a, 0, 3), run_objects(a, 1, 3)
    assert len(r0) != len(r1) or any(x.centre != y.centre for x, y in zip(r0, r1))


def test_tiny_town_goes_through_the_benchmark_code(tiny):
    root, stats = tiny
    area = load_area(root / "synth" / "area.json")
    assert stats["test_submaps"] > 10 and stats["train_submaps"] > 10
    db, q = build_evaluation_sets(root, area)
    assert len(db) == 3 and sum(map(len, q)) > 0
    for d in db:
        for e in list(d.values())[:5]:
            s = read_submap(root / e["query"])
            assert s.shape == (4096, 3) and np.abs(s).max() <= 1 and np.abs(s.mean(0)).max() < 1e-9
    ts = area_training_tuples(root, area)
    assert len(ts) > 0 and sum(len(ts.positives(i)) for i in range(len(ts))) > 0
    rep = difficulty_report(root, area)
    assert rep["pairs"] > 0 and rep["same_place_overlap"] > rep["far_overlap"]


def test_overlap_score_identity(rng):
    a = rng.uniform(-1, 1, (500, 3))
    assert overlap_score(a, a) == 1.0 and overlap_score(a, a + 5) == 0.0


@pytest.mark.slow
def test_demo_preset_is_hard_but_learnable(tmp_path):
    # its town, 3 of 5 runs; training submaps every 20 m instead of 2.5 (unused here)
    stats = generate_town(tmp_path, "demo", progress=False, runs=3, train_spacing=20.0)
    area = stats["area"]
    rep = difficulty_report(tmp_path, area)
    assert rep["occupancy_ar@1"] < 80.0  # a trivial descriptor is far from solving it
    assert rep["same_place_overlap"] > 2 * rep["far_overlap"]  # place identity is recoverable


def test_pushbroom_town(tmp_path):
    stats = generate_town(tmp_path, "tiny", progress=False, sensor="pushbroom", runs=2)
    assert stats["test_submaps"] > 10
    db, _ = build_evaluation_sets(tmp_path, stats["area"])
    s = read_submap(tmp_path / db[0][0]["query"])
    assert s.shape == (4096, 3) and np.abs(s.mean(0)).max() < 1e-9


def test_plan_counts_what_the_generator_writes(tiny):
    from minkunext.data.synth.plan import plan_town
    root, stats = tiny
    plan = plan_town("tiny")
    assert list(plan) == ["spinning"] and plan["spinning"]["runs"] == 3
    planned = plan["spinning"]["test_submaps"]  # an upper bound: sparse submaps are skipped
    assert planned >= stats["test_submaps"] >= 0.95 * planned


def test_bench_preset_is_big_enough_to_tell_methods_apart():
    from minkunext.data.synth.generate import PRESETS, run_sensor, synth_area
    from minkunext.data.synth.plan import plan_town
    cfg = PRESETS["bench"]
    plan = plan_town("bench")
    assert cfg.runs >= 8 and sorted(plan) == ["pushbroom", "spinning"]
    same = plan["spinning"]  # the same-sensor protocol's evaluation and training sets
    assert same["queries"] >= 600 and same["train_usable"] >= 2000
    assert plan["pushbroom"]["queries"] >= 600
    # the plan over-counts push-broom training submaps (crossings are skipped: 3,380 generated
    # for 4,590 planned, docs/results.md): 3,000 planned keeps more than 2,000 generated
    assert plan["pushbroom"]["train_usable"] >= 3000
    # each sensor drives both directions (the test rectangles treat them differently)
    for s in ("spinning", "pushbroom"):
        assert {r % 2 for r in range(cfg.runs) if run_sensor(cfg, r) == s} == {0, 1}
    extra = synth_area(cfg).extra
    assert extra["sensor/run_00"] == "spinning" and extra["sensor/run_02"] == "pushbroom"
    assert synth_area(cfg) == synth_area(cfg)  # deterministic for a seed


# a narrow MinkUNeXt (the `tiny` training preset's): evaluation tests in seconds
TINY_NET = dict(planes=(4, 4, 8, 8, 8, 8, 4, 4), init_dim=4, descriptor_dim=16)


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    root = tmp_path_factory.mktemp("mixed")
    stats = generate_town(root, "tiny", progress=False, runs=4,
                          sensors=("spinning", "spinning", "pushbroom", "pushbroom"))
    return root, stats["area"]


def test_cross_sensor_protocols_select_runs_by_sensor(mixed, tiny):
    from minkunext.data.pnv.sensors import run_sensors, select_runs
    from minkunext.data.pnv.tuples import sensor_protocol
    root, area = mixed
    assert run_sensors(load_area(root / "synth" / "area.json")) == {
        "run_00": "spinning", "run_01": "spinning", "run_02": "pushbroom", "run_03": "pushbroom"}
    runs_of = {"cross-sensor": ({"run_02", "run_03"}, ("run_00", "run_01")),
               "cross-sensor-reverse": ({"run_00", "run_01"}, ("run_02", "run_03")),
               "same-sensor": ({"run_00", "run_01"}, ("run_00", "run_01")),
               "two-sensor": ({"run_00", "run_01", "run_02", "run_03"}, ("run_00", "run_01"))}
    for protocol, (train_runs, test_runs) in runs_of.items():
        ts, ev = sensor_protocol(root, area, protocol)
        # (in the tiny town, odd runs drive inside the test rectangle: no training submaps)
        assert len(ts) > 0 and {p.split("/")[1] for p in ts.paths} <= train_runs
        assert ev.test_runs == test_runs
        db, q = build_evaluation_sets(root, ev)  # the same evaluation code, fewer runs
        assert len(db) == 2 and all(e["query"].split("/")[1] in test_runs for d in db
                                    for e in d.values())
    ts, _ = sensor_protocol(root, area, "two-sensor")  # both sensors' training submaps
    assert {p.split("/")[1] for p in ts.paths} == {"run_00", "run_02"}
    with pytest.raises(ValueError, match="protocol: unknown 'sideways'"):
        sensor_protocol(root, area, "sideways")
    troot, _ = tiny  # every run spinning: a push-broom protocol is refused by name
    with pytest.raises(ValueError, match="area 'synth' has no runs of sensor 'pushbroom'"):
        sensor_protocol(troot, load_area(troot / "synth" / "area.json"), "cross-sensor")
    with pytest.raises(ValueError, match="area 'oxford' records no sensor per run"):
        select_runs("oxford", ["2014-11-14-16-34-33"], "spinning")


def test_unknown_sensor_of_a_run_is_refused(tmp_path):
    with pytest.raises(ValueError, match="sensor: unknown 'lidar9'"):
        generate_town(tmp_path, "tiny", progress=False, sensors=("spinning", "lidar9"))


def test_cli_sensor_selection(mixed, tiny, capsys):
    import json

    from minkunext.cli import main
    root, _ = mixed
    area = str(root / "synth" / "area.json")
    out = root / "res_pushbroom"
    assert main(["evaluate", "--root", str(root), "--areas", area, "--model", "minkloc3d",
                 "--allow-untrained", "--sensor", "pushbroom", "--bootstrap", "50",
                 "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    runs = {p.split("/")[1] for p in res["synth-pushbroom"]["hits"]["queries"]}
    assert runs <= {"run_02", "run_03"} and len(res["synth-pushbroom"]["ar@1_ci"]) == 2
    troot, _ = tiny
    capsys.readouterr()
    assert main(["evaluate", "--root", str(troot), "--areas", str(troot / "synth" / "area.json"),
                 "--sensor", "pushbroom"]) == 2
    assert "has no runs of sensor 'pushbroom'" in capsys.readouterr().err
    assert main(["train", "--root", str(root), "--sensor", "spinning", "--out",
                 str(root / "t")]) == 2
    assert "--sensor: selects the runs of --areas" in capsys.readouterr().err


def test_evaluation_by_sensor_pair(mixed, tiny, capsys):
    """Each (database sensor, query sensor) of the mixed town: the same-sensor pairs equal the
    protocol on that sensor's runs alone; the CLI writes one row per pair."""
    import json

    from minkunext.cli import main
    from minkunext.data.pnv.sensors import sensor_area
    from minkunext.evaluation.benchmark import evaluate_area, evaluate_area_by_sensor
    from minkunext.evaluation.bootstrap import query_set_fingerprint
    from minkunext.models import create_model
    root, _ = mixed
    area = load_area(root / "synth" / "area.json")
    import torch

    from minkunext.models.checkpoint import save_checkpoint
    torch.manual_seed(0)
    model = create_model("minkunext", **TINY_NET).eval()
    save_checkpoint(model, root / "tiny-net.pth")
    got = evaluate_area_by_sensor(model, root, area, progress=False)
    assert sorted(got) == [f"synth: database {a}, queries {b}" for a, b in (
        ("pushbroom", "pushbroom"), ("pushbroom", "spinning"), ("spinning", "pushbroom"),
        ("spinning", "spinning"))]
    for s in ("spinning", "pushbroom"):
        alone = evaluate_area(model, root, sensor_area(area, s), progress=False)
        mine = got[f"synth: database {s}, queries {s}"]
        assert mine["recall_at_n"] == alone["recall_at_n"] and mine["sensors"] == [s, s]
        # the same hit table, run numbering included: the two results can be paired
        assert mine["hits"] == alone["hits"]
        assert query_set_fingerprint(mine["hits"]) == query_set_fingerprint(alone["hits"])
    # coverage is the protocol's: a named run that is absent is reported in every pair
    assert {r["missing_runs"] == [] and r["runs_in_protocol"] == 4 for r in got.values()} == {True}
    from dataclasses import replace
    named = replace(area, test_runs=("run_00", "run_01", "run_02", "run_03", "run_09"))
    short = evaluate_area_by_sensor(model, root, named, progress=False)
    assert sorted(short) == sorted(got)
    assert {(tuple(r["missing_runs"]), r["runs_in_protocol"]) for r in short.values()} == {
        (("run_09",), 5)}
    across = got["synth: database pushbroom, queries spinning"]["hits"]["queries"]
    assert across and {p.split("/")[1] for p in across} <= {"run_00", "run_01"}  # spinning
    out = root / "res_by_sensor"
    assert main(["evaluate", "--root", str(root), "--areas", str(root / "synth" / "area.json"),
                 "--checkpoint", str(root / "tiny-net.pth"), "--by-sensor", "--bootstrap", "50",
                 "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    assert "mean" not in res and len(res["synth: database pushbroom, queries spinning"]
                                      ["ar@1_ci"]) == 2
    assert "database pushbroom, queries spinning" in (out / "results.md").read_text()
    troot, _ = tiny
    capsys.readouterr()
    assert main(["evaluate", "--root", str(troot), "--areas", "oxford", "--by-sensor"]) == 2
    assert "records no sensor per run" in capsys.readouterr().err
    assert main(["evaluate", "--root", str(root), "--areas", str(root / "synth" / "area.json"),
                 "--by-sensor", "--sensor", "spinning"]) == 2
    assert "give it or --sensor, not both" in capsys.readouterr().err


def test_sensor_pairs_benchmark(mixed, monkeypatch, capsys, tmp_path):
    """benchmarks/sensor_pairs.py on the mixed town: one folder per sensor pair, the model
    beside the occupancy grid with the paired difference; a second call keeps both."""
    import json
    import sys

    import torch

    from minkunext.models import create_model
    from minkunext.models.checkpoint import save_checkpoint
    from scripts import load_script
    bench = load_script("benchmarks/sensor_pairs.py")
    root, _ = mixed
    torch.manual_seed(0)
    save_checkpoint(create_model("minkunext", **TINY_NET).eval(), root / "untrained.pth")
    argv = ["sensor_pairs.py", "--town", str(root), "--model", f"u={root / 'untrained.pth'}"]
    monkeypatch.setattr(sys, "argv", argv)
    bench.main()
    out = root / "sensor-pairs"
    res = json.loads((out / "pushbroom-db_spinning-queries" / "results.json").read_text())
    assert sorted(res["methods"]) == ["occupancy grid (training-free)", "u"]
    assert [(p["a"], p["b"]) for p in res["paired"]] == [("occupancy grid (training-free)", "u")]
    summary = (out / "summary.md").read_text()
    assert "| db pushbroom / q spinning |" in summary and summary.count("\n| u |") == 1
    capsys.readouterr()
    bench.main()  # nothing evaluated again
    assert "u: kept from" in capsys.readouterr().out
    # a town recording no sensor per run, and a folder with no town: refused, nothing written
    doc = json.loads((root / "synth" / "area.json").read_text())
    doc["extra"] = {k: v for k, v in doc["extra"].items() if not k.startswith("sensor/")}
    (tmp_path / "synth").mkdir()
    (tmp_path / "synth" / "area.json").write_text(json.dumps(doc))
    for town, said in ((tmp_path, "records no sensor per run"),
                       (tmp_path / "synth", "no synth/area.json")):
        monkeypatch.setattr(sys, "argv", ["sensor_pairs.py", "--town", str(town)])
        with pytest.raises(SystemExit):
            bench.main()
        assert said in capsys.readouterr().err
        assert not (town / "sensor-pairs").exists()
    with pytest.raises(ValueError, match=r"--model: expected LABEL=CHECKPOINT, got 'x'"):
        bench.parse_models(["x"])
    with pytest.raises(ValueError, match=r"--model v: no checkpoint file"):
        bench.parse_models([f"v={root / 'nothing.pth'}"])


def test_moving_objects_move_along_streets_at_their_speed():
    from minkunext.data.synth.town import moving_objects
    town = make_town(1, 2)
    a, b = moving_objects(town, 0, 10.0, 1), moving_objects(town, 0, 10.5, 1)
    assert [o.centre for o in a] == [o.centre for o in moving_objects(town, 0, 10.0, 1)]
    assert [o.centre for o in a] != [o.centre for o in moving_objects(town, 1, 10.0, 1)]
    for k, (p, q) in enumerate(zip(a, b)):
        d = np.subtract(q.centre, p.centre)
        step = np.abs(d[:2]).max()
        lo, hi = (0.4, 0.8) if k % 3 == 0 else (2.0, 5.0)  # pedestrians 0.8-1.6, cars 4-10 m/s
        assert (np.count_nonzero(d) == 1 and lo - 1e-9 <= step <= hi + 1e-9) or step > town.size / 2


def test_runs_built_in_worker_processes_write_the_same_files(tmp_path):
    def files(root):
        return {p.relative_to(root).as_posix(): p.read_bytes()
                for p in sorted((root / "synth").rglob("*")) if p.is_file()}
    one = generate_town(tmp_path / "one", "tiny", progress=False, runs=2, workers=1)
    two = generate_town(tmp_path / "two", "tiny", progress=False, runs=2, workers=2)
    assert (one["workers"], two["workers"]) == (1, 2)
    assert one["builders"] == [os.getpid()]  # built here, then in other processes
    assert two["builders"] and os.getpid() not in two["builders"] and len(two["builders"]) <= 2
    a, b = files(tmp_path / "one"), files(tmp_path / "two")
    assert len(a) > 20 and a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []
    counts = ("scans", "rays", "test_submaps", "train_submaps")
    assert [one[k] for k in counts] == [two[k] for k in counts]


def test_worker_count_is_checked(tmp_path):
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="workers: expected an integer >= 1"):
            generate_town(tmp_path / "T", "tiny", progress=False, runs=1, workers=bad)
    assert not (tmp_path / "T").exists()
