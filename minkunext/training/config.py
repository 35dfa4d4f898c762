"""Training configuration: a validated dataclass, named presets, YAML files and ``key=value``
overrides.

``TrainConfig`` is a pydantic dataclass: it stays a dataclass (``dataclasses.replace`` /
``asdict`` / ``==`` work as before, and ``replace`` re-validates), while every key is typed,
ranged and finite. :func:`load_config` and :func:`config_from_dict` turn a bad value into one
line naming the key, the value and the rule; :func:`config_keys` lists every key for
``minkunext train --list-keys`` and ``docs/configuration.md``.
"""
from __future__ import annotations

import dataclasses
import difflib
import re
import typing
from dataclasses import asdict, fields
from pathlib import Path
from typing import (Annotated, Any, Dict, List, Literal, NamedTuple, Optional, Sequence, Tuple,
                    Union)

import annotated_types
from pydantic import AfterValidator, BeforeValidator, ConfigDict, Field, PlainValidator, Strict
from pydantic import ValidationError
from pydantic.dataclasses import dataclass

from .augmentation import AugmentationConfig

__all__ = ["TrainConfig", "PRESETS", "RESUMABLE_CHANGES", "KeyInfo", "config_keys",
           "config_from_dict", "config_to_dict", "validate", "parse_overrides", "load_config",
           "dump_config", "yaml_load", "format_value"]


# ----------------------------------------------------------------------------- key types

def _increasing(v: Tuple[int, ...]) -> Tuple[int, ...]:
    if any(b <= a for a, b in zip(v, v[1:])):
        raise ValueError("not increasing")
    return v


def _even(v: int) -> int:
    if v % 2:
        raise ValueError("odd")
    return v


def _no_amp(v: Any) -> Any:
    """``none`` / ``fp32`` / ``off`` (YAML reads ``off`` / ``no`` as false) mean no autocast."""
    if v is False or (isinstance(v, str) and v.lower() in ("none", "fp32", "off", "no")):
        return None
    return v


def _tuples(v: Any) -> Any:
    """Lists (as YAML gives them) as tuples, recursively: model constructors take tuples."""
    if isinstance(v, (list, tuple)):
        return tuple(_tuples(x) for x in v)
    if isinstance(v, dict):
        return {k: _tuples(x) for k, x in v.items()}
    return v


Int = Annotated[int, Strict()]
Float = Annotated[float, Strict()]  # strict float still takes an int (lr: 1)
Bool = Annotated[bool, Strict()]
Str = Annotated[str, Strict()]


def _augmentation(v: Any) -> AugmentationConfig:
    """An AugmentationConfig from itself or a mapping of its keys (its own checks, named)."""
    if isinstance(v, AugmentationConfig):
        return v
    if not isinstance(v, dict):
        raise ValueError(f"expected a mapping of {', '.join(AugmentationConfig.field_names())}, "
                         f"got {v!r}")
    names = AugmentationConfig.field_names()
    for k in v:
        if k not in names:
            raise ValueError(_unknown(str(k), names))
    try:
        return AugmentationConfig(**v)
    except (TypeError, ValueError) as e:
        raise ValueError(str(e)) from None


def _key(default: Any = dataclasses.MISSING, help: str = "", rule: Optional[str] = None,
         **kw: Any) -> Any:
    """A field with its one-line ``help`` (and ``rule``: the constraint in words where the
    annotation cannot say it); ``default_factory`` for mutable defaults."""
    extra = {"rule": rule} if rule else None
    if "default_factory" in kw:
        return Field(default_factory=kw.pop("default_factory"), description=help,
                     json_schema_extra=extra, **kw)
    return Field(default=default, description=help, json_schema_extra=extra, **kw)


_CONFIG = ConfigDict(extra="forbid", allow_inf_nan=False, arbitrary_types_allowed=True)


