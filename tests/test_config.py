"""Bad input at the training-config boundary: every key typed, ranged and finite, refused in one
line naming where it came from, the key, the rule and the value, through a dict, a YAML file,
``--set`` and the CLI; YAML's ``1e-4`` read as a number; the key reference (``config_keys``,
``docs/configuration.md``) matches what is enforced. Also the config-like numbers outside the
training config: model constructor arguments and an area's radii."""
import dataclasses
import json
import math
import re
from pathlib import Path

import pytest
from scripts import load_script

from minkunext.training.augmentation import AugmentationConfig
from minkunext.training.config import (PRESETS, TrainConfig, config_from_dict, config_keys,
                                       config_to_dict, dump_config, load_config, parse_overrides,
                                       validate, yaml_load)

ROOT = Path(__file__).resolve().parents[1]

# (dotted key, the value as YAML text, the message after '<key>: ') -- one class per group
BAD = {
    "non-finite": [
        ("quantization_size", ".inf", "expected a finite number in (0, 1], got inf"),
        ("tau", ".inf", "expected a finite number > 0, got inf"),
        ("gamma", ".nan", "expected a finite number in (0, 1], got nan"),
        ("lr", ".inf", "expected a finite number > 0, got inf"),
        ("lr", "-.inf", "expected a finite number > 0, got -inf"),
        ("weight_decay", ".nan", "expected a finite number >= 0, got nan"),
        ("time_budget_s", ".inf", "expected a finite number > 0 or null, got inf"),
        ("augmentation.erase_p", ".inf", "expected a finite number, got inf"),
        ("augmentation.rotate_max_deg", ".nan", "expected a finite number, got nan"),
        ("augmentation.jitter_sigma", ".inf", "expected a finite number, got inf"),
    ],
    "out of range": [
        ("lr", "0", "expected a finite number > 0, got 0"),
        ("lr", "-1e-3", "expected a finite number > 0, got -0.001"),
        ("weight_decay", "-1e-4", "expected a finite number >= 0, got -0.0001"),
        ("tau", "0", "expected a finite number > 0, got 0"),
        ("gamma", "0", "expected a finite number in (0, 1], got 0"),
        ("gamma", "1.5", "expected a finite number in (0, 1], got 1.5"),
        ("quantization_size", "0", "expected a finite number in (0, 1], got 0"),
        ("quantization_size", "2", "expected a finite number in (0, 1], got 2"),
        ("epochs", "0", "expected an integer >= 1, got 0"),
        ("batch_size", "2", "expected an integer >= 4, even, got 2"),
        ("batch_size", "7", "expected an integer >= 4, even, got 7"),
        ("batch_split_size", "0", "expected an integer >= 1, got 0"),
        ("positives_per_query", "0", "expected an integer >= 1, got 0"),
        ("num_workers", "-1", "expected an integer >= 0, got -1"),
        ("val_every", "-1", "expected an integer >= 0, got -1"),
        ("val_batch_size", "0", "expected an integer >= 1, got 0"),
        ("time_budget_s", "0", "expected a finite number > 0 or null, got 0"),
        ("seed", "-1", "expected an integer in [0, 4294967295], got -1"),
        ("milestones", "[3, 2]", "expected a list of integers, each >= 1, increasing, got [3, 2]"),
        ("milestones", "[0]", "expected a list of integers, each >= 1, increasing, got [0]"),
        ("augmentation.jitter_sigma", "-1", "expected >= 0, got -1"),
        ("augmentation.erase_p", "1.5", "expected a probability in [0, 1], got 1.5"),
        ("augmentation.remove_max", "1.5", "expected 0 <= min <= max <= 1"),
        ("augmentation.erase_scale", "[0.5, 0.1]", "expected 0 < min <= max, got [0.5, 0.1]"),
        ("augmentation.flip_p", "[0.6, 0.6, 0]", "the probabilities must sum to <= 1"),
        ("augmentation.removal", "delete", "expected one of ('zero', 'drop'), got 'delete'"),
    ],
    "wrong type": [
        ("lr", "abc", "expected a finite number > 0, got 'abc'"),
        ("lr", "true", "expected a finite number > 0, got True"),
        ("lr", "'1e-4'", "expected a finite number > 0, got '1e-4'"),  # quoted: a string
        ("epochs", "2.5", "expected an integer >= 1, got 2.5"),
        ("epochs", "2.0", "expected an integer >= 1, got 2.0"),
        ("epochs", "ten", "expected an integer >= 1, got 'ten'"),
        ("epochs", "true", "expected an integer >= 1, got True"),
        ("seed", "1.5", "expected an integer in [0, 4294967295], got 1.5"),
        ("milestones", "5", "expected a list of integers, each >= 1, increasing, got 5"),
        ("milestones", "[1, a]", "expected a list of integers, each >= 1, increasing, got [1, 'a']"),
        ("cache_clouds", "1", "expected true or false, got 1"),
        ("reuse_kernel_maps", "'yes'", "expected true or false, got 'yes'"),
        ("tensorboard", "2", "expected true or false, got 2"),
        ("device", "3", "expected a string or null, got 3"),
        ("amp", "fp8", "expected fp32, bf16, auto, fp16 or none, got 'fp8'"),
        ("model", "3", "expected a registered model name, got 3"),
        ("model_options", "[1]", "expected a mapping of the model's constructor arguments, got [1]"),
        ("augmentation.erase_p", "yes", "expected a number, got True"),
        ("augmentation.enabled", "1", "expected a bool, got 1"),
    ],
    "model": [
        ("model", "nope", "unknown model 'nope'; known models: "),
        ("model_options.width", "3", "model 'minkunext': override(s) ['width'] do not apply"),
        ("model_options.planes", "[a, a, a, a, a, a, a, a]", "planes: expected 8 integers >= 1"),
        ("model_options.planes", "[4, 4]", "planes: expected 8 integers >= 1, got (4, 4)"),
        ("model_options.init_dim", "0", "init_dim: expected an integer >= 1, got 0"),
        ("model_options.gem_p", ".inf", "gem_p: expected a finite number > 0, got inf"),
    ],
}
CASES = [(cls, *c) for cls, cases in BAD.items() for c in cases]
IDS = [f"{cls}:{k}={v}" for cls, k, v, _ in CASES]


