"""Restricted unpickling: plain containers and numbers only (pickles are code; never load them
with ``pickle.load`` as it is)."""
from __future__ import annotations

import os
import pickle
from pathlib import Path
from typing import Any, Dict, Tuple, Union

import numpy as np

from ..atomic import atomic_write_bytes
from .pickle_guard import AllocationBudget, guarded_constructors, plain_arrays

_NUMPY = {
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy", "ndarray"), ("numpy", "dtype"), ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
}


class TrainingTuple:
    """A MinkLoc-style training record (id, timestamp, rel_scan_filepath, positives,
    non_negatives, position), rebuilt from its pickled attributes only."""

    _FIELDS = ("id", "timestamp", "rel_scan_filepath", "positives", "non_negatives", "position")

    def __init__(self, id: int = 0, timestamp: int = 0, rel_scan_filepath: str = "",
                 positives=None, non_negatives=None, position=None):
        self.id, self.timestamp, self.rel_scan_filepath = id, timestamp, rel_scan_filepath
        self.positives = np.asarray(positives if positives is not None else [], dtype=np.int64)
        self.non_negatives = np.asarray(non_negatives if non_negatives is not None else [],
                                        dtype=np.int64)
        self.position = np.asarray(position if position is not None else [0.0, 0.0])

    def __setstate__(self, state: Dict[str, Any]) -> None:
        if not isinstance(state, dict):
            raise pickle.UnpicklingError("TrainingTuple: expected an attribute dict")
        self.__init__(**{k: state.get(k) for k in self._FIELDS if k in state})


class _Restricted(pickle.Unpickler):
    def __init__(self, f, allow_numpy: bool, allow_tuples: bool, budget: AllocationBudget):
        super().__init__(f)
        self.allow_numpy, self.allow_tuples = allow_numpy, allow_tuples
        self.guarded = guarded_constructors(budget)

    def find_class(self, module: str, name: str):
        if self.allow_numpy and (module, name) in _NUMPY:
            return self.guarded.get(name) or super().find_class(module, name)
        if self.allow_tuples and name == "TrainingTuple":
            return TrainingTuple
        raise pickle.UnpicklingError(f"refusing to load global {module}.{name}")


def safe_load(path: Union[str, os.PathLike], allow_numpy: bool = False,
              allow_training_tuples: bool = False) -> Any:
    """Load a pickle that may hold only plain containers, strings and numbers (optionally numpy
    arrays and TrainingTuple records); anything else raises ValueError naming the file, as does
    a pickle whose arrays would allocate more than a bound proportional to its size."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: pickle not found")
    try:
        with open(path, "rb") as f:
            budget = AllocationBudget(os.fstat(f.fileno()).st_size)
            return plain_arrays(_Restricted(f, allow_numpy, allow_training_tuples, budget).load(),
                                budget)
    except (pickle.UnpicklingError, EOFError, AttributeError, TypeError, ValueError,
            MemoryError, RecursionError, OverflowError, IndexError, KeyError) as e:
        raise ValueError(f"{path}: not a safe pickle of plain data "
                         f"({type(e).__name__}: {e})") from None


def dump(obj: Any, path: Union[str, os.PathLike]) -> None:
    """Pickle plain data atomically (protocol 4, readable by the released code)."""
    atomic_write_bytes(path, pickle.dumps(obj, protocol=4))


__all__: Tuple[str, ...] = ("safe_load", "dump", "TrainingTuple")