@dataclass(config=_CONFIG)
class TrainConfig:
    """Everything a training run depends on (the recipe of MinkLoc3Dv2 / MinkUNeXt by default)."""

    model: Str = _key("minkunext", "registered model name (minkunext models lists them)",
                      rule="a registered model")
    model_options: Annotated[Dict[Str, Any], AfterValidator(_tuples)] = _key(
        help="create_model overrides of the model's constructor arguments, e.g. planes",
        rule="the model's constructor arguments", default_factory=dict)
    epochs: Int = _key(400, "epochs to train", ge=1)
    batch_size: Annotated[Int, AfterValidator(_even)] = _key(
        2048, "clouds per batch (pairs: even)", ge=4, rule="even")
    batch_split_size: Int = _key(32, "clouds per forward chunk (multistaged backprop)", ge=1)
    lr: Float = _key(1e-3, "Adam learning rate", gt=0)
    weight_decay: Float = _key(1e-4, "Adam weight decay", ge=0)
    milestones: Annotated[Tuple[Annotated[Int, Field(ge=1)], ...],
                          AfterValidator(_increasing)] = _key(
        (250, 350), "MultiStepLR epochs at which the learning rate is multiplied by gamma",
        rule="each >= 1, increasing")
    gamma: Float = _key(0.1, "MultiStepLR factor at each milestone (and at a plateau drop)",
                        gt=0, le=1)
    plateau_patience: Optional[Annotated[Int, Field(ge=1)]] = _key(
        None, "validations without a rise of plateau_min_delta in AR@1 after which the rate "
        "is multiplied by gamma (null: never)")
    plateau_min_delta: Float = _key(0.5, "rise of the validation AR@1 (points) that counts as "
                                    "progress for plateau_patience", ge=0)
    plateau_drops: Int = _key(1, "the most learning-rate drops on a plateau", ge=1)
    tau: Float = _key(0.01, "temperature of the Truncated Smooth-AP sigmoid", gt=0)
    positives_per_query: Int = _key(4, "positives per query in Truncated Smooth-AP", ge=1)
    quantization_size: Float = _key(0.01, "cell size in the normalised cloud's units "
                                    "(the cloud spans [-1, 1])", gt=0, le=1)
    augmentation: Annotated[AugmentationConfig, PlainValidator(_augmentation)] = _key(
        help="the released training augmentation (augmentation.* keys)",
        rule="augmentation.* keys", default_factory=AugmentationConfig)
    amp: Annotated[Optional[Literal["bf16", "fp16", "auto"]], BeforeValidator(_no_amp)] = _key(
        None, "precision of training, the names of --precision: fp32 (or none), bf16, auto (bf16 "
        "where the hardware runs it), fp16 (CUDA)", rule="fp32, bf16, auto, fp16 or none")
    num_workers: Int = _key(4, "data-loading processes (0: in the training process)", ge=0)
    val_every: Int = _key(10, "epochs between validations (0: only at the end)", ge=0)
    val_batch_size: Int = _key(16, "clouds per forward pass in validation", ge=1)
    time_budget_s: Optional[Annotated[Float, Field(gt=0)]] = _key(
        None, "end after the epoch in which training took this many seconds (null: no limit)")
    seed: Int = _key(0, "seed of the weights, the batches and the augmentation", ge=0,
                     le=2 ** 32 - 1)
    device: Optional[Str] = _key(None, "cpu, cuda or cuda:N (null: cuda when available, "
                                 "else cpu)")
    cache_clouds: Bool = _key(False, "keep every training cloud in memory")
    reuse_kernel_maps: Bool = _key(True, "keep a batch's kernel maps from stage 1 to stage 3 "
                                   "(faster, more memory)")
    tensorboard: Bool = _key(True, "TensorBoard scalars when the package is installed "
                             "(CSV always)")


