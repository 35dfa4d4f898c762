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
