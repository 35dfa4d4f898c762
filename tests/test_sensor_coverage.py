"""benchmarks/sensor_gap.py --coverage: voxel shares, and world-frame submaps of a tiny town that
are the generator's submaps before normalisation."""
from dataclasses import replace

import numpy as np
import pytest
from scripts import load_script

pytest.importorskip("embreex")

@pytest.fixture(scope="module")
def gap():
    return load_script("benchmarks/sensor_gap.py")


def test_voxel_shares_of_known_sets(gap):
    a = gap.voxel_keys(np.array([[0.1, 0.1, 0.1], [0.9, 0.2, 0.3], [1.5, 0.0, 0.0],
                                 [-0.1, 0.0, 0.0], [0.0, -2.5, 7.2]]), 1.0)
    assert len(a) == 4  # the first two points share a voxel; -0.1 is in the voxel below 0
    b = gap.voxel_keys(np.array([[0.5, 0.5, 0.5], [-0.7, 0.9, 0.9], [3.0, 3.0, 3.0]]), 1.0)
    s = gap.voxel_shares(a, b)
    assert s == pytest.approx({"a_in_b": 2 / 4, "b_in_a": 2 / 3, "iou": 2 / 5})
    assert gap.voxel_shares(a, a) == {"a_in_b": 1.0, "b_in_a": 1.0, "iou": 1.0}
    assert gap.voxel_shares(a, gap.voxel_keys(np.array([[50.0, 0, 0]]), 1.0))["iou"] == 0.0
    assert len(gap.voxel_keys(np.array([[0.1, 0.1, 0.1], [0.9, 0.2, 0.3]]), 0.5)) == 2
    with pytest.raises(ValueError, match="places: expected >= 1, got 0"):
        gap.sensor_coverage("tiny", 0)


def test_tiny_town_coverage(gap, tmp_path):
    from minkunext.data.synth.generate import PRESETS, generate_town
    cfg = replace(PRESETS["tiny"], runs=3, sensors=("spinning", "spinning", "pushbroom"),
                  azimuths=512)
    generate_town(tmp_path, replace(cfg, runs=1), progress=False)  # run_00 alone: its files
    rows = gap.sensor_coverage(cfg, 3, (0.5, 1.0), town=tmp_path)
    assert len(rows) == 3 and all(r["written_matches"] for r in rows)  # the generator's submaps
    for r in rows:
        assert [(p["run"], p["kind"], p["same_direction"]) for p in r["pairs"]] == [
            ("run_01", "within", False), ("run_02", "cross", True)]
        for v in (0.5, 1.0):
            own = r["voxels"][v]["run_00"]
            assert len(own) > 100 and gap.voxel_shares(own, own)["iou"] == 1.0
            for p in r["pairs"]:
                s = gap.voxel_shares(own, r["voxels"][v][p["run"]])
                assert s == {"a_in_b": p["shares"][v]["query_in_other"],
                             "b_in_a": p["shares"][v]["other_in_query"],
                             "iou": p["shares"][v]["iou"]}
                assert 0 < s["iou"] < min(s["a_in_b"], s["b_in_a"]) < 1
    # seen at all 12 places of this town, at 0.5 and 1 m: the push-broom submap covers less of
    # the spinning one (median 25 % at 1 m) than the other spinning run's does (56 %)
    for r in rows:
        within, cross = r["pairs"]
        for v in (0.5, 1.0):
            assert cross["shares"][v]["query_in_other"] < within["shares"][v]["query_in_other"]
