"""A procedural town: a grid of streets, buildings with varied footprints, heights and facade
recesses, trees, poles, walls / fences and parking slots; plus per-run change (parked cars,
vegetation, objects added / removed, moving vehicles and pedestrians). Deterministic from a seed.

Geometry is a list of axis-aligned or z-axis solids turned into one triangle soup for ray casting.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import List, Tuple

import numpy as np


@dataclass
class Box:
    """An axis-aligned box (after a rotation ``yaw`` about its vertical axis)."""

    centre: Tuple[float, float, float]
    size: Tuple[float, float, float]
    yaw: float = 0.0


@dataclass
class Sphere:
    centre: Tuple[float, float, float]
    radius: Tuple[float, float, float]  # ellipsoid radii


@dataclass
class Cylinder:
    centre: Tuple[float, float, float]  # base centre
    radius: float
    height: float


@dataclass
class TownLayout:
    """Static town plus the slots that change between runs."""

    size: float  # the town spans [0, size] x [0, size]
    block: float
    road: float
    static: List[object] = field(default_factory=list)
    trees: List[Tuple[float, float, float, float]] = field(default_factory=list)  # x, y, trunk h, crown r
    parking: List[Tuple[float, float, float]] = field(default_factory=list)  # x, y, yaw
    optional: List[object] = field(default_factory=list)  # bins, poles, barriers: toggled per run

    def street_lines(self) -> np.ndarray:
        """Coordinates of the street centre lines (same along x and y)."""
        pitch = self.block + self.road
        return np.arange(0, self.size + 1e-6, pitch)


def make_town(seed: int = 0, blocks: int = 3, block: float = 60.0, road: float = 14.0) -> TownLayout:
    """The static layout of a town of ``blocks`` x ``blocks`` city blocks."""
    rng = np.random.default_rng(seed)
    pitch = block + road
    size = blocks * pitch
    town = TownLayout(size=size, block=block, road=road)
    side = 2.5  # sidewalk width
    for bi in range(blocks):
        for bj in range(blocks):
            x0, y0 = bi * pitch + road / 2, bj * pitch + road / 2
            _block_buildings(rng, town, x0, y0, block, side)
            _block_street_furniture(rng, town, x0, y0, block, side)
    return town


def _block_buildings(rng, town: TownLayout, x0: float, y0: float, block: float, side: float):
    """Buildings along the four edges of a block, facing the street, with recesses and gaps."""
    for edge in range(4):
        pos = side
        while pos < block - side - 6:
            width = float(rng.uniform(7, 20))
            width = min(width, block - side - pos)
            depth = float(rng.uniform(8, 16))
            height = float(rng.choice([rng.uniform(4, 9), rng.uniform(9, 18), rng.uniform(18, 30)],
                                      p=[0.45, 0.4, 0.15]))
            setback = float(rng.choice([0.0, 0.0, rng.uniform(1, 4)]))
            if rng.random() < 0.12:  # an empty lot / gap
                pos += width
                continue
            # main volume + a recessed or protruding facade element
            parts = [(pos, width, setback, depth, height)]
            if width > 10 and rng.random() < 0.6:
                w2 = width * rng.uniform(0.25, 0.5)
                off = rng.uniform(0, width - w2)
                parts.append((pos + off, w2, setback - rng.uniform(0.8, 2.0), 2.0,
                              height * rng.uniform(0.3, 1.0)))
            if rng.random() < 0.4:  # a higher tower set back on the roof
                parts.append((pos + width * 0.25, width * 0.5, setback + depth * 0.3, depth * 0.4,
                              height + rng.uniform(3, 10)))
            for p, w, sb, d, h in parts:
                town.static.append(_edge_box(x0, y0, block, edge, p, w, side + sb, d, h))
            pos += width + float(rng.choice([0.0, 0.0, rng.uniform(1.5, 5)]))
        if rng.random() < 0.5:  # a wall or fence along part of the edge, at the sidewalk line
            a = rng.uniform(0, block * 0.5)
            ln = rng.uniform(8, 25)
            h = rng.choice([1.0, 1.8, 2.5])
            town.static.append(_edge_box(x0, y0, block, edge, a, min(ln, block - a), side - 0.3,
                                         0.25, h))


def _edge_box(x0, y0, block, edge, along, width, inset, depth, height) -> Box:
    """A box placed along edge ``edge`` of the block (0: south, 1: east, 2: north, 3: west)."""
    a = along + width / 2
    d = inset + depth / 2
    if edge == 0:
        c, s = (x0 + a, y0 + d), (width, depth)
    elif edge == 1:
        c, s = (x0 + block - d, y0 + a), (depth, width)
    elif edge == 2:
        c, s = (x0 + block - a, y0 + block - d), (width, depth)
    else:
        c, s = (x0 + d, y0 + block - a), (depth, width)
    return Box((c[0], c[1], height / 2), (s[0], s[1], height))


def _block_street_furniture(rng, town: TownLayout, x0, y0, block, side):
    """Trees, poles and parking slots along the curbs of the block."""
    curb = -1.0  # just outside the block, in the road's parking lane
    for edge in range(4):
        for along in np.arange(4, block - 4, 6.0):
            r = rng.random()
            if r < 0.35:
                x, y = _edge_point(x0, y0, block, edge, along + rng.uniform(-1, 1), side * 0.5)
                town.trees.append((x, y, float(rng.uniform(1.5, 3.5)), float(rng.uniform(1.5, 3.2))))
            elif r < 0.5:
                x, y = _edge_point(x0, y0, block, edge, along, side * 0.3)
                pole = Cylinder((x, y, 0.0), 0.12, float(rng.uniform(4, 8)))
                (town.optional if rng.random() < 0.2 else town.static).append(pole)
            elif r < 0.6:
                x, y = _edge_point(x0, y0, block, edge, along, side * 0.6)
                town.optional.append(Box((x, y, 0.5), (0.8, 0.8, 1.0)))  # bin / kiosk
        for along in np.arange(3, block - 3, 5.5):
            x, y = _edge_point(x0, y0, block, edge, along, curb - 1.0)
            yaw = 0.0 if edge in (0, 2) else np.pi / 2
            town.parking.append((x, y, yaw))


def _edge_point(x0, y0, block, edge, along, inset):
    if edge == 0:
        return x0 + along, y0 + inset
    if edge == 1:
        return x0 + block - inset, y0 + along
    if edge == 2:
        return x0 + block - along, y0 + block - inset
    return x0 + inset, y0 + block - along


def car(x: float, y: float, yaw: float, rng) -> List[Box]:
    """A parked car: body and cabin boxes."""
    length, width = float(rng.uniform(3.8, 5.0)), float(rng.uniform(1.7, 2.0))
    body = Box((x, y, 0.55), (length, width, 0.8), yaw)
    cabin = Box((x - 0.2 * np.cos(yaw), y - 0.2 * np.sin(yaw), 1.25),
                (length * 0.55, width * 0.9, 0.6), yaw)
    return [body, cabin]


def run_objects(town: TownLayout, run: int, seed: int = 0, change: float = 1.0) -> List[object]:
    """Objects of one run: static town + this run's parked cars, trees (denser or sparser
    crowns), optional objects present, with ``change`` scaling how much differs between runs."""
    rng = np.random.default_rng([seed, run, 7])
    objs = list(town.static)
    occupancy = float(np.clip(0.55 + 0.25 * change * rng.normal(), 0.15, 0.95))
    for x, y, yaw in town.parking:
        if rng.random() < occupancy:
            shift = rng.uniform(-1.0, 1.0) * change
            objs += car(x + shift * np.cos(yaw), y + shift * np.sin(yaw), yaw, rng)
    season = 1.0 + 0.25 * change * rng.uniform(-1, 1)  # vegetation denser or sparser
    for x, y, trunk, crown in town.trees:
        objs.append(Cylinder((x, y, 0.0), 0.2, trunk + crown * 0.5))
        r = crown * season * rng.uniform(0.9, 1.1)
        if rng.random() < 0.97:
            objs.append(Sphere((x, y, trunk + r * 0.8), (r, r, r * 0.8)))
    for o in town.optional:
        if rng.random() < 1.0 - 0.3 * change:
            objs.append(o)
    return objs


def moving_objects(town: TownLayout, run: int, t: float, seed: int = 0, count: int = 12) -> List[Box]:
    """Vehicles and pedestrians of a run at time ``t`` (seconds): boxes moving along streets."""
    out = []
    for pedestrian, line, speed, start, lane, sign, along_x in _traffic(
            float(town.size), float(town.block), float(town.road), run, seed, count):
        s = (start + speed * t * sign) % town.size
        x, y = (s, line + lane) if along_x else (line + lane, s)
        if pedestrian:
            out.append(Box((x, y, 0.85), (0.5, 0.5, 1.7)))
        else:
            out.append(Box((x, y, 0.8), (4.5, 1.9, 1.6) if along_x else (1.9, 4.5, 1.6)))
    return out


@lru_cache(maxsize=64)
def _traffic(size: float, block: float, road: float, run: int, seed: int, count: int) -> tuple:
    """The moving objects' parameters of a run (drawn once, not once per scan)."""
    rng = np.random.default_rng([seed, run, 11])
    lines = TownLayout(size=size, block=block, road=road).street_lines()
    out = []
    for k in range(count):
        pedestrian = k % 3 == 0
        line = float(rng.choice(lines))
        speed = float(rng.uniform(0.8, 1.6) if pedestrian else rng.uniform(4, 10))
        start = float(rng.uniform(0, size))
        lane = float(rng.choice([-1, 1]) * (road / 2 - 1.5 if pedestrian else 1.8))
        sign = int(rng.choice([-1, 1]))
        along_x = bool(rng.random() < 0.5)
        out.append((pedestrian, line, speed, start, lane, sign, along_x))
    return tuple(out)
