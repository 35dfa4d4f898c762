"""Resuming a run: its own config, a continuous history, no scheduler warning; the contract of
the run in its model."""
import json
import warnings
from pathlib import Path
from dataclasses import replace

import pytest

from minkunext.data.pnv.tuples import area_training_tuples
from minkunext.models import load_pretrained
from minkunext.training.config import PRESETS, dump_config
from minkunext.training.trainer import Trainer, resume_config
from training_fixtures import toy_training_area

TINY = dict(planes=(4, 4, 8, 8, 8, 8, 4, 4), init_dim=4, descriptor_dim=8)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = tmp_path_factory.mktemp("toyresume")
    area = toy_training_area(root)
    return root, area, area_training_tuples(root, area)


def _cfg(**kw):
    base = replace(PRESETS["tiny"], model_options=dict(TINY), batch_size=8, batch_split_size=4,
                   epochs=2, milestones=(1,), num_workers=0, val_every=1, lr=1e-2,
                   quantization_size=0.02)
    return replace(base, **kw)


def _stopping_at(epoch, batch):
    class Stop(Trainer):  # interrupted as by SIGINT after batch ``batch`` of epoch ``epoch``
        def _train_batch(self, item, b):
            out = super()._train_batch(item, b)
            if self.epoch == epoch and self.batch == batch - 1:
                self._stop = "SIGINT"
            return out
    return Stop


@pytest.fixture(scope="module")
def full(toy, tmp_path_factory):
    """The summary of the uninterrupted run."""
    root, _, ts = toy
    return Trainer(_cfg(), ts, root, tmp_path_factory.mktemp("full"), progress=False).fit()


@pytest.mark.parametrize("where", ["mid", "last"])
def test_resumed_history_is_continuous_and_warning_free(toy, full, tmp_path, where):
    root, area, ts = toy
    n = full["history"][0]["steps"]
    assert n >= 2
    stop_batch = 1 if where == "mid" else n  # after the first, or after the last batch
    out = tmp_path / where
    part = _stopping_at(0, stop_batch)(_cfg(), ts, root, out, progress=False)
    assert part.fit()["status"] == "interrupted"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no lr_scheduler-before-optimizer warning
        again = Trainer(resume_config(out), ts, root, out, progress=False).fit(resume=True)
    assert again["status"] == "completed"
    hist = json.loads((out / "history.json").read_text())
    assert [h["epoch"] for h in hist] == [1, 2]
    assert [h["steps"] for h in hist] == [h["steps"] for h in full["history"]]
    for h, f in zip(hist, full["history"]):
        assert h["loss"] == pytest.approx(f["loss"], rel=1e-4, abs=1e-6)
        assert h["epoch_s"] > 0
    # the final model carries the run's contract
    c = load_pretrained(out / "model.pth").contract
    assert c.quantization_size == 0.02 and c.data_fingerprint.startswith("sha256:")


def test_resume_config_is_the_runs_own(toy, tmp_path):
    (tmp_path / "config.yaml").write_text(dump_config(_cfg()))
    assert resume_config(tmp_path).quantization_size == 0.02
    assert resume_config(tmp_path, overrides=["epochs=5"]).epochs == 5  # may change
    with pytest.raises(ValueError, match=r"--set: lr=0\.5 conflicts with the run's lr=0\.01"):
        resume_config(tmp_path, overrides=["lr=0.5"])
    with pytest.raises(ValueError, match="--config tiny: .* conflicts with the run's"):
        resume_config(tmp_path, "tiny")
    with pytest.raises(FileNotFoundError, match="holds no run to resume"):
        resume_config(tmp_path / "elsewhere")


def test_a_resumed_run_may_move_milestones_it_has_not_reached(toy, full, tmp_path):
    """A run begun without milestones, stopped inside epoch 1 and resumed with milestone 1, is
    the run scheduled (1,) from the start; after two epochs a milestone at 2 is in the past (the
    third epoch's rate is set) and is refused."""
    import shutil

    import torch
    from minkunext.training.trainer import TrainingError
    root, _, ts = toy
    out = tmp_path / "run"
    part = _stopping_at(0, 1)(_cfg(milestones=()), ts, root, out, progress=False)
    assert part.fit()["status"] == "interrupted"
    cfg = resume_config(out, overrides=["milestones=[1]"])
    assert cfg.milestones == (1,)
    again = Trainer(cfg, ts, root, out, progress=False).fit(resume=True)
    assert [h["lr"] for h in again["history"]] == pytest.approx([1e-2, 1e-3])
    assert [h["lr"] for h in again["history"]] == pytest.approx([h["lr"] for h in full["history"]])
    for a, b in zip(again["history"], full["history"]):
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-4, abs=1e-6)
    st = torch.load(out / "last.pth", weights_only=True)
    assert st["scheduler"]["milestones"] == {1: 1}
    done = tmp_path / "done"
    shutil.copytree(Path(full["last"]).parent, done)
    with pytest.raises(TrainingError, match=r"changes the learning rate of the 2 epoch\(s\) "
                       r"already trained \(their milestones \[1\], given \[2\]\)"):
        Trainer(_cfg(epochs=3, milestones=(2,)), ts, root, done, progress=False).fit(resume=True)


def test_the_contract_records_the_training_submaps_frame(tmp_path):
    from minkunext.contract import RELEASED
    from minkunext.data.frame import SubmapFrame
    area = toy_training_area(tmp_path)
    ts = area_training_tuples(tmp_path, area)
    t = Trainer(_cfg(), ts, tmp_path, tmp_path / "a", progress=False)
    assert t.contract.frame == RELEASED.frame and not t.contract.recorded("frame")
    frame = SubmapFrame(crop=30.0, scale="max")
    for run in ("run0", "run1", "run2"):  # as synth / prepare record them
        (tmp_path / "toytrain" / run / "train.build.json").write_text(
            json.dumps({"version": 1, "options": {"frame": frame.to_dict()}}))
    t = Trainer(_cfg(), ts, tmp_path, tmp_path / "b", progress=False)
    assert t.contract.frame == frame and t.contract.recorded("frame")
    assert t.model.contract is t.contract
    other = SubmapFrame(crop=25.0, scale="crop")
    (tmp_path / "toytrain" / "run2" / "train.build.json").write_text(
        json.dumps({"version": 1, "options": {"frame": other.to_dict()}}))
    with pytest.raises(ValueError, match="one model cannot serve both"):
        Trainer(_cfg(), ts, tmp_path, tmp_path / "c", progress=False)


def test_amp_takes_the_precision_names():
    import torch
    from minkunext.embedding import resolve_precision
    from minkunext.training.trainer import _amp_of
    cpu = torch.device("cpu")
    assert _amp_of("fp32", cpu) is None and _amp_of(None, cpu) is None
    assert _amp_of("bf16", cpu) == "bf16"
    assert _amp_of("auto", cpu) == ("bf16" if resolve_precision("auto", cpu) == "bf16" else None)
