"""The minkunext command."""
import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from minkunext.cli import main


def test_models_lists_registry(capsys):
    assert main(["models"]) == 0
    out = capsys.readouterr().out
    assert "minkunext " in out and "39.76 M" in out and "minkunext-ablation-g3.2" in out


def test_evaluate_missing_root_is_clear(tmp_path, capsys):
    assert main(["evaluate", "--root", str(tmp_path / "nope"), "--areas", "oxford",
                 "--allow-untrained"]) == 2
    err = capsys.readouterr().err
    assert "nope/oxford" in err and "not found" in err


def test_unknown_subcommand():
    with pytest.raises(SystemExit):
        main(["frobnicate"])


@pytest.mark.skipif(not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc",
                    reason="the allocator tuning is for glibc")
def test_allocator_tuning_applies_once_and_can_be_turned_off():
    """In fresh processes: on glibc the tuning applies (and says so again when asked twice);
    MINKUNEXT_NO_MALLOC_TUNING=1 turns it off."""
    code = "from minkunext.runtime import tune_cpu_allocator as t; print(t(), t())"
    env = {k: v for k, v in os.environ.items() if k != "MINKUNEXT_NO_MALLOC_TUNING"}
    on = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    off = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**env, "MINKUNEXT_NO_MALLOC_TUNING": "1"})
    assert (on.stdout.split(), off.stdout.split()) == (["True", "True"], ["False", "False"])


def test_choice_lists_come_from_the_registries(monkeypatch):
    """A town preset, area or protocol added to its registry is offered by the parser at once
    (training presets: a light list checked against its registry, tests/test_cli_help.py)."""
    from minkunext.cli import build_parser
    from minkunext.data.pnv import areas as pnv_areas
    from minkunext.data.pnv import tuples
    from minkunext.data.synth import generate
    monkeypatch.setitem(generate.PRESETS, "village", generate.PRESETS["tiny"])
    monkeypatch.setitem(pnv_areas.AREAS, "moon", pnv_areas.AREAS["business"])
    monkeypatch.setitem(tuples.PROTOCOLS, "lunar", ("moon",))
    ap = build_parser()
    assert ap.parse_args(["synth", "--out", "x", "--preset", "village"]).preset == "village"
    assert ap.parse_args(["demo", "--preset", "village"]).preset == "village"
    assert ap.parse_args(["evaluate", "--root", "r"]).areas == list(pnv_areas.AREAS)
    assert ap.parse_args(["eval-sets", "--root", "r", "--out", "o"]).areas[-1] == "moon"
    assert ap.parse_args(["tuples", "--root", "r", "--out", "o", "--protocol", "lunar"]).protocol
    assert ap.parse_args(["train", "--root", "r", "--protocol", "lunar"]).protocol == "lunar"
    with pytest.raises(SystemExit):
        ap.parse_args(["synth", "--out", "x", "--preset", "metropolis"])


def test_evaluate_and_eval_sets_on_a_generated_town(tmp_path, capsys):
    pytest.importorskip("embreex")
    assert main(["synth", "--out", str(tmp_path), "--preset", "tiny", "--runs", "2"]) == 0
    area = str(tmp_path / "synth" / "area.json")
    assert main(["eval-sets", "--root", str(tmp_path), "--areas", area,
                 "--out", str(tmp_path / "sets")]) == 0
    assert (tmp_path / "sets" / "synth_evaluation_query.pickle").is_file()
    assert main(["evaluate", "--root", str(tmp_path), "--areas", area, "--model", "minkloc3d",
                 "--allow-untrained", "--out", str(tmp_path / "res")]) == 0
    out = capsys.readouterr().out
    assert "untrained" in out and "| minkloc3d (untrained) |" in out
    assert (tmp_path / "res" / "results.json").is_file()
    assert main(["evaluate", "--root", str(tmp_path), "--areas", "atlantis",
                 "--allow-untrained"]) == 2


def test_embed_submaps_and_raw_scans(tmp_path, capsys):
    """The .npz holds, row for row, what embed_clouds gives for the same clouds: the submaps as
    read, the raw scan through the default submap frame (recorded in the .npz)."""
    import json

    import numpy as np

    from minkunext.data.frame import SubmapFrame
    from minkunext.data.pnv import write_submap
    from minkunext.data.readers import read_points
    from minkunext.embedding import embed_clouds
    from minkunext.models import create_model, save_checkpoint
    from test_preprocess import street_scan
    rng = np.random.default_rng(0)
    maps = [rng.uniform(-1, 1, (4096, 3)) * (0.5 + 0.2 * i) for i in range(3)]
    for i, m in enumerate(maps):
        write_submap(tmp_path / "maps" / f"{i}.bin", m)
    np.save(tmp_path / "scan.npy", street_scan(rng, 20000))
    torch.manual_seed(0)
    model = create_model("minkloc3d", planes=(8, 8, 8), descriptor_dim=16)
    save_checkpoint(model, tmp_path / "m.pt")
    assert main(["embed", str(tmp_path / "maps"), "--checkpoint", str(tmp_path / "m.pt"),
                 "--out", str(tmp_path / "d.npz")]) == 0
    with np.load(tmp_path / "d.npz") as z:
        assert [Path(p).name for p in z["paths"]] == ["0.bin", "1.bin", "2.bin"]
        want = embed_clouds(model, maps)
        assert np.allclose(z["descriptors"], want, rtol=1e-5, atol=1e-6)
        assert not np.allclose(want[0], want[1])  # distinct clouds, distinct rows
    assert main(["embed", str(tmp_path / "scan.npy"), "--raw", "--checkpoint",
                 str(tmp_path / "m.pt"), "--out", str(tmp_path / "r.npz")]) == 0
    with np.load(tmp_path / "r.npz") as z:
        frame = SubmapFrame.from_dict(json.loads(str(z["frame"])))
        assert frame == SubmapFrame()  # --crop 25 --scale crop, as prepare
        cloud = frame.apply(read_points(tmp_path / "scan.npy"))
        assert cloud.shape == (4096, 3)
        assert np.allclose(z["descriptors"], embed_clouds(model, [cloud]), rtol=1e-5, atol=1e-6)
    assert main(["embed", str(tmp_path / "scan.npy"), "--checkpoint", str(tmp_path / "m.pt"),
                 "--out", str(tmp_path / "bad.npz")]) == 2  # not a 4096-point submap
    assert "scan.npy" in capsys.readouterr().err


def test_threads_sets_the_cpu_threads_and_rejects_zero(capsys):
    before = torch.get_num_threads()
    want = 1 if before != 1 else 2
    try:
        assert main(["--threads", str(want), "models"]) == 0
        assert torch.get_num_threads() == want
    finally:
        torch.set_num_threads(before)
    for bad in ("0", "two"):
        with pytest.raises(SystemExit) as e:
            main(["--threads", bad, "models"])
        assert e.value.code == 2
        assert f"--threads: expected a whole number >= 1, got '{bad}'" in capsys.readouterr().err