def _named(key: str) -> str:
    """The key as the message names it: 'model_options.planes' -> 'model_options'; the
    removal bounds are checked (and named) as a pair."""
    if key.startswith("model_options."):
        return "model_options"
    return {"augmentation.remove_max": "augmentation.remove_min/remove_max"}.get(key, key)


def _nested(key: str, value):
    d = value
    for part in reversed(key.split(".")):
        d = {part: d}
    return d


def _check(msg: str, where: str, key: str, want: str) -> None:
    assert "\n" not in msg, msg
    assert msg.startswith(f"{where}: {_named(key)}: "), msg
    assert want in msg, msg


@pytest.mark.parametrize("cls, key, text, want", CASES, ids=IDS)
def test_bad_value_in_a_dict_names_key_rule_and_value(cls, key, text, want):
    with pytest.raises(ValueError) as e:
        config_from_dict(_nested(key, yaml_load(text)), PRESETS["tiny"], where="cfg")
    _check(str(e.value), "cfg", key, want)


@pytest.mark.parametrize("cls, key, text, want", CASES, ids=IDS)
def test_bad_value_through_set(cls, key, text, want):
    with pytest.raises(ValueError) as e:
        load_config("tiny", [f"{key}={text}"])
    _check(str(e.value), "--set", key, want)


@pytest.mark.parametrize("cls, key, text, want", CASES, ids=IDS)
def test_bad_value_in_a_yaml_file(tmp_path, cls, key, text, want):
    parts = key.split(".")
    lines = ["preset: tiny"] + [f"{'  ' * i}{p}:" for i, p in enumerate(parts[:-1])]
    lines.append(f"{'  ' * (len(parts) - 1)}{parts[-1]}: {text}")
    path = tmp_path / "run.yaml"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError) as e:
        load_config(path)
    _check(str(e.value), str(path), key, want)


# ---- what is accepted, and as what ----------------------------------------------------------

