"""Dense references for the sparse convolutions: torch.nn.functional on the occupied grid."""
from __future__ import annotations

import torch
import torch.nn.functional as F

from minkunext.sparse import SparseTensor


def _dense_weight(weight: torch.Tensor, k: int, transposed: bool) -> torch.Tensor:
    # sparse W[i] is (Cin, Cout) with i = a + k b + k^2 c for offset (a, b, c) along (x, y, z)
    kv, cin, cout = weight.shape
    w = weight.reshape(k, k, k, cin, cout)  # [c, b, a, Cin, Cout]
    w = w.permute(3, 4, 2, 1, 0)  # [Cin, Cout, a, b, c]
    return w.contiguous() if transposed else w.transpose(0, 1).contiguous()


def _to_dense(x: SparseTensor, unit: int, shift: torch.Tensor, size):
    c = x.coords[:, 1:] // unit + shift
    dense = x.feats.new_zeros(x.batch_size, x.num_channels, *size)
    dense[x.coords[:, 0], :, c[:, 0], c[:, 1], c[:, 2]] = x.feats
    return dense


def dense_conv(x: SparseTensor, weight: torch.Tensor, k: int, stride: int, dilation: int,
               out_coords: torch.Tensor) -> torch.Tensor:
    """Reference for Conv3d: values at ``out_coords`` of F.conv3d on the dense grid."""
    ts = x.stride
    r = (k - 1) // 2 if k % 2 else 0
    c = x.coords[:, 1:] // ts
    lo = c.min(0).values
    m = -(torch.div(lo - r * dilation - 2 * k * dilation, stride, rounding_mode="floor"))
    shift = stride * m + r * dilation
    size = (c.max(0).values + shift + 2 * k * dilation + 2).tolist()
    dense = _to_dense(x, ts, shift, size)
    y = F.conv3d(dense, _dense_weight(weight, k, False), stride=stride, dilation=dilation)
    q = (out_coords[:, 1:] // ts - r * dilation + shift) // stride
    return y[out_coords[:, 0], :, q[:, 0], q[:, 1], q[:, 2]]


def dense_conv_transpose(x: SparseTensor, weight: torch.Tensor, k: int, stride: int, dilation: int,
                         out_coords: torch.Tensor) -> torch.Tensor:
    """Reference for ConvTranspose3d: values at ``out_coords`` of F.conv_transpose3d."""
    ts_f = x.stride // stride
    r = (k - 1) // 2 if k % 2 else 0
    c = x.coords[:, 1:] // x.stride  # coarse units
    lo = c.min(0).values
    m = -lo + 1
    size = (c.max(0).values + m + 1).tolist()
    dense = _to_dense(x, x.stride, m, size)
    y = F.conv_transpose3d(dense, _dense_weight(weight, k, True), stride=stride, dilation=dilation)
    f = out_coords[:, 1:] // ts_f + r * dilation + stride * m
    return y[out_coords[:, 0], :, f[:, 0], f[:, 1], f[:, 2]]
