"""Checkpoints: the authors' MinkowskiEngine state_dicts and our own format.

Authors' layout (MinkUNeXt as released): convolution kernels are ``<module>.kernel`` of shape
(k^3, Cin, Cout), except k=1 stride-1 kernels stored 2-D (Cin, Cout); ``final.bias`` is (1, Cout);
BatchNorm keys are ``<module>.bn.*``; LayerNorm keys ``<module>.{weight,bias}``; ``GeM_pool.p``.
Our modules carry the same names with ``weight`` for ``kernel``, so the mapping is a rename plus a
reshape of the 2-D kernels. ``convtr7p2s2``, ``bntr7`` and ``block8`` are in the released weights
but never called by its forward; they are dropped.
"""
from __future__ import annotations

import io
import os
import re
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Union

import torch
from torch import nn

from .. import __version__
from ..atomic import atomic_write_bytes
from .registry import create_model, model_config

FORMAT = "minkunext-checkpoint"
FORMAT_VERSION = 1
_UNUSED = ("convtr7p2s2.", "bntr7.", "block8.")

StateSource = Union[str, os.PathLike, Mapping[str, torch.Tensor]]


class CheckpointError(ValueError):
    """A checkpoint does not fit the model it is loaded into."""


def _load_file(path: Union[str, os.PathLike]) -> Any:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint file not found")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - report which file and why
        raise CheckpointError(f"{path}: not a loadable weights-only checkpoint ({e})") from None


def _unwrap(obj: Any, where: str) -> Dict[str, torch.Tensor]:
    if isinstance(obj, Mapping):
        for key in ("model_state_dict", "state_dict", "model"):
            if key in obj and isinstance(obj[key], Mapping):
                obj = obj[key]
                break
    if not isinstance(obj, Mapping) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise CheckpointError(f"{where}: expected a state_dict of tensors")
    return {re.sub(r"^module\.", "", k): v for k, v in obj.items()}


def _kernel_width(sd: Mapping[str, torch.Tensor], key: str) -> Optional[int]:
    t = sd.get(key)
    return None if t is None else int(t.shape[-1])


def infer_minkunext_config(sd: Mapping[str, torch.Tensor], name: str = "minkunext") -> Dict[str, Any]:
    """Channel widths, stage depths and descriptor size of an authors' state_dict."""
    cfg = model_config(name)
    if "conv0p1s1.kernel" not in sd or "final.kernel" not in sd:
        raise CheckpointError("state_dict: no 'conv0p1s1.kernel' / 'final.kernel': not a "
                              "MinkUNeXt checkpoint in the authors' layout")
    stem = sd["conv0p1s1.kernel"]
    stem = stem if stem.dim() == 3 else stem.unsqueeze(0)
    cfg["in_channels"], cfg["init_dim"] = int(stem.shape[1]), int(stem.shape[2])
    cfg["stem_kernel"] = round(stem.shape[0] ** (1 / 3))
    planes, layers = list(cfg["planes"]), list(cfg["layers"])
    for i in range(8):
        first = _kernel_width(sd, f"block{i + 1}.0.conv.kernel") or _kernel_width(
            sd, f"block{i + 1}.0.conv1.kernel")
        if first is not None:
            planes[i] = first
            layers[i] = len({int(m.group(1)) for k in sd
                             if (m := re.match(rf"block{i + 1}\.(\d+)\.", k))})
    for j in range(4):
        w = _kernel_width(sd, f"convtr{4 + j}p{16 // 2 ** j}s2.kernel")
        if w is not None:
            planes[4 + j] = w
    cfg["planes"], cfg["layers"] = tuple(planes), tuple(layers)
    cfg["descriptor_dim"] = int(sd["final.kernel"].shape[-1])
    pw = sd.get("block1.0.pwconv1.kernel")
    if pw is not None and cfg.get("block") == "minknext":
        opts = dict(cfg.get("block_options") or {})
        opts["expansion"] = int(pw.shape[2]) // int(pw.shape[1])
        first = sd["block1.0.conv.kernel"]
        opts["first_kernel"] = 1 if first.dim() == 2 else round(first.shape[0] ** (1 / 3))
        cfg["block_options"] = opts
    return cfg


