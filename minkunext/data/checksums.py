"""Size and SHA-256 of files as written, recorded beside them, so that a resumed build keeps only
files that are still exactly what it wrote."""
from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path
from typing import Dict, Iterable, List

from ..atomic import atomic_write_bytes

log = logging.getLogger(__name__)


def file_digest(path: Path) -> List:
    """[size in bytes, SHA-256 hex] of a file."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return [path.stat().st_size, h.hexdigest()]


def _read(manifest: Path) -> Dict[str, list]:
    try:
        data = json.loads(manifest.read_text())
        return {str(k): list(v) for k, v in data["files"].items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        log.warning("%s: unreadable checksum record, ignored", manifest)
        return {}


def drop_damaged(folder: Path, manifest: Path) -> List[str]:
    """Delete every file of ``folder`` recorded in ``manifest`` whose size or checksum no longer
    matches (so that the builder writes it again); returns their names."""
    if not manifest.is_file():
        return []
    dropped = []
    for name, (size, digest) in _read(manifest).items():
        path = folder / name
        if not path.is_file() or Path(name).name != name:
            continue
        if path.stat().st_size != size or file_digest(path)[1] != digest:
            log.warning("%s: differs from the file written (size / SHA-256), rebuilding it", path)
            path.unlink()
            dropped.append(name)
    return dropped


def record_digests(folder: Path, names: Iterable[str], manifest: Path) -> None:
    """Write ``manifest``: size and SHA-256 of each named file of ``folder`` (atomically)."""
    files = {n: file_digest(folder / n) for n in sorted(names) if (folder / n).is_file()}
    atomic_write_bytes(manifest, (json.dumps({"version": 1, "files": files}, indent=0)
                                  + "\n").encode())
