"""Readers for the scans and poses users have: KITTI / nuScenes / benchmark ``.bin``, PCD, PLY,
LAS / LAZ, ``.npy``; KITTI pose files and pose CSVs. PCD, PLY and LAS use pypcd4, plyfile and laspy
(the ``io`` extra)."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Optional, Union

import numpy as np

PathLike = Union[str, os.PathLike]
BIN_LAYOUTS = {"kitti": (np.float32, 4), "nuscenes": (np.float32, 5), "benchmark": (np.float64, 3)}


def _need(module: str, path: Path):
    try:
        return __import__(module)
    except ImportError:
        raise ImportError(f"{path}: reading this format needs '{module}' "
                          f"(pip install 'minkunext[io]')") from None


def _bin_layout(path: Path, layout: Optional[str]) -> str:
    if layout is not None:
        if layout not in BIN_LAYOUTS:
            raise ValueError(f"{path}: unknown .bin layout {layout!r}, expected {sorted(BIN_LAYOUTS)}")
        return layout
    size = path.stat().st_size
    if path.name.endswith(".pcd.bin"):
        return "nuscenes"
    if size == 4096 * 24:
        return "benchmark"
    return "kitti"


def read_points(path: PathLike, fmt: Optional[str] = None) -> np.ndarray:
    """Points of a scan file as float64 [N, 3] or [N, 4] (x, y, z[, intensity])."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: scan file not found")
    suffix = path.suffix.lower()
    if suffix == ".bin":
        layout = _bin_layout(path, fmt)
        dtype, cols = BIN_LAYOUTS[layout]
        size = path.stat().st_size
        rec = np.dtype(dtype).itemsize * cols
        if size % rec:
            raise ValueError(f"{path}: {size} bytes is not a multiple of {rec} ({layout} layout: "
                             f"{cols} x {np.dtype(dtype).name})")
        pts = np.fromfile(path, dtype=dtype).reshape(-1, cols)[:, :4].astype(np.float64)
    elif suffix == ".npy":
        try:
            pts = np.load(path, allow_pickle=False)
        except ValueError as e:
            raise ValueError(f"{path}: not a plain numeric .npy ({e})") from None
        if pts.ndim != 2 or pts.shape[1] < 3:
            raise ValueError(f"{path}: expected an array [N, 3+], got shape {pts.shape}")
        pts = pts[:, :4].astype(np.float64)
    elif suffix == ".pcd":
        pypcd4 = _need("pypcd4", path)
        try:
            pc = pypcd4.PointCloud.from_path(str(path))
        except Exception as e:  # noqa: BLE001
            raise ValueError(f"{path}: unreadable PCD ({e})") from None
        fields = list(pc.fields)
        missing = [f for f in ("x", "y", "z") if f not in fields]
        if missing:
            raise ValueError(f"{path}: PCD lacks field(s) {missing} (has {fields})")
        want = ["x", "y", "z"] + (["intensity"] if "intensity" in fields else [])
        pts = pc.numpy(want).astype(np.float64)
    elif suffix == ".ply":
        plyfile = _need("plyfile", path)
        try:
            v = plyfile.PlyData.read(str(path))["vertex"]
        except Exception as e:  # noqa: BLE001
            raise ValueError(f"{path}: unreadable PLY ({e})") from None
        cols = [v[c] for c in ("x", "y", "z")]
        names = v.data.dtype.names
        if "intensity" in names:
            cols.append(v["intensity"])
        pts = np.stack(cols, 1).astype(np.float64)
    elif suffix in (".las", ".laz"):
        laspy = _need("laspy", path)
        try:
            las = laspy.read(str(path))
        except Exception as e:  # noqa: BLE001
            raise ValueError(f"{path}: unreadable LAS/LAZ ({e})") from None
        pts = np.stack([las.x, las.y, las.z, las.intensity], 1).astype(np.float64)
    else:
        raise ValueError(f"{path}: unknown scan format {suffix!r} (.bin .npy .pcd .ply .las .laz)")
    return pts


def read_kitti_poses(path: PathLike) -> np.ndarray:
    """A KITTI pose file (3x4 row-major per line) -> [N, 4, 4]."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: pose file not found")
    try:
        rows = np.loadtxt(path, ndmin=2)
    except ValueError as e:
        raise ValueError(f"{path}: non-numeric pose values ({e})") from None
    if rows.shape[1] != 12:
        raise ValueError(f"{path}: expected 12 numbers a line (3x4 pose), got {rows.shape[1]}")
    return _to_4x4(rows)


def _to_4x4(rows: np.ndarray) -> np.ndarray:
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    return poses


def read_pose_csv(path: PathLike):
    """A pose CSV -> (timestamps [N], poses [N, 4, 4]). Accepts columns
    ``timestamp,x,y[,z[,yaw]]`` (yaw in radians) or ``frame,time,r00..r23`` (3x4 pose rows)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: pose CSV not found")
    with open(path) as f:
        header = [h.strip().lower() for h in f.readline().split(",")]
    try:
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except ValueError as e:
        raise ValueError(f"{path}: non-numeric values ({e})") from None
    if len(data) == 0:
        raise ValueError(f"{path}: no poses")
    if "r00" in header:
        cols = [header.index(f"r{i}{j}") for i in range(3) for j in range(4)]
        tcol = header.index("time") if "time" in header else 0
        return data[:, tcol], _to_4x4(data[:, cols])
    need = ["timestamp", "x", "y"]
    missing = [c for c in need if c not in header]
    if missing:
        raise ValueError(f"{path}: missing column(s) {missing} in header {header}")
    t = data[:, header.index("timestamp")]
    poses = np.tile(np.eye(4), (len(data), 1, 1))
    poses[:, 0, 3] = data[:, header.index("x")]
    poses[:, 1, 3] = data[:, header.index("y")]
    if "z" in header:
        poses[:, 2, 3] = data[:, header.index("z")]
    if "yaw" in header:
        yaw = data[:, header.index("yaw")]
        c, s = np.cos(yaw), np.sin(yaw)
        poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = c, -s, s, c
    return t, poses
