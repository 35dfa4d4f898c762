"""Routes through the town's streets and the vehicle poses of a run along them."""
from __future__ import annotations

from typing import Tuple

import numpy as np

from .town import TownLayout


def serpentine_loop(town: TownLayout) -> np.ndarray:
    """A closed route [K, 2] along every east-west street (alternating) and back up x = 0."""
    lines = town.street_lines()
    x0, x1 = lines[0], lines[-1]
    pts = []
    for k, y in enumerate(lines):
        a, b = (x0, x1) if k % 2 == 0 else (x1, x0)
        pts += [(a, y), (b, y)]
    pts.append((x0, lines[-1]))
    pts.append((x0, lines[0]))
    out = [pts[0]]
    for p in pts[1:]:
        if np.hypot(p[0] - out[-1][0], p[1] - out[-1][1]) > 1e-6:
            out.append(p)
    return np.asarray(out, float)


def drive(waypoints: np.ndarray, spacing: float, lane: float = 1.8, reverse: bool = False,
          start: float = 0.0, speed: float = 8.0) -> Tuple[np.ndarray, np.ndarray]:
    """Vehicle poses [N, 4, 4] every ``spacing`` m along the closed route, offset ``lane`` m to the
    right of the direction of travel, and their times in seconds."""
    w = waypoints[::-1] if reverse else waypoints
    seg = np.diff(w, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0], np.cumsum(seg_len)])
    s = (start + np.arange(0, cum[-1], spacing)) % cum[-1]
    s.sort()
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    u = seg[k] / seg_len[k, None]
    p = w[k] + u * (s - cum[k])[:, None]
    right = np.stack([u[:, 1], -u[:, 0]], 1)
    p = p + lane * right
    yaw = np.arctan2(u[:, 1], u[:, 0])
    poses = np.tile(np.eye(4), (len(s), 1, 1))
    c, sn = np.cos(yaw), np.sin(yaw)
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = c, -sn, sn, c
    poses[:, 0, 3], poses[:, 1, 3] = p[:, 0], p[:, 1]
    return poses, (s - s[0]) / speed


def gps_noise(n: int, rng: np.random.Generator, bias_step: float = 0.08, bias_max: float = 2.0,
              white: float = 0.3) -> np.ndarray:
    """[n, 2] GPS-like position errors: a bounded random-walk bias plus white noise (metres)."""
    steps = rng.normal(0, bias_step, (n, 2))
    bias = np.clip(np.cumsum(steps, axis=0), -bias_max, bias_max)
    return bias + rng.normal(0, white, (n, 2))
