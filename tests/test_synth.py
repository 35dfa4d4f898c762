"""The synthetic town: geometry, ray casting, runs through the submap builder, difficulty."""
import numpy as np
import pytest

pytest.importorskip("embreex")

from minkunext.data.pnv import build_evaluation_sets, read_submap  # noqa: E402
from minkunext.data.pnv.tuples import area_training_tuples  # noqa: E402
from minkunext.data.synth.difficulty import difficulty_report, overlap_score  # noqa: E402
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
    stats = generate_town(tmp_path, "demo", progress=False)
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
