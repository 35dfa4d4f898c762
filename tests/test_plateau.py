"""The learning-rate drop on a validation plateau: the rule on scripted AR@1 sequences, the
trainer applying it (and only at due validations), the state surviving a resume, refusals."""
from dataclasses import replace

import pytest

from minkunext.data.pnv.tuples import area_training_tuples
from minkunext.training.config import PRESETS
from minkunext.training.plateau import PlateauDrop
from minkunext.training.trainer import Trainer
from training_fixtures import toy_training_area

TINY = dict(planes=(4, 4, 8, 8, 8, 8, 4, 4), init_dim=4, descriptor_dim=8)


def _drops(seq, patience=2, min_delta=0.5, max_drops=1):
    p = PlateauDrop(patience, min_delta, max_drops)
    return [i for i, v in enumerate(seq) if p.update(v)]


@pytest.mark.parametrize("seq, max_drops, want", [
    ([10, 12, 12.2, 12.4, 13, 13.1, 13.2], 1, [3]),  # 12.2, 12.4 < 12 + 0.5: drop at 12.4
    ([10, 12, 12.2, 12.4, 13, 13.1, 13.2], 2, [3, 6]),  # measured afresh from 12.4
    ([10, 11, 12, 13, 14, 15], 1, []),  # rising by >= 0.5 each time
    ([10, 10.5, 11.0, 11.5], 1, []),  # a rise of exactly min_delta counts
    ([20, 15, 14, 25, 24], 1, [2]),  # below the best counts as no rise
])
def test_rule_on_scripted_sequences(seq, max_drops, want):
    assert _drops(seq, max_drops=max_drops) == want


def test_rule_state_round_trips():
    a = PlateauDrop(3, 0.5, 2)
    for v in (10, 12, 11):
        a.update(v)
    b = PlateauDrop(3, 0.5, 2)
    b.load_state_dict(a.state_dict())
    assert [a.update(v) for v in (11, 11, 11, 11)] == [b.update(v) for v in (11, 11, 11, 11)]
    with pytest.raises(ValueError, match="patience >= 1"):
        PlateauDrop(0, 0.5, 1)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = tmp_path_factory.mktemp("toyplateau")
    area = toy_training_area(root)
    return root, area, area_training_tuples(root, area)


def _cfg(**kw):
    base = replace(PRESETS["tiny"], model_options=dict(TINY), batch_size=8, batch_split_size=4,
                   epochs=6, milestones=(100,), num_workers=0, val_every=1, lr=1e-2,
                   quantization_size=0.02, plateau_patience=2, gamma=0.5)
    return replace(base, **kw)


SCRIPT = [10.0, 20.0, 20.1, 20.2, 30.0, 30.0, 30.0, 30.0]


class Scripted(Trainer):
    """Validation AR@1 read from SCRIPT, one value per validation."""

    def validate(self):
        self.calls = getattr(self, "calls", 0) + 1
        return {"toy": {"ar@1": SCRIPT[self.epoch - 1], "ar@1%": 0.0, "recall_at_n": []}}


def test_trainer_drops_the_rate_after_the_plateau(toy, tmp_path):
    root, area, ts = toy
    s = Scripted(_cfg(), ts, root, tmp_path / "run", val_areas=[(root, area)],
                 progress=False).fit()
    lrs = [h["lr"] for h in s["history"]]
    # epochs 3 and 4 are no rise over 20.0: the rate drops after epoch 4
    assert lrs == [1e-2] * 4 + [5e-3] * 2
    assert [h["epoch"] for h in s["history"] if "lr_drop_to" in h] == [4]
    assert s["history"][3]["lr_drop_to"] == pytest.approx(5e-3)


def test_plateau_state_survives_a_resume(toy, tmp_path):
    root, area, ts = toy
    whole = Scripted(_cfg(), ts, root, tmp_path / "whole", val_areas=[(root, area)],
                     progress=False).fit()
    out = tmp_path / "parts"
    Scripted(_cfg(epochs=3), ts, root, out, val_areas=[(root, area)], progress=False).fit()
    s = Scripted(_cfg(), ts, root, out, val_areas=[(root, area)],
                 progress=False).fit(resume=True)
    assert [h["lr"] for h in s["history"]] == [h["lr"] for h in whole["history"]]


def test_only_due_validations_count(toy, tmp_path):
    """With val_every=2 the rule sees epochs 2, 4, 6 (20.0, 20.2, 30.0): no drop, though the
    final validation of a shorter run would otherwise add one."""
    root, area, ts = toy
    s = Scripted(_cfg(val_every=2), ts, root, tmp_path / "r", val_areas=[(root, area)],
                 progress=False).fit()
    assert all("lr_drop_to" not in h for h in s["history"])
    assert [h["lr"] for h in s["history"]] == [1e-2] * 6


def test_plateau_without_validation_is_refused(toy, tmp_path):
    root, area, ts = toy
    with pytest.raises(ValueError, match="plateau_patience: .*val_every >= 1"):
        Trainer(_cfg(), ts, root, tmp_path / "a", val_areas=[], progress=False)
    with pytest.raises(ValueError, match="plateau_patience: .*val_every=0"):
        Trainer(_cfg(val_every=0), ts, root, tmp_path / "b", val_areas=[(root, area)],
                progress=False)
