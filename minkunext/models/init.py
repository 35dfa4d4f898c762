"""Initialisation of the released networks (MinkowskiEngine 0.5.4 semantics)."""
from __future__ import annotations

import math

import torch
from torch import nn

from ..sparse import Conv3d, ConvTranspose3d


INIT_SCHEMES = ("released", "kaiming")


def initialise_(model: nn.Module, scheme: str = "released") -> None:
    """``released``: :func:`released_init_`. ``kaiming``: every conv and transposed-conv kernel
    Kaiming normal with fan_out = k^3 * Cout, biases zero (trains faster from scratch in minutes:
    see the ``demo`` training preset); BatchNorm 1 / 0 in both."""
    if scheme == "released":
        released_init_(model)
        return
    if scheme != "kaiming":
        raise ValueError(f"init: unknown scheme {scheme!r}, expected one of {INIT_SCHEMES}")
    for m in model.modules():
        if isinstance(m, (Conv3d, ConvTranspose3d)):
            with torch.no_grad():
                m.weight.normal_(0.0, math.sqrt(2.0 / (m.kernel_volume * m.out_channels)))
                if m.bias is not None:
                    m.bias.zero_()
        elif isinstance(m, nn.BatchNorm1d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


def released_init_(model: nn.Module) -> None:
    """As the released code on MinkowskiEngine 0.5.4: every conv and transposed conv starts from
    ME's uniform default, then only (non-transposed) convolution kernels get ME's Kaiming normal;
    biases and transposed kernels keep the uniform draw; BatchNorm weight 1, bias 0; LayerNorm
    weight 1, bias 0; GeM p = its initial value."""
    for m in model.modules():
        if isinstance(m, (Conv3d, ConvTranspose3d)):
            m.reset_parameters()
            if isinstance(m, Conv3d):
                m.kaiming_init_()
        elif isinstance(m, nn.BatchNorm1d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
