"""The learning-rate drop on a validation plateau: multiply the rate by ``gamma`` when the
validation AR@1 has not risen ``min_delta`` points above its best for ``patience`` validations."""
from __future__ import annotations

from typing import Dict, Optional


class PlateauDrop:
    """Decides, one validation at a time, whether the learning rate drops now."""

    def __init__(self, patience: int, min_delta: float, max_drops: int) -> None:
        if patience < 1 or max_drops < 0 or min_delta < 0:
            raise ValueError(f"plateau: patience >= 1, min_delta >= 0, max_drops >= 0 expected, "
                             f"got {patience}, {min_delta}, {max_drops}")
        self.patience, self.min_delta, self.max_drops = patience, min_delta, max_drops
        self.best: Optional[float] = None
        self.since = 0  # validations since the best rose by min_delta
        self.drops = 0

    def update(self, ar1: float) -> bool:
        """Take one validation's AR@1; True when the rate drops after it. After a drop the
        plateau is measured afresh from that validation."""
        if self.best is None or ar1 >= self.best + self.min_delta:
            self.best, self.since = ar1, 0
            return False
        self.since += 1
        if self.since < self.patience or self.drops >= self.max_drops:
            return False
        self.drops += 1
        self.best, self.since = ar1, 0
        return True

    def state_dict(self) -> Dict:
        return {"best": self.best, "since": self.since, "drops": self.drops}

    def load_state_dict(self, st: Dict) -> None:
        self.best, self.since, self.drops = st["best"], int(st["since"]), int(st["drops"])
