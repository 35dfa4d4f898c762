"""``minkunext train`` end to end on a small area, then ``evaluate --checkpoint`` on its output."""
import json

import pytest

from minkunext.cli import main
from minkunext.data.pnv.areas import area_to_json
from training_fixtures import toy_training_area


@pytest.fixture
def toy_root(tmp_path):
    area = toy_training_area(tmp_path)
    (tmp_path / "toytrain" / "area.json").write_bytes(area_to_json(area))
    return tmp_path


SMALL = ["model_options={planes: [4, 4, 8, 8, 8, 8, 4, 4], init_dim: 4, descriptor_dim: 8}",
         "epochs=1", "batch_size=8", "batch_split_size=4", "num_workers=1"]


def test_train_then_evaluate_the_checkpoint(toy_root, capsys):
    area = str(toy_root / "toytrain" / "area.json")
    out = toy_root / "run"
    assert main(["train", "--config", "tiny", "--root", str(toy_root), "--areas", area,
                 "--set", *SMALL, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "completed: 1 epochs" in text and "toytrain AR@1" in text
    for name in ("model.pth", "last.pth", "config.yaml", "history.json", "scalars.csv"):
        assert (out / name).is_file(), name
    hist = json.loads((out / "history.json").read_text())
    assert hist[0]["epoch"] == 1 and "toytrain" in hist[0]["validation"]
    assert main(["evaluate", "--root", str(toy_root), "--areas", area, "--checkpoint",
                 str(out / "model.pth")]) == 0
    res = capsys.readouterr().out
    assert "untrained" not in res
    # resuming a finished run does nothing more and still succeeds
    assert main(["train", "--config", str(out / "config.yaml"), "--root", str(toy_root),
                 "--areas", area, "--resume", "--out", str(out)]) == 0


def test_train_bad_input_is_one_line(toy_root, capsys):
    area = str(toy_root / "toytrain" / "area.json")
    assert main(["train", "--config", "tiny", "--root", str(toy_root), "--areas", area,
                 "--set", "lrr=1", "--out", str(toy_root / "x")]) == 2
    assert "unknown key" in capsys.readouterr().err
    assert main(["train", "--config", "nope", "--root", str(toy_root), "--areas", area]) == 2
    assert "neither a preset" in capsys.readouterr().err
    assert main(["train", "--config", "tiny", "--root", str(toy_root / "missing"), "--areas",
                 area, "--out", str(toy_root / "y")]) == 2
    assert "not found" in capsys.readouterr().err


def test_train_validates_on_a_held_out_split(toy_root, capsys):
    area = str(toy_root / "toytrain" / "area.json")
    out = toy_root / "held"
    assert main(["train", "--config", "tiny", "--root", str(toy_root), "--areas", area,
                 "--holdout", "0.2", "--set", *SMALL, "epochs=2", "val_every=1",
                 "plateau_patience=1", "--out", str(out)]) == 0
    hist = json.loads((out / "history.json").read_text())
    assert [sorted(h["validation"]) for h in hist] == [["toytrain-holdout"]] * 2
    from minkunext.models import load_pretrained
    assert "holdout 0.2" in load_pretrained(out / "model.pth").contract.protocol
    # trained on the split's training part, fewer submaps than the whole training part
    from minkunext.data.pnv.areas import load_area
    from minkunext.data.pnv.holdout import holdout_split
    from minkunext.data.pnv.tuples import area_training_tuples
    a = load_area(area)
    n = len(holdout_split(toy_root, a, 0.2)[0])
    assert n < len(area_training_tuples(toy_root, a))
    assert f"training minkunext on {n} submaps" in capsys.readouterr().out


@pytest.mark.parametrize("extra, want", [
    (["--no-val"], "--holdout: its split is for validation"),
    (["--tuples", "x.npz"], "--holdout: holds a validation split out of the training parts"),
])
def test_holdout_bad_combinations_are_one_line(toy_root, capsys, extra, want):
    area = str(toy_root / "toytrain" / "area.json")
    assert main(["train", "--config", "tiny", "--root", str(toy_root), "--areas", area,
                 "--holdout", "0.2", *extra, "--out", str(toy_root / "z")]) == 2
    assert want in capsys.readouterr().err