PRESETS: Dict[str, TrainConfig] = {
    # The paper's two protocols (400 / 500 epochs on batches of 2048); kernel maps rebuilt
    # per chunk, which bounds peak memory at batch 2048 (docs/performance-notes.md).
    "baseline": TrainConfig(reuse_kernel_maps=False),
    "refined": TrainConfig(epochs=500, milestones=(350, 450), reuse_kernel_maps=False),
    # CPU preset for the synthetic demo town: a quarter-width MinkUNeXt, Kaiming init, no
    # augmentation and a 0.02 cell (half the epoch time of 0.01 at the same recall an epoch),
    # sized to the demo's minutes (the trade-offs: docs/performance-notes.md).
    "demo": TrainConfig(
        model_options=dict(planes=(8, 16, 32, 64, 48, 48, 32, 32), init_dim=8, descriptor_dim=256,
                           init="kaiming"),
        quantization_size=0.02,
        epochs=16, batch_size=32, batch_split_size=32, milestones=(13,), num_workers=1,
        val_every=5, cache_clouds=True, time_budget_s=540.0,
        augmentation=AugmentationConfig(enabled=False)),
    # A few seconds on any machine: for tests and smoke runs.
    "tiny": TrainConfig(
        model_options=dict(planes=(4, 4, 8, 8, 8, 8, 4, 4), init_dim=4, descriptor_dim=16),
        epochs=2, batch_size=8, batch_split_size=4, milestones=(1,), num_workers=0, val_every=1,
        cache_clouds=True, tensorboard=False),
}

# Keys a resumed run may change: they do not alter the weights a run reaches.
RESUMABLE_CHANGES = ("epochs", "val_every", "val_batch_size", "time_budget_s", "num_workers",
                     "device", "tensorboard", "cache_clouds")
# Keys a resumed run may change for the epochs it has not trained yet (see milestones_change)
FUTURE_CHANGES = ("milestones",)


def milestones_change(saved: Sequence[int], given: Sequence[int], epochs_done: int) -> Optional[str]:
    """Why a resumed run cannot go on with ``given`` milestones after ``epochs_done`` completed
    epochs of a run scheduled with ``saved`` (None: it can). Milestones may be added, moved or
    dropped beyond the epochs trained; the ones at or before them made the past learning rates
    and must stay."""
    past = [m for m in saved if m <= epochs_done]
    now = [m for m in given if m <= epochs_done]
    if past == now:
        return None
    return (f"milestones={list(given)} changes the learning rate of the {epochs_done} epoch(s) "
            f"already trained (their milestones {past}, given {now}); only milestones after "
            f"epoch {epochs_done} may change")


# ----------------------------------------------------------------------------- key reference

# The augmentation keys are checked by AugmentationConfig itself; their rule and help here.
_AUGMENTATION_KEYS: Dict[str, Tuple[str, str]] = {
    "enabled": ("", "apply the augmentation (false: clouds as stored)"),
    "jitter_sigma": (">= 0", "std of the per-coordinate noise"),
    "jitter_clip": (">= 0", "clamp of the noise to [-clip, clip] (null: no clamp)"),
    "remove_min": ("in [0, remove_max]",
                   "lower bound of the fraction of points removed"),
    "remove_max": ("in [remove_min, 1]",
                   "upper bound of the fraction of points removed"),
    "translate_sigma": (">= 0", "std of the one offset per cloud"),
    "erase_p": ("in [0, 1]", "probability of erasing one rectangle"),
    "erase_scale": ("0 < min <= max", "(min, max) of the erased fraction of the XY box"),
    "erase_ratio": ("0 < min <= max", "(min, max) aspect ratio of the erased rectangle"),
    "rotate_max_deg": (">= 0", "bound of the batch's rotation about z, degrees"),
    "flip_p": ("each in [0, 1], sum <= 1", "probabilities of negating x, y, z (one per batch)"),
    "removal": ("zero or drop", "removed points zeroed (as released) or dropped"),
    "slab_p": ("in [0, 1]", "probability of cutting a cloud to a band above its lowest point "
               "(spinning-sensor imitation, not released)"),
    "slab_height": ("0 < min <= max", "(min, max) height of that band, normalised units"),
    "squash_p": ("in [0, 1]", "probability of scaling a cloud's heights above its lowest point "
                 "(spinning-sensor imitation)"),
    "squash_scale": ("0 < min <= max", "(min, max) of that height scale"),
}


