"""The command line's help: fast (no PyTorch / NumPy import until a command runs), every option
explained with its default, choices from light lists that equal their registries, --version,
Ctrl-C while parsing, and `minkunext models` without building the networks."""
import argparse
import re
import subprocess
import sys

import pytest

from minkunext.cli import build_parser, main


def _subparsers(ap):
    return next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction)).choices


def _leaf_parsers(ap, prefix=""):
    """(command line, parser) of every subcommand, nested ones (``weights list``) included."""
    for name, p in _subparsers(ap).items():
        inner = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
        yield f"{prefix}{name}", p
        if inner:
            yield from _leaf_parsers(p, f"{prefix}{name} ")


def test_help_of_every_command_imports_no_heavy_module():
    """In a fresh process: the top-level help and every subcommand's help leave torch, numpy,
    scipy and pydantic unimported."""
    commands = [c for c, _ in _leaf_parsers(build_parser())]
    code = ("import sys\nfrom minkunext.cli import main\n"
            f"for c in [''] + {commands!r}:\n"
            "    try:\n        main([*c.split(), '--help'])\n    except SystemExit:\n        pass\n"
            "heavy = [m for m in ('torch', 'numpy', 'scipy', 'pydantic') if m in sys.modules]\n"
            "print('HEAVY', heavy, file=sys.stderr)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "HEAVY []" in r.stderr, r.stderr[-500:]
    assert "usage: minkunext localize" in r.stdout


def test_every_option_has_help_and_its_default_is_shown():
    for cmd, p in _leaf_parsers(build_parser()):
        text = " ".join(p.format_help().split())
        for a in p._actions:
            if isinstance(a, (argparse._HelpAction, argparse._SubParsersAction)):
                continue
            assert a.help and a.help.strip(), f"{cmd} {a.option_strings or a.dest}: no help"
            if a.option_strings and a.default not in (None, False, argparse.SUPPRESS):
                d = " ".join(map(str, a.default)) if isinstance(a.default, list) else str(a.default)
                assert f"default: {d}" in text or f"(default {d}" in text or \
                    "default" in a.help, f"{cmd} {a.option_strings[0]}: default {d} not shown"


def test_version(capsys):
    import minkunext
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"minkunext {minkunext.__version__}"


def test_ctrl_c_while_the_parser_is_built_is_one_line_exit_130(monkeypatch, capsys):
    from minkunext.commands import localize

    def interrupted(sub):
        raise KeyboardInterrupt
    monkeypatch.setattr(localize, "register", interrupted)
    assert main(["models"]) == 130
    err = capsys.readouterr().err
    assert err.strip() == "minkunext: interrupted"


def test_light_choice_lists_equal_their_registries():
    from minkunext import choices, embedding
    from minkunext.data import formats, readers
    from minkunext.training import config
    assert choices.TRAIN_PRESETS == tuple(config.PRESETS)
    assert embedding.PRECISIONS is choices.PRECISIONS
    assert readers.BIN_LAYOUTS is formats.BIN_LAYOUTS


def test_layout_names_are_the_oxford_areas_and_the_cli_defaults():
    from minkunext.data.pnv import layout
    from minkunext.data.pnv.areas import AREAS
    ox = AREAS["oxford"]
    assert (layout.SUBMAP_DIR, layout.LOCATIONS_CSV) == (ox.test_dir, ox.test_csv) == \
        ("pointcloud_20m", "pointcloud_locations_20m.csv")
    assert (layout.TRAIN_SUBMAP_DIR, layout.TRAIN_LOCATIONS_CSV) == (ox.train_dir, ox.train_csv)
    for cmd in ("prepare", "index"):
        args = build_parser().parse_args([cmd, "--out", "o"] + (
            ["--scans", "s", "--poses", "p", "--run", "r"] if cmd == "prepare" else []))
        assert (args.subdir, args.csv) == (layout.SUBMAP_DIR, layout.LOCATIONS_CSV)


def test_parameter_counts_on_the_meta_device_equal_a_real_build():
    """`minkunext models` counts parameters without building the networks: the count equals
    that of a real build, and the paper's 39.76 M for MinkUNeXt."""
    from minkunext.models import create_model
    from minkunext.models.registry import parameter_count
    tiny = dict(planes=(4, 4, 8, 8, 8, 8, 4, 4), init_dim=4, descriptor_dim=16)
    for name, kw in (("minkloc3d", {}), ("minkunext", tiny), ("minkunext-ablation-r1", {})):
        real = sum(p.numel() for p in create_model(name, **kw).parameters())
        assert parameter_count(name, **kw) == real > 0, name
    assert parameter_count("minkunext") == 39_764_449


def test_train_list_keys_prints_every_key_with_type_default_and_range(capsys):
    from minkunext.training.config import PRESETS, config_keys
    with pytest.raises(SystemExit) as e:
        main(["train", "--list-keys"])  # no --root needed: it prints and exits
    assert e.value.code == 0
    lines = capsys.readouterr().out.splitlines()
    rows = {ln.split()[0]: ln for ln in lines[1:-1]}
    keys = config_keys()
    assert list(rows) == [k.key for k in keys]
    for k in keys:
        cells = rf"{re.escape(k.key)}\s+{re.escape(k.type)}\s+{re.escape(repr(k.default))}\s"
        assert re.match(cells, rows[k.key]), rows[k.key]
        assert k.constraint in rows[k.key] and k.help in rows[k.key]
    assert all(name in lines[-1] for name in PRESETS)


def test_the_cli_reference_page_is_up_to_date():
    """docs/cli.md is generated from the parsers: `python tools/cli_reference.py` rewrites it."""
    from scripts import load_script
    mod = load_script("tools/cli_reference.py")
    text = mod.render()
    assert "## minkunext localize" in text and "`--list-keys`" in text
    assert mod.PAGE.read_text() == text, "docs/cli.md is out of date: python tools/cli_reference.py"


def test_output_into_a_closed_pipe_stops_quietly(monkeypatch, capsys):
    """`minkunext models | head`: the reader closing the pipe is no error and no traceback."""
    from minkunext.commands import models

    def closed(args):
        raise BrokenPipeError(32, "Broken pipe")
    monkeypatch.setattr(models, "run", closed)
    assert main(["models"]) == 141
    assert capsys.readouterr().err == ""
