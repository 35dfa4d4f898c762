"""Allocation bound for untrusted pickles: the numpy constructors a restricted unpickler admits
may allocate at most ``ALLOC_FACTOR`` x the file's size + ``ALLOC_FLOOR`` bytes in all, and an
array's pickled state must match its declared shape and dtype."""
from __future__ import annotations

import math
from typing import Any, Callable, Dict, Optional

import numpy as np

ALLOC_FACTOR = 16
ALLOC_FLOOR = 32 << 20  # bytes


class AllocationBudget:
    """Bytes the numpy constructors of one load may still allocate."""

    def __init__(self, file_size: int, factor: int = ALLOC_FACTOR, floor: int = ALLOC_FLOOR):
        self.file_size = int(file_size)
        self.limit = int(factor) * self.file_size + int(floor)
        self.used = 0
        self.arrays = 0

    def charge(self, nbytes: int, shape, dtype) -> None:
        self.used += int(nbytes)
        if self.used > self.limit:
            raise ValueError(f"an array of shape {tuple(shape)} and dtype {dtype} would bring the "
                             f"arrays to {self.used} bytes, over the bound of {self.limit} bytes "
                             f"for a {self.file_size}-byte pickle")


def _count(shape: Any) -> int:
    """Element count of a pickled shape (Python ints: cannot overflow), else ValueError."""
    if type(shape) is tuple:  # the common case, without generator overhead
        n = 1
        for d in shape:
            if type(d) is not int or d < 0:
                break
            n *= d
        else:
            return n
    dims = tuple(shape) if isinstance(shape, (tuple, list)) else (shape,)
    if not all(isinstance(d, (int, np.integer)) and not isinstance(d, bool) and int(d) >= 0
               for d in dims):
        raise ValueError(f"array shape {shape!r} is not a tuple of non-negative integers")
    return math.prod(int(d) for d in dims)


class _GuardedArray(np.ndarray):
    """An array being unpickled: its state is checked against the budget before numpy sees it
    (numpy trusts the length of an object array's element list)."""

    _budget: AllocationBudget  # set on the per-load subclass

    def __setstate__(self, state):
        budget = self._budget
        if not isinstance(state, tuple) or len(state) not in (4, 5):
            raise ValueError("array state: expected (version, shape, dtype, fortran, data)")
        shape, dtype, _, data = state[-4:]
        if not isinstance(dtype, np.dtype):
            raise ValueError(f"array state: dtype {dtype!r} is not a numpy dtype")
        n = _count(shape)
        budget.charge(n * dtype.itemsize, shape, dtype)
        if dtype.hasobject:
            if not isinstance(data, list) or len(data) != n:
                raise ValueError(f"array state: an object array of {n} elements needs a list of "
                                 f"{n} items, got {type(data).__name__} of length "
                                 f"{len(data) if hasattr(data, '__len__') else '?'}")
        elif not isinstance(data, (bytes, bytearray)) or len(data) != n * dtype.itemsize:
            raise ValueError(f"array state: {n} elements of {dtype} need {n * dtype.itemsize} "
                             f"bytes of data, got {len(data) if hasattr(data, '__len__') else '?'}")
        super().__setstate__(state)


def _new(cls: type, shape, dtype, *args) -> np.ndarray:
    budget = cls._budget
    dt = np.dtype(float if dtype is None else dtype)
    n = _count(shape)
    budget.charge(n * dt.itemsize, shape if isinstance(shape, (tuple, list)) else (shape,), dt)
    budget.arrays += 1
    return np.ndarray.__new__(cls, shape, dt, *args)


def guarded_constructors(budget: AllocationBudget) -> Dict[str, Callable]:
    """Replacements, by global name, for the numpy constructors an array pickle calls."""
    cls = type("_GuardedArray", (_GuardedArray,), {"_budget": budget})

    def ndarray(shape, dtype=None, *args):
        return _new(cls, shape, dtype, *args)

    def reconstruct(subtype, shape, dtype):
        return _new(cls, shape, dtype)

    return {"ndarray": ndarray, "_reconstruct": reconstruct}


def plain_arrays(obj: Any, budget: Optional[AllocationBudget] = None) -> Any:
    """``obj`` with every guarded array replaced by a plain ndarray view (containers and record
    attributes rebuilt or updated in place; shared references stay shared)."""
    if budget is not None and budget.arrays == 0:
        return obj
    done: Dict[int, Any] = {}

    def walk(x):
        key = id(x)
        if key in done:
            return done[key]
        if isinstance(x, _GuardedArray):
            out = x.view(np.ndarray)
            done[key] = out
            if out.dtype.hasobject:
                for i in np.ndindex(out.shape):
                    out[i] = walk(out[i])
            return out
        if isinstance(x, list):
            done[key] = x
            x[:] = [walk(v) for v in x]
        elif isinstance(x, dict):
            done[key] = x
            for k in list(x):
                x[k] = walk(x[k])
        elif isinstance(x, (tuple, set, frozenset)):
            done[key] = x
            new = type(x)(walk(v) for v in x)
            done[key] = new
            return new
        elif hasattr(x, "__dict__") and not isinstance(x, type):
            done[key] = x
            for k, v in list(vars(x).items()):
                setattr(x, k, walk(v))
        else:
            done[key] = x
        return done[key]

    return walk(obj)
