"""Training logs: a CSV always, TensorBoard scalars when the package is installed."""
from __future__ import annotations

import csv
import logging
from pathlib import Path
from typing import Dict, Optional

log = logging.getLogger(__name__)


class ScalarLog:
    """``add(tag, value, step)`` -> ``scalars.csv`` (tag, step, value) and TensorBoard if asked."""

    def __init__(self, folder, tensorboard: bool = True, resume: bool = False):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self.folder / "scalars.csv"
        new = not (resume and path.is_file())
        self._file = open(path, "w" if new else "a", newline="")
        self._csv = csv.writer(self._file)
        if new:
            self._csv.writerow(["tag", "step", "value"])
        self._tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
                self._tb = SummaryWriter(str(self.folder / "tensorboard"))
            except ImportError:
                log.info("tensorboard is not installed: scalars go to %s only", path)

    def add(self, tag: str, value: float, step: int) -> None:
        self._csv.writerow([tag, step, f"{float(value):.8g}"])
        if self._tb is not None:
            self._tb.add_scalar(tag, float(value), step)

    def add_many(self, prefix: str, values: Dict[str, float], step: int) -> None:
        for k, v in values.items():
            self.add(f"{prefix}/{k}", v, step)

    def flush(self) -> None:
        self._file.flush()
        if self._tb is not None:
            self._tb.flush()

    def close(self) -> None:
        self.flush()
        self._file.close()
        if self._tb is not None:
            self._tb.close()

    def __enter__(self) -> "ScalarLog":
        return self

    def __exit__(self, *exc) -> Optional[bool]:
        self.close()
        return None