class KeyInfo(NamedTuple):
    """One config key: dotted name, type, default, constraint in words, one-line help."""

    key: str
    type: str
    default: Any
    constraint: str
    help: str


def _type_name(tp: Any) -> str:
    """A short type name (``float``, ``list of int``, ``float or null``) of an annotation."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is Annotated:
        return _type_name(args[0])
    if origin is Union:
        named = [_type_name(a) for a in args if a is not type(None)]
        return " or ".join(named + (["null"] if type(None) in args else []))
    if origin is Literal:
        return "str"
    if origin in (tuple, list):
        return f"list of {_type_name(args[0])}" if args else "list"
    if origin is dict:
        return "mapping"
    if tp is AugmentationConfig:
        return "mapping"
    return getattr(tp, "__name__", str(tp))


def _bounds(metadata: Sequence[Any]) -> str:
    """``> 0``, ``>= 1``, ``in (0, 1]``: the numeric constraints of ``metadata`` in words."""
    lo = hi = None
    for m in metadata:
        if isinstance(m, annotated_types.Gt):
            lo = ("(", m.gt)
        elif isinstance(m, annotated_types.Ge):
            lo = ("[", m.ge)
        elif isinstance(m, annotated_types.Lt):
            hi = (")", m.lt)
        elif isinstance(m, annotated_types.Le):
            hi = ("]", m.le)
        elif isinstance(m, annotated_types.Interval):
            return _bounds([x for x in (annotated_types.Gt(m.gt) if m.gt is not None else None,
                                        annotated_types.Ge(m.ge) if m.ge is not None else None,
                                        annotated_types.Lt(m.lt) if m.lt is not None else None,
                                        annotated_types.Le(m.le) if m.le is not None else None)
                            if x is not None])
    if lo and hi:
        return f"in {lo[0]}{lo[1]}, {hi[1]}{hi[0]}"
    if lo:
        return f"{'>' if lo[0] == '(' else '>='} {lo[1]}"
    if hi:
        return f"{'<' if hi[0] == ')' else '<='} {hi[1]}"
    return ""


def _inner_metadata(tp: Any) -> List[Any]:
    """Constraints nested in an annotation (``Optional[Annotated[float, Field(gt=0)]]``)."""
    out: List[Any] = []
    if typing.get_origin(tp) is Annotated:
        for m in typing.get_args(tp)[1:]:
            out.extend(getattr(m, "metadata", [m]))
        out.extend(_inner_metadata(typing.get_args(tp)[0]))
    elif typing.get_origin(tp) is Union:
        for a in typing.get_args(tp):
            out.extend(_inner_metadata(a))
    return out


def _constraint(name: str) -> str:
    info = TrainConfig.__pydantic_fields__[name]
    extra = info.json_schema_extra or {}
    words = [w for w in (_bounds(list(info.metadata) + _inner_metadata(info.annotation)),
                         extra.get("rule", "")) if w]
    return ", ".join(words)


def config_keys() -> List[KeyInfo]:
    """Every training config key (``augmentation.*`` expanded) with type, default, constraint
    and help, in declaration order."""
    base = TrainConfig()
    out: List[KeyInfo] = []
    for f in fields(TrainConfig):
        info = TrainConfig.__pydantic_fields__[f.name]
        if f.name == "augmentation":
            hints = typing.get_type_hints(AugmentationConfig)
            for a in fields(AugmentationConfig):
                rule, text = _AUGMENTATION_KEYS[a.name]
                out.append(KeyInfo(f"augmentation.{a.name}", _type_name(hints[a.name]),
                                   getattr(base.augmentation, a.name), rule, text))
            continue
        out.append(KeyInfo(f.name, _type_name(info.annotation), getattr(base, f.name),
                           _constraint(f.name), info.description or ""))
    return out


_EXPECTED = {"amp": "fp32, bf16, auto, fp16 or none", "model": "a registered model name",
             "model_options": "a mapping of the model's constructor arguments"}
_PHRASE = {"int": "an integer", "float": "a finite number", "bool": "true or false",
           "str": "a string", "mapping": "a mapping", "list of int": "a list of integers"}


def _expected(name: str) -> str:
    """The rule of key ``name`` as the words after 'expected'."""
    if name in _EXPECTED:
        return _EXPECTED[name]
    tp = _type_name(TrainConfig.__pydantic_fields__[name].annotation)
    nullable = tp.endswith(" or null")
    words = _PHRASE.get(tp.replace(" or null", ""), tp)
    rule = _constraint(name)
    if rule:
        words += f", {rule}" if rule.startswith("each") else f" {rule}"
    return words + (" or null" if nullable else "")


# ----------------------------------------------------------------------------- errors

def _unknown(key: str, known: Sequence[str]) -> str:
    close = difflib.get_close_matches(key, list(known), n=1, cutoff=0.6)
    hint = f"did you mean {close[0]!r}?" if close else f"known keys: {', '.join(known)}"
    return f"{key}: unknown key; {hint}"


def _one_line(err: ValidationError, data: Dict[str, Any]) -> str:
    """The first error of ``err`` as '<key>: expected <rule>, got <value>'."""
    e = err.errors(include_url=False)[0]
    loc = [str(p) for p in e["loc"]]
    key = loc[0] if loc else ""
    names = [f.name for f in fields(TrainConfig)]
    if e["type"] in ("unexpected_keyword_argument", "extra_forbidden") or key not in names:
        return _unknown(key, names)
    if key == "augmentation":
        msg = str(e.get("ctx", {}).get("error", e["msg"]))
        return f"augmentation: {msg}" if msg.startswith("expected") else f"augmentation.{msg}"
    return f"{key}: expected {_expected(key)}, got {data.get(key, e.get('input'))!r}"


def config_from_dict(data: Dict[str, Any], base: Optional[TrainConfig] = None,
                     where: str = "config") -> TrainConfig:
    """A TrainConfig from a (possibly partial) dict over ``base`` (default: the defaults);
    a bad key is a one-line ValueError starting with ``where``."""
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected a mapping of config keys, got {type(data).__name__}")
    merged = config_to_dict(base or TrainConfig())
    for k, v in data.items():
        if not isinstance(k, str):
            raise ValueError(f"{where}: {k!r}: expected a key name")
        if isinstance(v, dict) and isinstance(merged.get(k), dict):
            merged[k] = {**merged[k], **v}  # a group of keys: change only the keys given
        else:
            merged[k] = v
    try:
        cfg = TrainConfig(**merged)
    except ValidationError as e:
        raise ValueError(f"{where}: {_one_line(e, merged)}") from None
    validate(cfg, where)
    return cfg


def config_to_dict(cfg: TrainConfig) -> Dict[str, Any]:
    """Plain types only (tuples as lists), for YAML and weights-only checkpoints."""
    def plain(v):
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v
    return plain(asdict(cfg))


def validate(cfg: TrainConfig, where: str = "config") -> None:
    """Every key of ``cfg`` re-checked (as after attribute assignment), and the model and its
    options against the registry; a one-line ValueError starting with ``where``."""
    try:
        TrainConfig(**{f.name: getattr(cfg, f.name) for f in fields(TrainConfig)})
    except ValidationError as e:
        raise ValueError(f"{where}: {_one_line(e, vars(cfg))}") from None
    import torch

    from ..models import create_model, model_config
    try:
        model_config(cfg.model, **cfg.model_options)
    except ValueError as e:
        key = "model_options" if cfg.model_options and "override" in str(e) else "model"
        raise ValueError(f"{where}: {key}: {e}") from None
    try:  # the constructor checks its arguments; on the meta device nothing is allocated
        with torch.device("meta"):
            create_model(cfg.model, **cfg.model_options)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: model_options: {e}") from None


# ----------------------------------------------------------------------------- YAML

_FLOAT_WITH_EXPONENT = re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$")


def _loader():
    """PyYAML's SafeLoader, also reading ``1e-4`` / ``5E3`` as floats (YAML 1.2; PyYAML's
    YAML 1.1 resolver wants a dot and reads them as strings)."""
    import yaml

    class Loader(yaml.SafeLoader):
        pass
    Loader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT_WITH_EXPONENT,
                                 list("-+0123456789"))
    return Loader


def yaml_load(text: str) -> Any:
    """``text`` parsed as YAML (safe: plain types only), exponents without a dot as floats."""
    import yaml
    return yaml.load(text, Loader=_loader())  # noqa: S506 - a SafeLoader subclass


def parse_overrides(items: Sequence[str]) -> Dict[str, Any]:
    """``["lr=0.01", "augmentation.erase_p=0.2"]`` -> nested dict (values parsed as YAML)."""
    import yaml
    out: Dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set {item!r}: expected key=value")
        key, raw = item.split("=", 1)
        try:
            value = yaml_load(raw) if raw.strip() else None
        except yaml.YAMLError as e:
            reason = " ".join(str(e).split())
            raise ValueError(f"--set {item!r}: value is not valid YAML ({reason})") from None
        node = out
        parts = key.strip().split(".")
        if not all(parts):
            raise ValueError(f"--set {item!r}: expected key=value")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ValueError(f"--set {item!r}: {p} is not a group of keys")
        node[parts[-1]] = value
    return out


def load_config(spec: Union[str, Path], overrides: Sequence[str] = ()) -> TrainConfig:
    """A preset name or a YAML file (itself optionally naming ``preset:`` as its base), then
    ``key=value`` overrides."""
    import yaml
    spec = str(spec)
    if spec in PRESETS:
        cfg, where = PRESETS[spec], f"preset {spec}"
    else:
        path = Path(spec)
        if not path.is_file():
            raise FileNotFoundError(f"--config {spec}: neither a preset ({', '.join(PRESETS)}) "
                                    "nor a YAML file")
        try:
            data = yaml_load(path.read_text()) or {}
        except yaml.YAMLError as e:
            reason = " ".join(str(e).split())
            raise ValueError(f"{path}: not valid YAML ({reason})") from None
        except UnicodeDecodeError as e:
            raise ValueError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start}): a binary "
                             "file where a YAML file is expected?") from None
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a mapping of config keys")
        base = data.pop("preset", None)
        if base is not None and base not in PRESETS:
            raise ValueError(f"{path}: preset: unknown {base!r}, expected one of {sorted(PRESETS)}")
        cfg = config_from_dict(data, PRESETS[base] if base else None, where=str(path))
        where = str(path)
    if overrides:
        cfg = config_from_dict(parse_overrides(overrides), cfg, where="--set")
    elif spec in PRESETS:
        validate(cfg, where)
    return cfg


def dump_config(cfg: TrainConfig) -> str:
    """``cfg`` as YAML that :func:`load_config` reads back to an equal config."""
    import yaml
    return yaml.safe_dump(config_to_dict(cfg), sort_keys=False)


def format_value(v: Any) -> str:
    """``v`` as it is written in YAML or after ``--set key=`` (``null``, ``true``, ``[1, 2]``)."""
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(format_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k}: {format_value(x)}" for k, x in v.items()) + "}"
    return str(v)

