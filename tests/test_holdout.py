"""The validation split held out of a training part: rectangles disjoint from the test ones and
from each other, the densest first, just enough of them; the training set loses exactly their
submaps; the validation sets hold exactly their queries against the database near them."""
from dataclasses import replace

import numpy as np
import pytest

from minkunext.data.pnv import Area, Locations, build_evaluation_sets, write_locations
from minkunext.data.pnv.holdout import holdout_centres, holdout_split
from minkunext.data.pnv.tuples import area_training_tuples

H = 20.0


def _grid_area(root, dense_at=(150.0, 150.0), runs=("run_a", "run_b", "run_c"),
               sensors=None) -> Area:
    """Streets every 40 m on a 240 m square, a submap every 5 m, twice as dense in a street
    segment near ``dense_at``; one test rectangle at (40, 40)."""
    rng = np.random.default_rng(0)
    line = np.arange(0.0, 240.0, 5.0)
    pts = [(s, t) for s in np.arange(0.0, 240.0, 40.0) for t in line]
    pts += [(t, s) for s, t in pts]
    pts += [(dense_at[0] + d, dense_at[1] + 2.5) for d in np.arange(-15.0, 15.0, 2.5)]
    pts = np.array(pts)
    for r in runs:
        for csv in ("train.csv", "test.csv"):
            xy = pts + rng.normal(0, 0.3, pts.shape)
            write_locations(root / "town" / r / csv,
                            Locations([f"{r}{i}" for i in range(len(xy))], xy[:, 0], xy[:, 1]))
    extra = {f"sensor/{r}": s for r, s in zip(runs, sensors)} if sensors else {}
    return Area(name="town", folder="town", test_runs=None, test_dir="test", test_csv="test.csv",
                train_dir="train", train_csv="train.csv", test_centres=((40.0, 40.0),),
                test_half_size=H, extra=extra)


def _inside(xy, centres, h):
    m = np.zeros(len(xy), bool)
    for c in centres:
        m |= (np.abs(xy[:, 0] - c[0]) < h) & (np.abs(xy[:, 1] - c[1]) < h)
    return m


def _training_xy(root, area):
    full = area_training_tuples(root, area)
    return full, np.asarray(full.positions)


@pytest.mark.parametrize("fraction", [0.05, 0.2])
def test_rectangles_are_disjoint_densest_first_and_just_enough(tmp_path, fraction):
    area = _grid_area(tmp_path)
    centres = holdout_centres(tmp_path, area, fraction)
    _, xy = _training_xy(tmp_path, area)
    for i, c in enumerate(centres):
        for t in list(area.test_centres) + list(centres[:i]):
            assert abs(c[0] - t[0]) >= 2 * H or abs(c[1] - t[1]) >= 2 * H, (c, t)
    assert _inside(xy, centres, H).mean() >= fraction
    assert _inside(xy, centres[:-1], H).mean() < fraction  # no rectangle more than needed
    # the first is the densest rectangle a training submap can centre (the dense segment)
    counts = [_inside(xy, [c], H).sum() for c in xy
              if abs(c[0] - 40) >= 2 * H or abs(c[1] - 40) >= 2 * H]
    assert _inside(xy, centres[:1], H).sum() == max(counts)
    assert abs(centres[0][0] - 150) < H and abs(centres[0][1] - 150) < H


def test_split_leaves_out_exactly_the_held_out_submaps(tmp_path):
    area = _grid_area(tmp_path)
    full, xy = _training_xy(tmp_path, area)
    ts, val = holdout_split(tmp_path, area, 0.1)
    held = _inside(xy, val.test_centres, H)
    assert held.any()
    assert sorted(ts.paths) == sorted(np.asarray(full.paths)[~held].tolist())
    held_paths = set(np.asarray(full.paths)[held].tolist())
    # the validation queries are the held-out training submaps, each run's own
    db, qs = build_evaluation_sets(tmp_path, val, check_files=False)
    assert {q["query"] for run in qs for q in run.values()} == held_paths
    assert val.test_runs == ("run_a", "run_b", "run_c") and val.name == "town-holdout"


def test_validation_database_is_the_submaps_near_the_rectangles(tmp_path):
    area = _grid_area(tmp_path)
    _, val = holdout_split(tmp_path, area, 0.1)
    db, qs = build_evaluation_sets(tmp_path, val, check_files=False)
    everything, _ = build_evaluation_sets(tmp_path, replace(val, database_margin=None),
                                          check_files=False)
    _, harder = holdout_split(tmp_path, area, 0.1, database="all")
    assert build_evaluation_sets(tmp_path, harder, check_files=False)[0] == everything
    with pytest.raises(ValueError, match="holdout database"):
        holdout_split(tmp_path, area, 0.1, database="far")
    reach = H + area.eval_radius
    for run_db, run_all in zip(db, everything):
        xy_all = np.array([[e["northing"], e["easting"]] for e in run_all.values()])
        want = {e["query"] for e, m in zip(run_all.values(), _inside(xy_all, val.test_centres,
                                                                    reach)) if m}
        assert {e["query"] for e in run_db.values()} == want
    # every query's true neighbours, brute force over the restricted databases
    for j, run in enumerate(qs):
        for q in run.values():
            for i, other in enumerate(db):
                if i == j:
                    continue
                d = [np.hypot(e["northing"] - q["northing"], e["easting"] - q["easting"])
                     for e in other.values()]
                assert q[i] == [k for k, v in zip(other, d) if v <= area.eval_radius]
                assert q[i], "a held-out query lost a neighbour to the margin"


def test_split_of_one_sensor_validates_on_its_runs(tmp_path):
    area = _grid_area(tmp_path, runs=("r1", "r2", "r3", "r4"),
                      sensors=("spinning", "pushbroom", "spinning", "pushbroom"))
    ts, val = holdout_split(tmp_path, area, 0.1, sensor="spinning")
    assert val.test_runs == ("r1", "r3")
    assert all(p.split("/")[1] in ("r1", "r3") for p in ts.paths)


def test_bad_fractions_are_refused_by_name(tmp_path):
    area = _grid_area(tmp_path)
    for bad in (0, 1, -0.1):
        with pytest.raises(ValueError, match="holdout fraction"):
            holdout_centres(tmp_path, area, bad)
    with pytest.raises(ValueError, match="hold only .* ask a holdout fraction below"):
        holdout_centres(tmp_path, area, 0.95)
    with pytest.raises(ValueError, match="no training part"):
        holdout_centres(tmp_path, replace(area, train_dir=None), 0.1)
