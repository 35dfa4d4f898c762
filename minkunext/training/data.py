"""Training data: clouds of a TrainingSet, and whole augmented, quantised batches prepared in
worker processes (deterministic in seed, epoch, batch and position, whichever process runs it)."""
from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from ..data.pnv import read_submap
from ..data.pnv.tuples import TrainingSet
from ..sparse import SparseTensor, quantize
from .augmentation import AugmentationConfig, augment_batch, augment_cloud

_BATCH_STREAM = 1 << 30  # rng stream id of the per-batch transforms


class CloudSource:
    """The benchmark submaps named by a TrainingSet, read from ``root`` (optionally cached)."""

    def __init__(self, root, training_set: TrainingSet, points_per_submap: int = 4096,
                 cache: bool = False):
        self.root = Path(root)
        self.paths = list(training_set.paths)
        self.points = points_per_submap
        self._cache: Optional[List[np.ndarray]] = None
        missing = [p for p in self.paths if not (self.root / p).is_file()]
        if missing:
            raise FileNotFoundError(
                f"{self.root}: {len(missing)} training submap(s) named by the tuples are missing, "
                f"e.g. {missing[0]}" + (f", {missing[1]}" if len(missing) > 1 else ""))
        if cache:
            self._cache = [self._read(i) for i in range(len(self.paths))]

    def _read(self, i: int) -> np.ndarray:
        return read_submap(self.root / self.paths[i], self.points).astype(np.float32)

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, i: int) -> np.ndarray:
        return self._cache[i] if self._cache is not None else self._read(i)


def prepare_clouds(source: CloudSource, indices: Sequence[int], positions: Sequence[int],
                   aug: Optional[AugmentationConfig], seed: int, epoch: int,
                   batch_no: int) -> List[np.ndarray]:
    """Clouds of ``indices`` (at ``positions`` of the global batch) with the augmentation of that
    batch: per cloud from rng (seed, epoch, batch, position), per batch from (seed, epoch, batch)."""
    clouds = [source[int(i)] for i in indices]
    if aug is None or not aug.active:
        return clouds
    clouds = [augment_cloud(c, aug, np.random.default_rng([seed, epoch, batch_no, int(p)]))
              for c, p in zip(clouds, positions)]
    return augment_batch(clouds, aug, np.random.default_rng([seed, epoch, batch_no, _BATCH_STREAM]))


class BatchDataset(torch.utils.data.Dataset):
    """Item ``(epoch, batch_no, indices, positions)``: this process's share (``indices`` at
    ``positions`` of the global batch) of global batch ``batch_no`` of ``epoch``, augmented and
    quantised: ``{"batch_no", "coords": list of int [M_i, 3]}``. The key names the epoch, so one
    set of loader workers serves every epoch (forked once, while the trainer's heap is small:
    a worker forked anew each epoch shares the grown heap copy-on-write, and every write the
    training process makes to it then copies a page: docs/performance-notes.md)."""

    def __init__(self, source: CloudSource, aug: Optional[AugmentationConfig],
                 quantization_size: float, seed: int):
        self.source, self.aug = source, aug
        self.q, self.seed = quantization_size, seed

    def __getitem__(self, key: Tuple[int, int, Sequence[int], Sequence[int]]) -> Dict[str, object]:
        epoch, batch_no, indices, positions = key
        clouds = prepare_clouds(self.source, indices, positions, self.aug, self.seed, epoch,
                                batch_no)
        coords = [compact_coords(quantize(c, self.q)[0]) for c in clouds]
        return {"batch_no": batch_no, "coords": coords}


class EpochKeys(torch.utils.data.Sampler):
    """The keys of :class:`BatchDataset` the loader fetches, replaced before each epoch."""

    def __init__(self) -> None:
        self.keys: List[Tuple[int, int, Tuple[int, ...], Tuple[int, ...]]] = []

    def __iter__(self):
        return iter(self.keys)  # replaced, never changed in place: no copy needed

    def __len__(self) -> int:
        return len(self.keys)


def compact_coords(coords: torch.Tensor) -> torch.Tensor:
    """Integer cells in the narrowest of int16 / int32 / int64 that holds them: a batch of 2048
    clouds waits for its chunks in a quarter of the int64 memory (and crosses from the loader
    workers in a quarter of the bytes)."""
    if coords.numel() == 0:
        return coords
    lo, hi = int(coords.min()), int(coords.max())
    for dtype in (torch.int16, torch.int32):
        info = torch.iinfo(dtype)
        if info.min <= lo and hi <= info.max:
            return coords.to(dtype)
    return coords


def to_sparse(coords: Sequence[torch.Tensor], device: torch.device) -> SparseTensor:
    """A batch SparseTensor (one feature equal to 1 per cell) of quantised clouds."""
    parts = [torch.cat([torch.full((c.shape[0], 1), b, dtype=torch.long), c.long()], 1)
             for b, c in enumerate(coords)]
    cat = torch.cat(parts).to(device, non_blocking=True)
    feats = torch.ones(cat.shape[0], 1, device=device)
    return SparseTensor(cat, feats, stride=1, batch_size=len(coords))