GOOD = [  # (key, YAML text, the value the config holds)
    ("lr", "1e-4", 1e-4), ("lr", "5E-3", 5e-3), ("lr", "1", 1.0), ("lr", "2.5e+2", 250.0),
    ("weight_decay", "0", 0.0), ("weight_decay", "1e-5", 1e-5), ("gamma", "1", 1.0),
    ("quantization_size", "1e-2", 0.01), ("tau", "1e-3", 1e-3),
    ("time_budget_s", "1e3", 1000.0), ("time_budget_s", "", None), ("time_budget_s", "null", None),
    ("milestones", "[5, 9]", (5, 9)), ("milestones", "[]", ()),
    ("amp", "bf16", "bf16"), ("amp", "none", None), ("amp", "off", None), ("amp", "fp32", None),
    ("amp", "auto", "auto"),
    ("cache_clouds", "false", False), ("val_every", "0", 0), ("seed", "4294967295", 2 ** 32 - 1),
    ("augmentation.jitter_sigma", "1e-3", 1e-3), ("augmentation.erase_scale", "[0.1, 0.2]",
                                                   (0.1, 0.2)),
]


def _get(cfg, key):
    v = cfg
    for p in key.split("."):
        v = getattr(v, p)
    return v


@pytest.mark.parametrize("key, text, want", GOOD, ids=[f"{k}={v}" for k, v, _ in GOOD])
def test_good_values_through_set_and_yaml_are_read_as_numbers(tmp_path, key, text, want):
    via_set = _get(load_config("tiny", [f"{key}={text}"]), key)
    parts = key.split(".")
    path = tmp_path / "c.yaml"
    path.write_text("preset: tiny\n" + "".join(f"{'  ' * i}{p}:\n" for i, p in
                                               enumerate(parts[:-1]))
                    + f"{'  ' * (len(parts) - 1)}{parts[-1]}: {text}\n")
    via_yaml = _get(load_config(path), key)
    for got in (via_set, via_yaml):
        assert got == want and type(got) is type(want), (got, want)


def test_yaml_exponent_floats_and_the_1_1_forms_it_keeps():
    assert yaml_load("a: 1e-4\nb: -2E3\nc: 1.5e1\nd: 10\ne: .inf\nf: '1e-4'\ng: 1_000") == {
        "a": 1e-4, "b": -2000.0, "c": 15.0, "d": 10, "e": math.inf, "f": "1e-4", "g": 1000}
    assert parse_overrides(["lr=1e-4", "augmentation.erase_p=2e-1"]) == {
        "lr": 1e-4, "augmentation": {"erase_p": 0.2}}


@pytest.mark.parametrize("key, suggestion", [
    ("lrr", "did you mean 'lr'?"), ("batchsize", "did you mean 'batch_size'?"),
    ("quantisation_size", "did you mean 'quantization_size'?"),
    ("augmentation.jiter_sigma", "did you mean 'jitter_sigma'?"),
    ("zzz", "known keys: model, model_options, epochs"),
])
def test_unknown_key_suggests_the_closest(tmp_path, key, suggestion):
    with pytest.raises(ValueError) as e:
        load_config("tiny", [f"{key}=1"])
    msg = str(e.value)
    if "did you mean" in suggestion:
        assert msg == f"--set: {key}: unknown key; {suggestion}", msg
    else:  # no close match: every key listed
        assert msg.startswith(f"--set: {key}: unknown key; {suggestion}"), msg
    path = tmp_path / "c.yaml"
    path.write_text(yaml_dump_nested(key, 1))
    with pytest.raises(ValueError, match=re.escape(f"{path}: {key}: unknown key; {suggestion}")):
        load_config(path)


def yaml_dump_nested(key, value):
    import yaml
    return yaml.safe_dump(_nested(key, value))


def test_dataclass_api_kept_and_replace_revalidates():
    cfg = PRESETS["tiny"]
    assert dataclasses.is_dataclass(cfg)
    assert dataclasses.replace(cfg, epochs=7).epochs == 7
    assert dataclasses.asdict(cfg)["model_options"]["planes"] == (4, 4, 8, 8, 8, 8, 4, 4)
    with pytest.raises(ValueError, match="quantization_size"):
        dataclasses.replace(cfg, quantization_size=math.inf)
    bad = dataclasses.replace(cfg)
    bad.tau = math.nan  # attribute assignment is not checked; validate() is
    with pytest.raises(ValueError, match=r"^run: tau: expected a finite number > 0, got nan$"):
        validate(bad, "run")


