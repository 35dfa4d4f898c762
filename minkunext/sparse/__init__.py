"""Plain-PyTorch sparse 3D convolutions in MinkowskiEngine's layout (CPU and CUDA alike)."""
from .conv import Conv3d, ConvTranspose3d
from .coords import CoordinateManager, CoordinateSet
from .kernel_map import KernelMap, build_kernel_map, kernel_offsets
from .nn import (GELU, BatchNorm, GlobalAvgPool, GlobalMaxPool, LayerNorm, ReLU, cat,
                 global_avg_pool, global_max_pool)
from .quantize import collate, quantize
from .tensor import SparseTensor

__all__ = [
    "SparseTensor", "CoordinateManager", "CoordinateSet", "KernelMap", "build_kernel_map",
    "kernel_offsets", "Conv3d", "ConvTranspose3d", "BatchNorm", "LayerNorm", "ReLU", "GELU", "cat",
    "global_avg_pool", "global_max_pool", "GlobalAvgPool", "GlobalMaxPool", "quantize", "collate",
]
