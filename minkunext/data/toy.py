"""Quick street-like clouds (facades, poles, trees, cars) in the benchmark's normalised frame.

For benchmarks, smoke runs and tests that need realistic sparsity without a ray caster.
"""
from __future__ import annotations

import numpy as np


def _normalise(points: np.ndarray) -> np.ndarray:
    points = points - points.mean(0)
    return points / np.abs(points).max()


def street_cloud(rng: np.random.Generator, num_points: int = 4096) -> np.ndarray:
    """One ground-removed street-like submap, float64 [num_points, 3], zero mean, in [-1, 1]."""
    parts = []
    length = 20.0
    for side in (-1, 1):  # facades along both sides, with recesses and varied heights
        x0 = -length / 2
        while x0 < length / 2:
            w = rng.uniform(3, 9)
            h = rng.uniform(4, 15)
            y = side * (rng.uniform(6, 9) + rng.choice([0.0, 0.0, 1.5]))
            n = int(rng.integers(300, 900))
            parts.append(np.stack([rng.uniform(x0, x0 + w, n), np.full(n, y) + rng.normal(0, 0.03, n),
                                   rng.uniform(0.2, h, n)], 1))
            x0 += w + rng.uniform(0, 2)
    for _ in range(int(rng.integers(3, 8))):  # poles
        cx, cy, n = rng.uniform(-10, 10), rng.choice([-5.0, 5.0]), 60
        a = rng.uniform(0, 2 * np.pi, n)
        parts.append(np.stack([cx + 0.1 * np.cos(a), cy + 0.1 * np.sin(a), rng.uniform(0.2, 6, n)], 1))
    for _ in range(int(rng.integers(2, 6))):  # tree crowns and parked cars
        c = np.array([rng.uniform(-10, 10), rng.choice([-4.0, 4.0]), rng.uniform(1, 5)])
        n = int(rng.integers(150, 400))
        d = rng.normal(0, 1, (n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        parts.append(c + d * rng.uniform(0.8, 2.0) * np.array([1, 1, 0.7]))
    pts = np.concatenate(parts)
    pick = rng.choice(len(pts), size=num_points, replace=len(pts) < num_points)
    pts = pts[pick] + rng.normal(0, 0.02, (num_points, 3))
    return _normalise(pts)


def street_batch(num_clouds: int = 16, num_points: int = 4096, seed: int = 0) -> list:
    """A list of ``num_clouds`` street-like clouds from one seed."""
    rng = np.random.default_rng(seed)
    return [street_cloud(rng, num_points) for _ in range(num_clouds)]