def authors_to_ours(sd: Mapping[str, torch.Tensor], model: nn.Module) -> Dict[str, torch.Tensor]:
    """Rename / reshape an authors' state_dict onto ``model``'s keys (unused modules dropped)."""
    ours = model.state_dict()
    used_prefixes = {k.split(".")[0] for k in ours}
    out: Dict[str, torch.Tensor] = {}
    for key, value in sd.items():
        if key.startswith(_UNUSED) and key.split(".")[0] not in used_prefixes:
            continue
        new = key[: -len(".kernel")] + ".weight" if key.endswith(".kernel") else key
        target = ours.get(new)
        if target is not None and key.endswith(".kernel") and value.dim() == 2 and target.dim() == 3:
            value = value.unsqueeze(0)  # MinkowskiEngine stores k=1 kernels 2-D
        out[new] = value
    return out


def check_and_load(model: nn.Module, sd: Mapping[str, torch.Tensor], where: str) -> None:
    """Load ``sd`` into ``model`` or raise listing missing / unexpected / wrongly shaped keys."""
    ours = model.state_dict()
    missing = sorted(set(ours) - set(sd))
    unexpected = sorted(set(sd) - set(ours))
    shapes = sorted(f"{k}: checkpoint {tuple(sd[k].shape)} vs model {tuple(ours[k].shape)}"
                    for k in set(ours) & set(sd) if tuple(sd[k].shape) != tuple(ours[k].shape))
    if missing or unexpected or shapes:
        parts = []
        for label, items in (("missing", missing), ("unexpected", unexpected),
                             ("wrongly shaped", shapes)):
            if items:
                parts.append(f"{label} ({len(items)}): " + ", ".join(items[:20])
                             + (" ..." if len(items) > 20 else ""))
        raise CheckpointError(f"{where}: checkpoint does not fit the model; " + "; ".join(parts))
    bad = sorted(k for k, v in sd.items()
                 if v.is_floating_point() and not bool(torch.isfinite(v).all()))
    if bad:
        raise CheckpointError(f"{where}: {len(bad)} tensor(s) with NaN or Inf: "
                              + ", ".join(bad[:10]) + (" ..." if len(bad) > 10 else ""))
    model.load_state_dict(dict(sd), strict=True)


def load_pretrained(source: StateSource, name: Optional[str] = None) -> nn.Module:
    """A model from an authors' MinkowskiEngine state_dict (widths inferred from its shapes) or
    from one of our checkpoints (:func:`save_checkpoint`). ``source``: a path or a state_dict."""
    where = str(source) if isinstance(source, (str, os.PathLike)) else "state_dict"
    obj = _load_file(source) if isinstance(source, (str, os.PathLike)) else source
    if isinstance(obj, Mapping) and obj.get("format") == FORMAT:
        model = create_model(name or obj["model_name"], **obj["model_config"])
        check_and_load(model, obj["state_dict"], where)
        return model
    sd = _unwrap(obj, where)
    name = name or "minkunext"
    try:
        cfg = infer_minkunext_config(sd, name)
    except CheckpointError as e:
        raise CheckpointError(f"{where}: {e}") from None
    model = create_model(name, **cfg)
    check_and_load(model, authors_to_ours(sd, model), where)
    return model


def atomic_save(obj: Any, path: Union[str, os.PathLike]) -> None:
    """torch.save, written atomically."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(path, buf.getvalue())


def save_checkpoint(model: nn.Module, path: Union[str, os.PathLike],
                    extra: Optional[Dict[str, Any]] = None) -> None:
    """Our format: model name + constructor config + state_dict + versions (atomic write)."""
    name = getattr(model, "model_name", None)
    if name is None:
        raise ValueError("model: has no model_name; build it with create_model()")
    obj = {"format": FORMAT, "version": FORMAT_VERSION, "minkunext_version": __version__,
           "model_name": name, "model_config": model.model_config,
           "state_dict": model.state_dict()}
    if extra:
        obj["extra"] = extra
    atomic_save(obj, path)
