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
