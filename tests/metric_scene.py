"""A small metric street scene (metres, z up) and scans of it from given poses, for the recording,
odometry and registration tests."""
from __future__ import annotations

import numpy as np


def _box_surface(rng, lo, hi, n):
    """``n`` points on the surface of the axis-aligned box [lo, hi] (sides and top)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    pts = rng.uniform(lo, hi, (n, 3))
    face = rng.integers(0, 5, n)
    for f, (axis, side) in enumerate([(0, 0), (0, 1), (1, 0), (1, 1), (2, 1)]):
        pts[face == f, axis] = (lo, hi)[side][axis]
    return pts


def metric_scene(seed: int = 0, extent: float = 60.0, density: float = 1.0) -> np.ndarray:
    """Points [N, 3] of a street along x: ground, two building rows with gaps, poles and boxes."""
    rng = np.random.default_rng(seed)
    parts = [np.c_[rng.uniform(-extent, extent, (int(8000 * density), 2)) * [1, 0.3],
                   rng.normal(0, 0.01, int(8000 * density))]]
    x = -extent
    while x < extent:  # building fronts of random width, depth and height on both sides
        w = rng.uniform(6, 14)
        for side in (-1, 1):
            y0 = side * rng.uniform(7, 10)
            h = rng.uniform(4, 12)
            lo = [x, min(y0, y0 + side * 8), 0]
            hi = [x + w - 1.5, max(y0, y0 + side * 8), h]
            parts.append(_box_surface(rng, lo, hi, int(600 * density * w / 10)))
        x += w
    for _ in range(int(25 * extent / 60)):  # poles and parked boxes
        cx, cy = rng.uniform(-extent, extent), rng.choice([-1, 1]) * rng.uniform(3, 6)
        s = rng.uniform(0.2, 2.0)
        parts.append(_box_surface(rng, [cx, cy, 0], [cx + s, cy + rng.uniform(0.2, 2), rng.uniform(1, 5)],
                                  int(150 * density)))
    return np.concatenate(parts)


def yaw_pose(x: float, y: float, yaw: float, z: float = 0.0) -> np.ndarray:
    m = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = [x, y, z]
    return m


def scan_from(scene: np.ndarray, pose: np.ndarray, max_range: float = 30.0,
              seed: int = 0, noise: float = 0.01) -> np.ndarray:
    """The scene points within ``max_range`` of the sensor at ``pose``, in the sensor frame."""
    rng = np.random.default_rng(seed)
    inv = np.linalg.inv(pose)
    local = scene @ inv[:3, :3].T + inv[:3, 3]
    local = local[np.linalg.norm(local[:, :2], axis=1) <= max_range]
    return local + rng.normal(0, noise, local.shape)