def test_dump_and_load_round_trip_small_numbers(tmp_path):
    cfg = load_config("demo", ["lr=1e-7", "weight_decay=1e-10", "time_budget_s=1e-3"])
    path = tmp_path / "c.yaml"
    path.write_text(dump_config(cfg))
    back = load_config(path)
    assert back == cfg and back.lr == 1e-7 and back.weight_decay == 1e-10


def test_checkpoint_config_dict_is_checked():
    """A config read back from a checkpoint (plain dict) goes through the same checks."""
    d = config_to_dict(PRESETS["tiny"])
    assert config_from_dict(d) == PRESETS["tiny"]
    d["lr"] = math.inf
    with pytest.raises(ValueError, match=r"^ckpt config: lr: expected a finite number > 0"):
        config_from_dict(d, where="ckpt config")


# ---- the key reference matches what is enforced ---------------------------------------------

def test_config_keys_cover_every_field_once_with_its_default():
    keys = config_keys()
    names = [k.key for k in keys]
    want = []
    for f in dataclasses.fields(TrainConfig):
        if f.name == "augmentation":
            want += [f"augmentation.{a.name}" for a in dataclasses.fields(AugmentationConfig)]
        else:
            want.append(f.name)
    assert names == want
    base, aug = TrainConfig(), AugmentationConfig()
    for k in keys:
        owner, attr = (aug, k.key.split(".")[1]) if "." in k.key else (base, k.key)
        assert k.default == getattr(owner, attr), k
        assert k.help and "\n" not in k.help and len(k.help) < 130, k
        assert k.type in ("int", "float", "bool", "str", "mapping", "list of int",
                          "list of float", "float or null", "int or null", "str or null"), k


def _bounds(constraint: str):
    """(lo, lo_open, hi, hi_open) from '> 0', '>= 1', 'in (0, 1]', 'in [0, 4294967295]'."""
    m = re.match(r"in ([\[(])([-\d.e]+), ([-\d.e]+)([\])])", constraint)
    if m:
        return float(m[2]), m[1] == "(", float(m[3]), m[4] == ")"
    m = re.match(r"(>=?) ([-\d.e]+)", constraint)
    if m:
        return float(m[2]), m[1] == ">", None, None
    return None


NUMERIC = [k for k in config_keys() if "." not in k.key and k.type in ("int", "float",
                                                                      "float or null")
           and _bounds(k.constraint)]


@pytest.mark.parametrize("info", NUMERIC, ids=[k.key for k in NUMERIC])
def test_documented_bounds_are_the_enforced_ones(info):
    """The value at each documented bound is accepted or refused as the constraint says, and
    just beyond it refused: the reference cannot promise a range the check does not hold."""
    lo, lo_open, hi, hi_open = _bounds(info.constraint)
    step = 1 if info.type == "int" else 1e-9
    conv = int if info.type == "int" else float
    extra = {"batch_size": lambda v: v + (v % 2)}.get(info.key, lambda v: v)  # keep it even

    def ok(v):
        try:
            config_from_dict({info.key: conv(extra(conv(v)))}, PRESETS["tiny"])
            return True
        except ValueError as e:
            assert str(e).startswith(f"config: {info.key}: expected "), e
            return False
    assert ok(lo) is (not lo_open)
    assert not ok(lo - step) or info.key == "batch_size" and not ok(lo - 2)
    if not lo_open:
        assert ok(lo + step)
    if hi is not None:
        assert ok(hi) is (not hi_open)
        assert not ok(hi + step)


def _reference_tool():
    return load_script("tools/config_reference.py")


def test_docs_configuration_page_is_generated_and_up_to_date():
    tool = _reference_tool()
    page = (ROOT / "docs" / "configuration.md").read_text()
    assert page == tool.render(), "run: python tools/config_reference.py"
    for k in config_keys():
        assert f"| `{k.key}` |" in page, k.key


# ---- the CLI: exit 2, one line on stderr naming the key -------------------------------------

