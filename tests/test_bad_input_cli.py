"""Bad input at the CLI boundary: every input error is one line on stderr naming the input with
exit code 2 (130 for Ctrl-C), argument ranges are checked at parse time, output paths before
any work, folders skip hidden / temporary files (or bad ones with --skip-bad), and a resumed
synth rebuilds files that differ from what it wrote."""
import errno
import re
import shutil

import numpy as np
import pytest

from minkunext.cli import main
from minkunext.commands import models as models_command


def _run(argv, capsys):
    rc = main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def _one_line(err):
    """The only line on stderr besides progress bars."""
    lines = [ln for ln in err.splitlines() if ln.strip() and not re.search(r"\d+/\d+ \[", ln)]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# ---- main(): error classes -> one line, exit code --------------------------------------------

def _raise_ours(exc):
    raise exc  # this frame is in the test file: main() sees the command's frame first


CLASSES = {
    "permission": (lambda: PermissionError(errno.EACCES, "Permission denied", "/data/a.bin"),
                   2, r"^minkunext models: error: /data/a\.bin: Permission denied$"),
    "is_a_directory": (lambda: IsADirectoryError(errno.EISDIR, "Is a directory", "/data/x"),
                       2, r"error: /data/x: Is a directory$"),
    "not_a_directory": (lambda: NotADirectoryError(errno.ENOTDIR, "Not a directory", "/f/y"),
                        2, r"error: /f/y: Not a directory$"),
    "file_exists": (lambda: FileExistsError(errno.EEXIST, "File exists", "/o"), 2,
                    r"error: /o: File exists$"),
    "disk_full": (lambda: OSError(errno.ENOSPC, "No space left on device", "/o/d.npz"), 2,
                  r"error: /o/d\.npz: No space left on device$"),
    "memory": (lambda: MemoryError(), 2,  # 'models' has no --batch-size to suggest
               r"error: out of memory; try a smaller input$"),
}


@pytest.mark.parametrize("case", sorted(CLASSES))
def test_input_error_classes_are_one_line_exit_2(monkeypatch, capsys, case):
    make, code, pattern = CLASSES[case]

    def cmd(args):
        raise make()
    monkeypatch.setattr(models_command, "run", cmd)
    rc, _, err = _run(["models"], capsys)
    assert rc == code
    assert re.search(pattern, _one_line(err)), err


def _raise_in_package(exc):
    """Raise ``exc`` from a frame whose file is in the package (as our own code would)."""
    from minkunext.commands import checks
    ns = {}
    exec(compile("def f(e):\n    raise e\n", checks.__file__, "exec"), ns)
    ns["f"](exc)


@pytest.mark.parametrize("exc, text", [(KeyError("model"), "missing key 'model' in the input"),
                                       (ZeroDivisionError("division by zero"), "division by zero")])
def test_key_and_zero_division_from_our_code_are_input_errors(monkeypatch, capsys, exc, text):
    monkeypatch.setattr(models_command, "run", lambda args: _raise_in_package(exc))
    rc, _, err = _run(["models"], capsys)
    assert rc == 2 and text in _one_line(err)


def test_ctrl_c_exits_130_in_one_line(monkeypatch, capsys):
    def cmd(args):
        raise KeyboardInterrupt
    monkeypatch.setattr(models_command, "run", cmd)
    rc, _, err = _run(["models"], capsys)
    assert rc == 130 and _one_line(err) == "minkunext models: interrupted"


def test_a_bug_is_one_line_and_debug_shows_its_traceback(monkeypatch, capsys):
    def cmd(args):
        raise RuntimeError("index out of sync")
    monkeypatch.setattr(models_command, "run", cmd)
    rc, _, err = _run(["models"], capsys)
    line = _one_line(err)
    assert rc == 1 and "--debug" in line
    assert "internal error: RuntimeError: index out of sync" in line
    rc, _, err = _run(["--debug", "models"], capsys)
    assert rc == 1 and "Traceback" in err and "index out of sync" in err
    monkeypatch.setenv("MINKUNEXT_DEBUG", "1")
    rc, _, err = _run(["models"], capsys)
    assert rc == 1 and "Traceback" in err


def test_a_key_error_from_a_library_is_a_bug_not_an_input_error(monkeypatch, capsys):
    def cmd(args):
        _raise_ours(KeyError("x"))  # not raised in the package: an internal error
    monkeypatch.setattr(models_command, "run", cmd)
    rc, _, err = _run(["models"], capsys)
    assert rc == 1 and "internal error: KeyError" in _one_line(err)


# ---- argument ranges at parse time -----------------------------------------------------------

def _prep(*extra):
    return ["prepare", "--scans", "s", "--poses", "p.txt", "--out", "o", "--run", "r", *extra]


