"""The minkunext command."""
import pytest

from minkunext.cli import main


def test_models_lists_registry(capsys):
    assert main(["models"]) == 0
    out = capsys.readouterr().out
    assert "minkunext " in out and "39.76 M" in out and "minkunext-ablation-g3.2" in out


def test_evaluate_missing_root_is_clear(tmp_path, capsys):
    assert main(["evaluate", "--root", str(tmp_path / "nope"), "--areas", "oxford"]) == 2
    err = capsys.readouterr().err
    assert "nope/oxford" in err and "not found" in err


def test_unknown_subcommand():
    with pytest.raises(SystemExit):
        main(["frobnicate"])


def test_allocator_tuning_is_idempotent():
    from minkunext.runtime import tune_cpu_allocator
    first = tune_cpu_allocator()
    assert isinstance(first, bool) and tune_cpu_allocator() == first


def test_evaluate_and_eval_sets_on_a_generated_town(tmp_path, capsys):
    pytest.importorskip("embreex")
    assert main(["synth", "--out", str(tmp_path), "--preset", "tiny", "--runs", "2"]) == 0
    area = str(tmp_path / "synth" / "area.json")
    assert main(["eval-sets", "--root", str(tmp_path), "--areas", area,
                 "--out", str(tmp_path / "sets")]) == 0
    assert (tmp_path / "sets" / "synth_evaluation_query.pickle").is_file()
    assert main(["evaluate", "--root", str(tmp_path), "--areas", area, "--model", "minkloc3d",
                 "--out", str(tmp_path / "res")]) == 0
    out = capsys.readouterr().out
    assert "untrained" in out and "| minkloc3d (untrained) |" in out
    assert (tmp_path / "res" / "results.json").is_file()
    assert main(["evaluate", "--root", str(tmp_path), "--areas", "atlantis"]) == 2


def test_embed_submaps_and_raw_scans(tmp_path, capsys):
    import numpy as np

    from minkunext.data.pnv import write_submap
    from minkunext.models import create_model, save_checkpoint
    from test_preprocess import street_scan
    rng = np.random.default_rng(0)
    for i in range(3):
        write_submap(tmp_path / "maps" / f"{i}.bin", rng.uniform(-1, 1, (4096, 3)))
    np.save(tmp_path / "scan.npy", street_scan(rng, 20000))
    model = create_model("minkloc3d", planes=(8, 8, 8), descriptor_dim=16)
    save_checkpoint(model, tmp_path / "m.pt")
    assert main(["embed", str(tmp_path / "maps"), "--checkpoint", str(tmp_path / "m.pt"),
                 "--out", str(tmp_path / "d.npz")]) == 0
    with np.load(tmp_path / "d.npz") as z:
        assert z["descriptors"].shape == (3, 16) and len(z["paths"]) == 3
    assert main(["embed", str(tmp_path / "scan.npy"), "--raw", "--checkpoint",
                 str(tmp_path / "m.pt"), "--out", str(tmp_path / "r.npz")]) == 0
    assert main(["embed", str(tmp_path / "scan.npy"), "--checkpoint", str(tmp_path / "m.pt"),
                 "--out", str(tmp_path / "bad.npz")]) == 2  # not a 4096-point submap
    assert "scan.npy" in capsys.readouterr().err
