"""Descriptor indexes for retrieval in large maps: exact L2 (FAISS flat) or approximate IVF-PQ."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Tuple, Union

import numpy as np

from ..atomic import atomic_write_bytes


class DescriptorIndex:
    """``kind='flat'``: exact L2. ``kind='ivfpq'``: inverted lists (``nlist`` centroids, ``nprobe``
    visited) with product quantisation (``m`` sub-vectors of ``nbits`` bits) for maps too large
    for exact search; trained on the descriptors it indexes."""

    def __init__(self, dim: int, kind: str = "flat", nlist: int = 1024, m: int = 64,
                 nbits: int = 8, nprobe: int = 16):
        import faiss
        if kind not in ("flat", "ivfpq"):
            raise ValueError(f"kind: expected 'flat' or 'ivfpq', got {kind!r}")
        if kind == "ivfpq" and dim % m:
            raise ValueError(f"m: {m} does not divide the descriptor size {dim}")
        self.dim, self.kind, self.nprobe = int(dim), kind, int(nprobe)
        if kind == "flat":
            self.index = faiss.IndexFlatL2(self.dim)
        else:
            self.quantizer = faiss.IndexFlatL2(self.dim)
            self.index = faiss.IndexIVFPQ(self.quantizer, self.dim, int(nlist), int(m), int(nbits))

    def add(self, descriptors: np.ndarray) -> "DescriptorIndex":
        x = np.ascontiguousarray(descriptors, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ValueError(f"descriptors: expected [N, {self.dim}], got {x.shape}")
        if not self.index.is_trained:
            self.index.train(x)
        self.index.add(x)
        return self

    def search(self, queries: np.ndarray, k: int) -> Tuple[np.ndarray, np.ndarray]:
        """(squared L2 distances, indices) [len(queries), k]."""
        q = np.ascontiguousarray(queries, dtype=np.float32)
        if q.ndim != 2 or q.shape[1] != self.dim:
            raise ValueError(f"queries: expected [M, {self.dim}], got {q.shape}")
        if self.kind == "ivfpq":
            self.index.nprobe = self.nprobe
        return self.index.search(q, int(k))

    def __len__(self) -> int:
        return int(self.index.ntotal)

    def memory_bytes(self) -> int:
        import faiss
        return int(faiss.serialize_index(self.index).nbytes)

    def save(self, path: Union[str, os.PathLike]) -> None:
        """Write the index atomically (FAISS's own serialisation)."""
        import faiss
        atomic_write_bytes(path, faiss.serialize_index(self.index).tobytes())

    @classmethod
    def load(cls, path: Union[str, os.PathLike], nprobe: int = 16) -> "DescriptorIndex":
        import faiss
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: index file not found")
        try:
            index = faiss.deserialize_index(np.fromfile(path, dtype=np.uint8))
        except RuntimeError as e:
            raise ValueError(f"{path}: not a FAISS index ({e})") from None
        obj = cls.__new__(cls)
        obj.index, obj.dim, obj.nprobe = index, index.d, nprobe
        obj.kind = "ivfpq" if "IVF" in type(index).__name__ else "flat"
        return obj
