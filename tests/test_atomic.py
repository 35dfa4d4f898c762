"""Atomic writes leave the file mode a plain open would (umask respected, existing mode kept)."""
import os
import stat
import sys

import pytest

from minkunext.atomic import atomic_write_bytes

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="POSIX file modes")


@pytest.fixture
def umask():
    """Set the process umask for one test, restore it afterwards."""
    old = os.umask(0o022)
    os.umask(old)
    yield lambda mask: os.umask(mask)
    os.umask(old)


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


@pytest.mark.parametrize("mask", [0o022, 0o027, 0o002, 0o077])
def test_new_file_gets_the_umask_mode(tmp_path, umask, mask):
    umask(mask)
    plain = tmp_path / "plain.txt"
    with open(plain, "wb") as f:
        f.write(b"x")
    atomic_write_bytes(tmp_path / "atomic.txt", b"x")
    assert _mode(tmp_path / "atomic.txt") == 0o666 & ~mask == _mode(plain)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left


def test_existing_file_keeps_its_mode(tmp_path, umask):
    umask(0o022)
    target = tmp_path / "kept.bin"
    target.write_bytes(b"old")
    os.chmod(target, 0o640)
    atomic_write_bytes(target, b"new")
    assert target.read_bytes() == b"new" and _mode(target) == 0o640


def test_results_and_checkpoints_are_group_readable(tmp_path, umask):
    """The writers that go through atomic_write_bytes: a results folder and a checkpoint."""
    from minkunext.evaluation.report import write_results
    from minkunext.models import create_model, save_checkpoint
    umask(0o027)
    rec = [50.0 + i for i in range(25)]
    files = write_results({"oxford": {"ar@1": 50.0, "ar@1%": 60.0, "recall_at_n": rec}},
                          tmp_path / "res")
    save_checkpoint(create_model("minkloc3d", planes=(4, 4, 4), descriptor_dim=8),
                    tmp_path / "m.pt")
    for p in list(files.values()) + [tmp_path / "m.pt"]:
        assert _mode(p) == 0o640, p