@pytest.mark.parametrize("override, want", [
    ("quantization_size=.inf", "--set: quantization_size: expected a finite number in (0, 1], "
                               "got inf"),
    ("tau=.inf", "--set: tau: expected a finite number > 0, got inf"),
    ("gamma=.nan", "--set: gamma: expected a finite number in (0, 1], got nan"),
    ("lr=.inf", "--set: lr: expected a finite number > 0, got inf"),
    ("lrr=1", "--set: lrr: unknown key; did you mean 'lr'?"),
    ("model_options.planes=[a, a, a, a, a, a, a, a]", "--set: model_options: planes: expected 8 "
                                                      "integers >= 1"),
])
def test_cli_train_refuses_a_bad_key_in_one_line(tmp_path, capsys, override, want):
    from minkunext.cli import main
    rc = main(["train", "--config", "tiny", "--root", str(tmp_path / "root"), "--areas",
               str(tmp_path / "area.json"), "--no-val", "--set", override,
               "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"minkunext train: error: {want}"), err
    assert "planes" in want or lines[0] == f"minkunext train: error: {want}", err
    assert not (tmp_path / "run" / "last.pth").exists()


def test_cli_train_refuses_a_bad_yaml_file_in_one_line(tmp_path, capsys):
    from minkunext.cli import main
    path = tmp_path / "run.yaml"
    path.write_text("preset: tiny\ntau: .inf\n")
    rc = main(["train", "--config", str(path), "--root", str(tmp_path), "--areas",
               str(tmp_path / "area.json"), "--no-val", "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err == f"minkunext train: error: {path}: tau: expected a finite number " \
                              "> 0, got inf", err


# ---- config-like numbers elsewhere: model arguments, area radii -----------------------------

@pytest.mark.parametrize("name, kw, want", [
    ("minkunext", dict(planes=("a",) * 8), "planes: expected 8 integers >= 1, got ('a',"),
    ("minkunext", dict(planes=(4,) * 7), "planes: expected 8 integers >= 1"),
    ("minkunext", dict(layers=(1,) * 7 + (-1,)), "layers: expected 8 integers >= 0"),
    ("minkunext", dict(init_dim=0), "init_dim: expected an integer >= 1, got 0"),
    ("minkunext", dict(descriptor_dim=8.0), "descriptor_dim: expected an integer >= 1, got 8.0"),
    ("minkunext", dict(num_skips=5), "num_skips: expected an integer in [1, 4], got 5"),
    ("minkunext", dict(gem_p=math.inf), "gem_p: expected a finite number > 0, got inf"),
    ("minkunext", dict(gem_eps=0.0), "gem_eps: expected a finite number > 0, got 0.0"),
    ("minkloc3dv2", dict(planes="abcd"), "planes: expected a sequence of integers >= 1"),
    ("minkloc3dv2", dict(num_top_down=9), "num_top_down: expected an integer in [0, 4], got 9"),
    ("scan_context", dict(max_radius=math.inf), "max_radius: expected a finite number > 0"),
    ("scan_context", dict(quantization_size=math.nan), "quantization_size: expected a finite"),
])
def test_model_arguments_are_named(name, kw, want):
    import torch

    from minkunext.models import create_model
    with torch.device("meta"), pytest.raises(ValueError) as e:
        create_model(name, **kw)
    assert str(e.value).startswith(want), e.value


@pytest.mark.parametrize("field, value", [
    ("eval_radius", math.inf), ("eval_radius", -25.0), ("eval_radius", "25"),
    ("positive_radius", math.nan), ("non_negative_radius", 0), ("test_half_size", math.inf),
    ("points_per_submap", 0), ("points_per_submap", 4096.5),
])
def test_area_json_numbers_are_named(tmp_path, field, value):
    from minkunext.data.pnv.areas import load_area
    d = dict(name="t", folder="t", test_runs=None, test_dir="sub", test_csv="loc.csv")
    d[field] = value
    path = tmp_path / "area.json"
    path.write_text(json.dumps(d))  # inf / nan as JSON's Infinity / NaN
    with pytest.raises(ValueError) as e:
        load_area(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: ") and f"{field}: expected" in msg and repr(value) in msg, msg


@pytest.mark.parametrize("kw, want", [
    (dict(tau=math.inf), "tau: expected a finite number > 0, got inf"),
    (dict(tau=math.nan), "tau: expected a finite number > 0, got nan"),
    (dict(tau=0.0), "tau: expected a finite number > 0, got 0.0"),
])
def test_loss_arguments_are_finite_and_named(kw, want):
    from minkunext.training.losses import TruncatedSmoothAP
    with pytest.raises(ValueError, match=f"^{re.escape(want)}$"):
        TruncatedSmoothAP(**kw)
