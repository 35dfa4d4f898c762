"""MinkUNeXt: a U-Net of sparse convolutions with MinkNeXt blocks and GeM pooling.

Module names follow the released code (``conv0p1s1``, ``bn0``, ``conv1p1s2`` ... ``block1`` ...
``convtr4p16s2``, ``bntr4`` ... ``final``, ``GeM_pool``), so the authors' checkpoints map key for key.
The descriptor is not L2-normalised. With 3 skip connections (the released model) the output stays
at tensor stride 2: only three of the four transposed convolutions of a full U-Net exist.
"""
from __future__ import annotations

from typing import Any, Dict, Optional, Sequence

import torch
from torch import nn

from ..sparse import BatchNorm, Conv3d, ConvTranspose3d, ReLU, SparseTensor, cat
from .blocks import make_block
from .gem import GeM
from .init import initialise_


class MinkUNeXt(nn.Module):
    """The U-Net: stem, 4 encoder stages (conv k2 s2, BN, ReLU, blocks), ``num_skips`` decoder
    stages (transposed conv k2 s2, BN, ReLU, concat [decoder, skip], blocks), conv k1 + bias, GeM.

    ``planes``: 4 encoder widths then 4 decoder widths; ``layers``: blocks per stage (8 numbers);
    ``block``: block kind, ``block_options``: its knobs (see :mod:`minkunext.models.blocks`).
    """

    def __init__(self, in_channels: int = 1, descriptor_dim: int = 512,
                 planes: Sequence[int] = (32, 64, 128, 256, 192, 192, 128, 128),
                 layers: Sequence[int] = (1, 1, 1, 1, 1, 1, 1, 1), init_dim: int = 32,
                 num_skips: int = 3, stem_kernel: int = 5, stem_stride: int = 1,
                 block: str = "minknext", block_options: Optional[Dict[str, Any]] = None,
                 gem_p: float = 3.0, gem_eps: float = 1e-6, init: str = "released"):
        super().__init__()
        planes, layers = tuple(int(p) for p in planes), tuple(int(n) for n in layers)
        if len(planes) != 8 or len(layers) != 8:
            raise ValueError(f"planes / layers: expected 8 numbers each, got {planes} / {layers}")
        if not 1 <= num_skips <= 4:
            raise ValueError(f"num_skips: expected 1..4, got {num_skips}")
        self.num_skips = num_skips
        self.descriptor_dim = descriptor_dim
        opts = dict(block_options or {})

        def stage(inp: int, out: int, n: int) -> nn.Sequential:
            return nn.Sequential(*[make_block(block, inp if i == 0 else out, out, **opts)
                                   for i in range(max(n, 0))])

        self.conv0p1s1 = Conv3d(in_channels, init_dim, stem_kernel, stride=stem_stride)
        self.bn0 = BatchNorm(init_dim)
        enc_in = init_dim
        enc_out = []
        for i in range(4):  # encoder: conv{i+1}p{2^i}s2, bn{i+1}, block{i+1}
            setattr(self, f"conv{i + 1}p{2 ** i}s2", Conv3d(enc_in, enc_in, 2, stride=2))
            setattr(self, f"bn{i + 1}", BatchNorm(enc_in))
            setattr(self, f"block{i + 1}", stage(enc_in, planes[i], layers[i]))
            enc_in = planes[i] if layers[i] > 0 else enc_in
            enc_out.append(enc_in)
        skip_dims = [enc_out[2], enc_out[1], enc_out[0], init_dim]
        dec_in = enc_in
        for j in range(num_skips):  # decoder: convtr{4+j}p{16/2^j}s2, bntr{4+j}, block{5+j}
            setattr(self, f"convtr{4 + j}p{16 // 2 ** j}s2",
                    ConvTranspose3d(dec_in, planes[4 + j], 2, stride=2))
            setattr(self, f"bntr{4 + j}", BatchNorm(planes[4 + j]))
            setattr(self, f"block{5 + j}", stage(planes[4 + j] + skip_dims[j], planes[4 + j],
                                                  layers[4 + j]))
            dec_in = planes[4 + j]
        self.relu = ReLU()
        self.final = Conv3d(dec_in, descriptor_dim, 1, bias=True)
        self.GeM_pool = GeM(gem_p, gem_eps)
        self.init = init
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """The ``init`` scheme: ``released`` (default, as the authors' code) or ``kaiming``."""
        initialise_(self, self.init)

    def features(self, x: SparseTensor) -> SparseTensor:
        """Per-cell features before pooling (at tensor stride 2 with 3 skips)."""
        out = self.relu(self.bn0(self.conv0p1s1(x)))
        skips = [out]
        for i in range(4):
            out = self.relu(getattr(self, f"bn{i + 1}")(getattr(self, f"conv{i + 1}p{2 ** i}s2")(out)))
            out = getattr(self, f"block{i + 1}")(out)
            skips.append(out)
        for j in range(self.num_skips):
            skip = skips[3 - j]
            up = getattr(self, f"convtr{4 + j}p{16 // 2 ** j}s2")
            out = self.relu(getattr(self, f"bntr{4 + j}")(up(out, skip)))
            out = getattr(self, f"block{5 + j}")(cat(out, skip))
        return self.final(out)

    def forward(self, x: SparseTensor) -> torch.Tensor:
        """Descriptors [batch_size, descriptor_dim] (not L2-normalised)."""
        return self.GeM_pool(self.features(x))
