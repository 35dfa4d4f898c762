"""Batches of positive pairs (MinkLoc3Dv2's sampler) and the in-batch masks of a batch."""
from __future__ import annotations

from typing import Iterator, List, Optional, Sequence, Tuple

import numpy as np
import torch

from ..data.pnv.tuples import TrainingSet


class PairBatchSampler:
    """Batches of ``batch_size`` training indices formed of pairs, rebuilt every epoch.

    Repeatedly: take a random unused element; skip it when it has no positive; else add it and a
    random unused positive of it (any positive when every one is used). A batch is flushed when
    full; a last smaller batch is kept when it holds at least two pairs. A training set smaller
    than the batch gives one batch of all usable elements. Deterministic in (seed, epoch).
    ``rank`` / ``world_size`` shard every batch evenly across processes (torch DDP).
    """

    def __init__(self, training_set: TrainingSet, batch_size: int, seed: int = 0,
                 rank: int = 0, world_size: int = 1, max_batches: Optional[int] = None):
        if batch_size < 4 or batch_size % 2:
            raise ValueError(f"batch_size: expected an even number >= 4, got {batch_size}")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank: expected 0 <= rank < world_size ({world_size}), got {rank}")
        self.ts = training_set
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.rank, self.world_size = int(rank), int(world_size)
        self.max_batches = max_batches
        self.epoch = 0
        self.num_skipped = 0  # elements without a positive, in the last generated epoch

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def generate(self, epoch: Optional[int] = None) -> List[List[int]]:
        """The global batches of an epoch (the same on every rank)."""
        epoch = self.epoch if epoch is None else int(epoch)
        rng = np.random.default_rng([self.seed, epoch])
        n = len(self.ts)
        order = rng.permutation(n)
        used = np.zeros(n, dtype=bool)
        batches: List[List[int]] = []
        current: List[int] = []
        skipped = 0
        for e in order:
            if used[e]:
                continue
            used[e] = True
            positives = self.ts.positives(int(e))
            if len(positives) == 0:
                skipped += 1
                continue
            free = positives[~used[positives]]
            second = int(rng.choice(free if len(free) else positives))
            used[second] = True
            current += [int(e), second]
            if len(current) >= self.batch_size:
                batches.append(current)
                current = []
                if self.max_batches is not None and len(batches) >= self.max_batches:
                    break
        if len(current) >= 4 and (self.max_batches is None or len(batches) < self.max_batches):
            batches.append(current)
        self.num_skipped = skipped
        return batches

    def shard_bounds(self, n: int) -> Tuple[int, int]:
        """[start, end) of this rank's contiguous share of a global batch of ``n`` (shares differ
        by at most one)."""
        bounds = np.linspace(0, n, self.world_size + 1).round().astype(int)
        return int(bounds[self.rank]), int(bounds[self.rank + 1])

    def shard(self, batch: Sequence[int]) -> List[int]:
        """This rank's slice of a global batch (see :meth:`shard_bounds`)."""
        start, end = self.shard_bounds(len(batch))
        return list(batch[start:end])

    def __iter__(self) -> Iterator[List[int]]:
        for batch in self.generate():
            yield batch

    def __len__(self) -> int:
        return len(self.generate())


def batch_masks(training_set: TrainingSet, batch: Sequence[int]) -> Tuple[torch.Tensor, torch.Tensor]:
    """(positives, negatives) boolean [B, B] masks of a batch: z is a positive of q when it is in
    q's positives, a negative when it is outside q's non-negatives; False on the diagonal and for
    repeated elements."""
    idx = np.asarray(batch, dtype=np.int64)
    b = len(idx)
    pos = np.zeros((b, b), dtype=bool)
    nonneg = np.zeros((b, b), dtype=bool)
    for r, q in enumerate(idx):
        pos[r] = np.isin(idx, training_set.positives(int(q)))
        nonneg[r] = np.isin(idx, training_set.non_negatives(int(q)))
    same = idx[:, None] == idx[None, :]
    pos &= ~same
    neg = ~nonneg & ~same
    return torch.from_numpy(pos), torch.from_numpy(neg)