RANGES = [
    (_prep("--spacing", "-10"), "--spacing"), (_prep("--spacing", "0"), "--spacing"),
    (_prep("--length", "-20"), "--length"), (_prep("--crop", "0"), "--crop"),
    (_prep("--spacing", "nan"), "--spacing"), (_prep("--length", "inf"), "--length"),
    (["synth", "--out", "o", "--runs", "0"], "--runs"),
    (["synth", "--out", "o", "--runs", "-2"], "--runs"),
    (["synth", "--out", "o", "--seed", "-1"], "--seed"),
    (["synth", "--out", "o", "--train-spacing", "0"], "--train-spacing"),
    (["synth", "--out", "o", "--workers", "0"], "--workers"),
    (["embed", "x", "--out", "o.npz", "--batch-size", "0"], "--batch-size"),
    (["embed", "x", "--out", "o.npz", "--raw", "--crop", "-5"], "--crop"),
    (["evaluate", "--root", "r", "--batch-size", "-1"], "--batch-size"),
    (["evaluate", "--root", "r", "--bootstrap", "0"], "--bootstrap"),
    (["smoke", "--clouds", "0"], "--clouds"),
    (["index", "--out", "m", "--nprobe", "0"], "--nprobe"),
    (["index", "--out", "m", "--nlist", "-1"], "--nlist"),
    (["index", "--out", "m", "--num-points", "0"], "--num-points"),
    (["localize", "q", "--map", "m", "-k", "0"], "-k"),
]


@pytest.mark.parametrize("argv, flag", RANGES, ids=[f"{a[0]} {f} {a[-1]}" for a, f in RANGES])
def test_meaningless_arguments_are_refused_at_parse_time(capsys, argv, flag):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    line = _one_line(capsys.readouterr().err)  # no usage block: one line
    assert f"argument {flag}: expected" in line and line.startswith(f"minkunext {argv[0]}: error")


# ---- output paths before work, folder inputs --------------------------------------------------

@pytest.fixture(scope="module")
def maps(tmp_path_factory):
    """Four benchmark submaps and a tiny checkpoint."""
    import torch

    from minkunext.models import create_model
    from minkunext.models.checkpoint import save_checkpoint
    root = tmp_path_factory.mktemp("maps")
    rng = np.random.default_rng(0)
    (root / "maps").mkdir()
    for i in range(4):
        rng.uniform(-1, 1, (4096, 3)).tofile(root / "maps" / f"{i:03d}.bin")
    torch.manual_seed(0)
    save_checkpoint(create_model("minkloc3d", planes=(4, 4, 4), descriptor_dim=8), root / "m.pt")
    return root


def _embed(maps, out, *extra):
    return ["embed", str(maps / "maps"), "--checkpoint", str(maps / "m.pt"), "--out", str(out),
            "--device", "cpu", *extra]


OUTPUTS = {
    "embed_out_is_a_folder": (lambda d, m: _embed(m, d), r"--out .*: is a folder, expected a file"),
    "embed_out_under_a_file": (lambda d, m: _embed(m, m / "m.pt" / "x.npz"),
                               r"--out .*m\.pt is a file, not a folder"),
    "synth_out_is_a_file": (lambda d, m: ["synth", "--out", str(m / "m.pt")],
                            r"--out .*: exists and is not a folder"),
    "evaluate_out_is_a_file": (lambda d, m: ["evaluate", "--root", str(d), "--out",
                                             str(m / "m.pt")],
                               r"--out .*exists and is not a folder"),
    "tuples_pickle_is_a_folder": (lambda d, m: ["tuples", "--root", str(d), "--out",
                                                str(d / "t.npz"), "--pickle", str(d)],
                                  r"--pickle .*: is a folder"),
}


@pytest.mark.parametrize("case", sorted(OUTPUTS))
def test_output_paths_are_checked_before_any_work(tmp_path, maps, capsys, case):
    argv, pattern = OUTPUTS[case]
    rc, out, err = _run(argv(tmp_path, maps), capsys)
    assert rc == 2 and re.search(pattern, _one_line(err)), err
    assert "device:" not in out and "note:" not in out  # no model was loaded: no work done


@pytest.mark.parametrize("leftover", [".000.bin.123.tmp", ".hidden.bin", "001.bin.tmp", "x.bin~"])
def test_folder_inputs_skip_hidden_and_temporary_files(tmp_path, maps, capsys, leftover):
    folder = tmp_path / "maps"
    shutil.copytree(maps / "maps", folder)
    (folder / leftover).write_bytes(b"partial")
    rc, out, err = _run(["embed", str(folder), "--checkpoint", str(maps / "m.pt"), "--out",
                         str(tmp_path / "d.npz"), "--device", "cpu"], capsys)
    assert rc == 0, err
    with np.load(tmp_path / "d.npz") as z:
        assert [p.split("/")[-1] for p in z["paths"]] == [f"{i:03d}.bin" for i in range(4)]
        assert z["descriptors"].shape == (4, 8) and np.isfinite(z["descriptors"]).all()


@pytest.mark.parametrize("bad", [b"", b"\x00" * 100, np.full((4096, 3), np.nan).tobytes()],
                         ids=["empty", "truncated", "nan"])
