"""Model registry: ``create_model(name, **overrides)`` and ``list_models()``."""
from __future__ import annotations

import inspect
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional

from torch import nn

from .minkfpn import MinkFPN
from .minkunext import MinkUNeXt
from .scan_context import ScanContext


@dataclass(frozen=True)
class ModelEntry:
    name: str
    builder: Callable[..., nn.Module]
    defaults: Dict[str, Any]
    description: str
    oxford_ar1: Optional[float] = None  # the paper's Oxford AR@1 where it reports one
    published_params: Optional[int] = None
    tags: tuple = field(default_factory=tuple)


_REGISTRY: Dict[str, ModelEntry] = {}


def register(entry: ModelEntry) -> None:
    if entry.name in _REGISTRY:
        raise ValueError(f"model {entry.name!r} is already registered")
    _REGISTRY[entry.name] = entry


def list_models(tag: Optional[str] = None) -> List[str]:
    """Names of the registered models (optionally those with ``tag``), sorted."""
    return sorted(n for n, e in _REGISTRY.items() if tag is None or tag in e.tags)


def model_entry(name: str) -> ModelEntry:
    if name not in _REGISTRY:
        raise ValueError(f"unknown model {name!r}; known models: {', '.join(list_models())}")
    return _REGISTRY[name]


def model_config(name: str, **overrides) -> Dict[str, Any]:
    """The full constructor arguments of ``name`` with ``overrides`` applied (checked)."""
    entry = model_entry(name)
    allowed = [p for p in inspect.signature(entry.builder).parameters if p != "self"]
    bad = [k for k in overrides if k not in allowed]
    if bad:
        raise ValueError(f"model {name!r}: override(s) {bad} do not apply; "
                         f"accepted: {', '.join(allowed)}")
    cfg = dict(entry.defaults)
    cfg.update(overrides)
    return cfg


def create_model(name: str, **overrides) -> nn.Module:
    """Build a registered model; keyword ``overrides`` replace its default arguments."""
    entry = model_entry(name)
    model = entry.builder(**model_config(name, **overrides))
    model.model_name = name
    model.model_config = model_config(name, **overrides)
    return model


# ---------------------------------------------------------------------------------------------
# MinkUNeXt and the paper's ablation path (Oxford AR@1 from the paper where it is reported).
_FINAL = dict(planes=(32, 64, 128, 256, 192, 192, 128, 128), layers=(1,) * 8, num_skips=3,
              stem_kernel=5, stem_stride=1, block="minknext",
              block_options=dict(first_kernel=1, expansion=4, norm="layer", activation="gelu"))
_RESNET = dict(block="basic", block_options=dict(norm="batch", activation="relu"))
_INV = dict(block="minknext", block_options=dict(first_kernel=3, expansion=4, norm="batch",
                                                  activation="relu"))
_G22 = dict(_FINAL, **_RESNET, num_skips=4)
_G32 = dict(_G22, num_skips=3)

register(ModelEntry("minkunext", MinkUNeXt, _FINAL, "MinkUNeXt as released (512-d, 39.76 M)",
                    oxford_ar1=97.5, published_params=39_764_449, tags=("minkunext",)))

_ABLATION = [
    ("g1.1", dict(_G22, layers=(2, 3, 4, 6, 2, 2, 2, 2), planes=(32, 64, 128, 256, 256, 128, 96, 96)),
     "MinkUNet34C-like + GeM: cardinality (2,3,4,6,2,2,2,2)", 92.2),
    ("g1.2", dict(_G22, layers=(2,) * 8, planes=(32, 64, 128, 256, 256, 128, 96, 96)),
     "MinkUNet18-like: cardinality (2,...,2)", None),
    ("g1.3", dict(_G22, planes=(32, 64, 128, 256, 128, 128, 96, 96)),
     "MinkUNet14A: cardinality 1, decoder (128,128,96,96)", 92.8),
    ("g2.1", dict(_G22, planes=(32, 64, 128, 256, 128, 128, 128, 128)),
     "MinkUNet14B: decoder (128,128,128,128)", None),
    ("g2.2", _G22, "MinkUNet14C: decoder (192,192,128,128)", 93.3),
    ("g3.1", dict(_G22, num_skips=2), "2 skip connections", None),
    ("g3.2", _G32, "3 skip connections, layers after the last skip removed", 96.3),
    ("g4", dict(_G32, stem_kernel=4, stem_stride=4), "patchify stem k=4 s=4 (rejected)", 92.8),
    ("r1", dict(_G32, block="bottleneck", block_options=dict(expansion=4, norm="batch",
                                                             activation="relu")),
     "ResNet block -> bottleneck", None),
    ("r2", dict(_G32, **_INV), "ResNet block -> inverted bottleneck (x4, k=3)", None),
    ("r3.1", dict(_G32, block="basic", block_options=dict(norm="batch", activation="gelu")),
     "ResNet block with GELU", None),
    ("r3.2", dict(_G32, block="minknext", block_options=dict(_INV["block_options"],
                                                             activation="gelu")),
     "inverted bottleneck with GELU", 97.0),
    ("r4", dict(_G32, block="minknext", block_options=dict(first_kernel=3, expansion=4,
                                                           norm="layer", activation="gelu")),
     "inverted bottleneck with LayerNorm", 97.4),
    ("r5.1", dict(_FINAL, block_options=dict(_FINAL["block_options"], first_kernel=5)),
     "first conv of the block k=5", None),
    ("r5.2", dict(_FINAL, block_options=dict(_FINAL["block_options"], first_kernel=7)),
     "first conv of the block k=7", None),
    ("r5.3", _FINAL, "first conv of the block k=1 (= the final MinkUNeXt)", 97.5),
]
for _step, _cfg, _desc, _ar1 in _ABLATION:
    register(ModelEntry(f"minkunext-ablation-{_step}", MinkUNeXt, _cfg, _desc, oxford_ar1=_ar1,
                        tags=("minkunext", "ablation")))

register(ModelEntry("minkloc3dv2", MinkFPN,
                    dict(planes=(64, 128, 64, 32), layers=(1, 1, 1, 1), num_top_down=2,
                         conv0_kernel=5, block="eca", descriptor_dim=256),
                    "MinkLoc3Dv2: FPN of ECA basic blocks, GeM, 256-d", oxford_ar1=96.3,
                    published_params=2_660_000, tags=("peer",)))
register(ModelEntry("minkloc3d", MinkFPN,
                    dict(planes=(32, 64, 64), layers=(1, 1, 1), num_top_down=1, conv0_kernel=5,
                         block="basic", descriptor_dim=256),
                    "MinkLoc3D: FPN of basic blocks, GeM, 256-d", published_params=1_060_000,
                    tags=("peer",)))
register(ModelEntry("scan_context", ScanContext,
                    dict(rings=20, sectors=60, max_radius=1.0, quantization_size=0.01,
                         num_candidates=50),
                    "Scan Context (training-free baseline): ring key + 20x60 polar height grid",
                    tags=("baseline",)))
