"""Simulated LiDARs ray-cast against the town with occlusion: a spinning multi-beam sensor and a
push-broom 2D scanner. Static geometry goes through Embree (``embreex``, the ``synth`` extra);
the moving objects within range go into a small per-scan Embree scene."""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence

import numpy as np

from .town import Box, Cylinder, Sphere

# ---------------------------------------------------------------- triangles of the primitives


def _box_triangles(b: Box) -> np.ndarray:
    sx, sy, sz = (s / 2 for s in b.size)
    v = np.array([[x, y, z] for z in (-sz, sz) for y in (-sy, sy) for x in (-sx, sx)])
    c, s = np.cos(b.yaw), np.sin(b.yaw)
    v = v @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + np.asarray(b.centre)
    f = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1), (2, 3, 7), (2, 7, 6),
         (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)]
    return v[np.array(f)]


def _unit_sphere(subdiv: int = 1):
    t = (1 + 5 ** 0.5) / 2
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                  [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]])
    tris = v[f]
    for _ in range(subdiv):
        a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
        ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
        tris = np.concatenate([np.stack(x, 1) for x in
                               ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
    return tris / np.linalg.norm(tris, axis=2, keepdims=True)


_SPHERE = _unit_sphere(1)


def _sphere_triangles(s: Sphere, rng: Optional[np.random.Generator] = None) -> np.ndarray:
    tris = _SPHERE * np.asarray(s.radius)
    if rng is not None:  # lumpy crowns
        tris = tris * rng.uniform(0.85, 1.15, (len(tris), 1, 1))
    return tris + np.asarray(s.centre)


def _cylinder_triangles(c: Cylinder, sides: int = 10) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, sides + 1)
    ring = np.stack([np.cos(a), np.sin(a)], 1) * c.radius + np.asarray(c.centre[:2])
    z0, z1 = c.centre[2], c.centre[2] + c.height
    tris = []
    for i in range(sides):
        p, q = ring[i], ring[i + 1]
        tris.append([[*p, z0], [*q, z0], [*q, z1]])
        tris.append([[*p, z0], [*q, z1], [*p, z1]])
    return np.array(tris)


def objects_to_triangles(objects: Sequence[object], ground_extent=None, seed: int = 0) -> np.ndarray:
    """One float32 triangle soup [T, 3, 3] of the objects (plus a ground quad when given as
    (xmin, ymin, xmax, ymax))."""
    rng = np.random.default_rng(seed)
    parts = []
    for o in objects:
        if isinstance(o, Box):
            parts.append(_box_triangles(o))
        elif isinstance(o, Sphere):
            parts.append(_sphere_triangles(o, rng))
        elif isinstance(o, Cylinder):
            parts.append(_cylinder_triangles(o))
        else:
            raise TypeError(f"unknown object {type(o).__name__}")
    if ground_extent is not None:
        x0, y0, x1, y1 = ground_extent
        q = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], float)
        parts.append(q[np.array([[0, 1, 2], [0, 2, 3]])])
    return np.concatenate(parts).astype(np.float32)


# ---------------------------------------------------------------- ray casting


class RayCaster:
    """Closest hit distance along rays against a static triangle soup (Embree)."""

    def __init__(self, triangles: np.ndarray):
        try:
            from embreex import rtcore_scene
            from embreex.mesh_construction import TriangleMesh
        except ImportError:
            raise ImportError("the synthetic town ray-casts with Embree: pip install "
                              "'minkunext[synth]' (embreex)") from None
        self.scene = rtcore_scene.EmbreeScene()
        self._mesh = TriangleMesh(self.scene, np.ascontiguousarray(triangles, dtype=np.float32))
        self.num_triangles = len(triangles)

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Distance to the first hit of each ray (inf where nothing is hit)."""
        res = self.scene.run(np.ascontiguousarray(origins, np.float32),
                             np.ascontiguousarray(directions, np.float32), output=1)
        t = res["tfar"].astype(np.float64)
        t[res["geomID"] < 0] = np.inf
        return t


# ---------------------------------------------------------------- sensors


@dataclass
class SpinningLidar:
    """A multi-beam spinning sensor (Velodyne-like): ``beams`` elevations in [low, high] degrees,
    ``azimuths`` steps a revolution, mounted ``height`` above the ground."""

    beams: int = 32
    azimuths: int = 720
    low: float = -25.0
    high: float = 3.0
    height: float = 1.9
    max_range: float = 70.0
    range_noise: float = 0.02
    dropout: float = 0.05

    def directions(self) -> np.ndarray:
        el = np.deg2rad(np.linspace(self.low, self.high, self.beams))
        az = np.linspace(0, 2 * np.pi, self.azimuths, endpoint=False)
        e, a = np.meshgrid(el, az, indexing="ij")
        return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)


@dataclass
class PushBroomLidar:
    """A 2D scanner (LMS-151-like) sweeping a vertical plane across the motion: ``beams`` over
    ``fov`` degrees, tilted ``tilt`` degrees backwards; scans accumulate along the trajectory."""

    beams: int = 541  # 0.5 degree steps, as the LMS-151
    fov: float = 270.0
    tilt: float = 10.0
    height: float = 2.0
    max_range: float = 50.0
    range_noise: float = 0.02
    dropout: float = 0.05

    def directions(self) -> np.ndarray:
        th = np.deg2rad(np.linspace(-self.fov / 2, self.fov / 2, self.beams))  # 0 = up
        d = np.stack([np.zeros_like(th), np.sin(th), np.cos(th)], 1)
        t = np.deg2rad(self.tilt)
        rot = np.array([[np.cos(t), 0, -np.sin(t)], [0, 1, 0], [np.sin(t), 0, np.cos(t)]])
        return d @ rot.T


def scan(sensor, caster: RayCaster, pose: np.ndarray, moving: List[Box],
         rng: np.random.Generator) -> np.ndarray:
    """One scan in the sensor frame (x forward, y left, z up) from vehicle pose [4, 4]."""
    d_local = sensor.directions()
    R, t = pose[:3, :3], pose[:3, 3] + np.array([0, 0, sensor.height])
    d = d_local @ R.T
    o = np.broadcast_to(t, d.shape)
    r = caster.cast(o, d)
    near = [b for b in moving if np.hypot(b.centre[0] - t[0], b.centre[1] - t[1])
            < sensor.max_range + 5.0]
    if near:  # the few moving objects in range: a small per-scan Embree scene
        r = np.minimum(r, RayCaster(objects_to_triangles(near)).cast(o, d))
    keep = np.isfinite(r) & (r < sensor.max_range) & (rng.random(len(r)) >= sensor.dropout)
    r = r[keep] + rng.normal(0, sensor.range_noise, int(keep.sum()))
    return (d_local[keep] * r[:, None]).astype(np.float32)


def sensor_offset(sensor) -> np.ndarray:
    """Sensor-to-vehicle transform (the mount height)."""
    T = np.eye(4)
    T[2, 3] = sensor.height
    return T