def test_embed_skip_bad_lists_the_bad_file_and_keeps_the_rest(tmp_path, maps, capsys, bad):
    folder = tmp_path / "maps"
    shutil.copytree(maps / "maps", folder)
    (folder / "002.bin").write_bytes(bad)
    argv = ["embed", str(folder), "--checkpoint", str(maps / "m.pt"), "--out",
            str(tmp_path / "d.npz"), "--device", "cpu"]
    rc, out, err = _run(argv, capsys)
    assert rc == 2 and "002.bin" in _one_line(err) and not (tmp_path / "d.npz").exists()
    rc, out, err = _run(argv + ["--skip-bad"], capsys)
    assert rc == 0 and "skipped: " in out and "002.bin" in out
    with np.load(tmp_path / "d.npz") as z:
        assert [p.split("/")[-1] for p in z["paths"]] == ["000.bin", "001.bin", "003.bin"]


def test_a_missing_input_among_many_is_named_before_the_model_loads(tmp_path, maps, capsys):
    rc, out, err = _run(["embed", str(maps / "maps" / "000.bin"), str(tmp_path / "nope.bin"),
                         "--checkpoint", str(maps / "m.pt"), "--out", str(tmp_path / "d.npz")],
                        capsys)
    assert rc == 2 and "nope.bin: input not found" in _one_line(err) and "device:" not in out


# ---- synth: a resumed run rebuilds what differs from what it wrote ----------------------------

@pytest.fixture(scope="module")
def town(tmp_path_factory):
    root = tmp_path_factory.mktemp("town")
    assert main(["synth", "--out", str(root), "--preset", "tiny", "--runs", "1"]) == 0
    return root


def _zero_page(b):
    return b[:4096] + bytes(4096) + b[8192:]


def _nudge_value(b):
    a = np.frombuffer(b, np.float64).copy()
    a[100] = a[100] * 0.5
    return a.tobytes()


def _swap_points(b):
    a = np.frombuffer(b, np.float64).reshape(-1, 3).copy()
    a[[0, 1]] = a[[1, 0]]
    return a.tobytes()


@pytest.mark.parametrize("damage", [_zero_page, _nudge_value, _swap_points],
                         ids=lambda f: f.__name__)
def test_synth_rerun_rebuilds_a_damaged_file(tmp_path, town, capsys, damage):
    """Damage that still looks like a valid submap (right size, finite, in [-1, 1])."""
    root = tmp_path / "t"
    shutil.copytree(town, root)
    files = sorted((root / "synth" / "run_00" / "pointcloud_20m").glob("*.bin"))
    target = files[len(files) // 2]
    good = target.read_bytes()
    target.write_bytes(damage(good))
    capsys.readouterr()
    assert main(["synth", "--out", str(root), "--preset", "tiny", "--runs", "1"]) == 0
    assert "rebuilt 1 submap file(s)" in capsys.readouterr().out
    assert target.read_bytes() == good


@pytest.mark.parametrize("drop", ["model_name", "state_dict"])
def test_a_checkpoint_missing_a_field_is_named(tmp_path, maps, capsys, drop):
    import torch
    obj = torch.load(maps / "m.pt", weights_only=True)
    del obj[drop]
    torch.save(obj, tmp_path / "bad.pt")
    rc, out, err = _run(["embed", str(maps / "maps"), "--checkpoint", str(tmp_path / "bad.pt"),
                         "--out", str(tmp_path / "d.npz"), "--device", "cpu"], capsys)
    assert rc == 2 and f"bad.pt: minkunext checkpoint without {drop}" in _one_line(err)


def test_embed_never_writes_non_finite_descriptors_and_names_the_files(tmp_path, maps, capsys):
    """Finite but huge weights overflow to Inf / NaN: before, the .npz held NaN rows."""
    import torch

    from minkunext.models import load_pretrained
    from minkunext.models.checkpoint import save_checkpoint
    model = load_pretrained(maps / "m.pt")
    with torch.no_grad():
        for name, p in model.named_parameters():
            if p.dim() > 1:
                p.mul_(1e12)
    save_checkpoint(model, tmp_path / "huge.pt")
    rc, out, err = _run(["embed", str(maps / "maps"), "--checkpoint", str(tmp_path / "huge.pt"),
                         "--out", str(tmp_path / "d.npz"), "--device", "cpu"], capsys)
    line = _one_line(err)
    assert rc == 2 and "000.bin" in line and "003.bin" in line and "with NaN or Inf" in line
    assert "clouds[" not in line and not (tmp_path / "d.npz").exists()


@pytest.mark.parametrize("command", ["train_config", "prepare_poses"])
def test_a_binary_file_given_as_text_is_named(tmp_path, maps, capsys, command):
    """UnicodeDecodeError carries no file name: the message must still say which file."""
    junk = tmp_path / ("junk.yaml" if command == "train_config" else "junk.csv")
    junk.write_bytes(bytes(range(128, 256)) * 4)
    argv = (["train", "--root", str(tmp_path), "--config", str(junk)] if command == "train_config"
            else ["prepare", "--scans", str(maps / "maps"), "--poses", str(junk), "--out",
                  str(tmp_path / "area"), "--run", "r"])
    rc, _, err = _run(argv, capsys)
    line = _one_line(err)
    assert rc == 2 and f"{junk}: not UTF-8 text" in line
