"""Training augmentation as released by MinkLoc3Dv2 / MinkUNeXt (``aug_mode = 1``, PNV datasets).

Per cloud, in this order (the released ``TrainTransform``, applied in the dataset's ``__getitem__``):

1. ``jitter``: every coordinate of every point gets its own N(0, sigma) noise, sigma = 0.001,
   clamped (not resampled) to [-0.002, 0.002].
2. ``remove_random_points``: r ~ U(0, 0.1); ``floor(N * r)`` distinct points, picked uniformly.
3. ``translate``: ONE offset per cloud, N(0, 0.01) independently per axis (the released argument
   is called ``max_delta`` but it is a standard deviation, not a bound).
4. ``erase_block``: with probability 0.4, the axis-aligned XY bounding box of the cloud (over all
   of its rows) gives ``area = span_x * span_y``; ``s ~ U(0.02, 0.33)``, ``a ~ U(0.3, 3.3)``,
   ``h = sqrt(s * area * a)`` (along y), ``w = sqrt(s * area / a)`` (along x); corner
   ``x0 = min_x + U(0, 1) * (span_x - w)``, ``y0 = min_y + U(0, 1) * (span_y - h)``. Points with
   ``x0 < x < x0 + w`` and ``y0 < y < y0 + h`` (strict; any z) are removed. No retries: when a
   side exceeds the span, the rectangle overhangs the extent.

Per batch (the released ``TrainSetTransform``, applied in ``collate_fn`` to the concatenation of all
clouds of the batch, so ONE draw for the whole batch; ``augment_batch``, after ``augment_cloud``):

5. ``rotate_z``: theta ~ U(-5, 5) degrees about z; points are row vectors multiplied by
   ``R = [[c, -s, 0], [s, c, 0], [0, 0, 1]]`` (``points @ R``, as released).
6. ``flip``: one u ~ U(0, 1): u <= 0.25 negates x, else u <= 0.5 negates y, (else u <= 0.5 + p_z
   negates z; p_z = 0): at most one axis, never both x and y; no flip with probability 0.5.

"Removed" points. The released code does not delete removed points (steps 2 and 4): it sets them
to (0, 0, 0) so the cloud keeps its size. After step 2 those zeros are translated by step 3 (they
then sit at the cloud's offset and take part in step 4's bounding box), the zeros of step 4 stay at
the origin, and steps 5-6 move them like any point; quantisation then merges them into one or two
occupied cells. ``mode="zero"`` (the default, ``AugmentationConfig.removal="zero"``) reproduces
this; ``mode="drop"`` deletes the points instead. Neither mode can leave an empty cloud: "zero"
keeps every row, and "drop" always keeps at least one point (``remove_random_points`` removes at
most N - 1; ``erase_block`` keeps the lowest-indexed point of the rectangle when it would cover
the whole cloud).

Differences from ``REFERENCE.md`` ("Training"), which states the recipe in words: removed points
are zeroed, not deleted (above); the removed count is ``floor(N * r)``; the translation is one
vector per cloud; the erase rectangle can overhang the cloud's extent, spans all z, and is drawn
over the cloud after translation; rotation and flip are drawn once per batch and the flips are
mutually exclusive. The released code draws from the global ``random`` / ``numpy.random`` /
``torch`` generators; here every draw comes from an explicit ``numpy.random.Generator`` so a run
is reproducible for a seed (bit-exact resume), not bit-identical to the released runs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import List, Optional, Sequence, Tuple

import numpy as np

_MODES = ("zero", "drop")


@dataclass
class AugmentationConfig:
    """Parameters of the released ``aug_mode = 1`` training augmentation (defaults as released)."""

    enabled: bool = True
    jitter_sigma: float = 0.001
    jitter_clip: Optional[float] = 0.002
    remove_min: float = 0.0
    remove_max: float = 0.1
    translate_sigma: float = 0.01
    erase_p: float = 0.4
    erase_scale: Tuple[float, float] = (0.02, 0.33)
    erase_ratio: Tuple[float, float] = (0.3, 3.3)
    rotate_max_deg: float = 5.0
    flip_p: Tuple[float, float, float] = (0.25, 0.25, 0.0)
    removal: str = "zero"
    # imitating a spinning sensor on clouds of another (not released; off by default, applied
    # before the released chain and whether or not it is enabled; see ``height_slab``/``squash_z``)
    slab_p: float = 0.0
    slab_height: Tuple[float, float] = (0.08, 0.14)
    squash_p: float = 0.0
    squash_scale: Tuple[float, float] = (0.1, 0.2)

    def __post_init__(self) -> None:
        """Normalise sequences to tuples and validate every field."""
        self.erase_scale = _pair("erase_scale", self.erase_scale, positive=True)
        self.erase_ratio = _pair("erase_ratio", self.erase_ratio, positive=True)
        self.slab_height = _pair("slab_height", self.slab_height, positive=True)
        self.squash_scale = _pair("squash_scale", self.squash_scale, positive=True)
        try:
            self.flip_p = tuple(float(v) for v in self.flip_p)
        except TypeError:
            raise ValueError(f"flip_p: expected 3 probabilities, got {self.flip_p!r}") from None
        if not isinstance(self.enabled, bool):
            raise ValueError(f"enabled: expected a bool, got {self.enabled!r}")
        for name in ("jitter_sigma", "translate_sigma", "rotate_max_deg"):
            _non_negative(name, getattr(self, name))
        if self.jitter_clip is not None:
            _non_negative("jitter_clip", self.jitter_clip)
        _check_range("remove_min/remove_max", self.remove_min, self.remove_max)
        _check_probability("erase_p", self.erase_p)
        _check_probability("slab_p", self.slab_p)
        _check_probability("squash_p", self.squash_p)
        _check_flip(self.flip_p)
        if self.removal not in _MODES:
            raise ValueError(f"removal: expected one of {_MODES}, got {self.removal!r}")

    @property
    def active(self) -> bool:
        """Whether any step runs: the released chain or a sensor imitation."""
        return self.enabled or self.slab_p > 0 or self.squash_p > 0

    @classmethod
    def field_names(cls) -> Tuple[str, ...]:
        """Names of the config's fields."""
        return tuple(f.name for f in fields(cls))


# ----------------------------------------------------------------------------- validation

def _number(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name}: expected a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    return v


def _non_negative(name: str, value: object) -> float:
    v = _number(name, value)
    if v < 0:
        raise ValueError(f"{name}: expected >= 0, got {value!r}")
    return v


def _check_probability(name: str, value: object) -> float:
    v = _number(name, value)
    if not 0.0 <= v <= 1.0:
        raise ValueError(f"{name}: expected a probability in [0, 1], got {value!r}")
    return v


def _check_range(name: str, lo: object, hi: object) -> Tuple[float, float]:
    a, b = _number(name, lo), _number(name, hi)
    if not 0.0 <= a <= b <= 1.0:
        raise ValueError(f"{name}: expected 0 <= min <= max <= 1, got ({lo!r}, {hi!r})")
    return a, b


def _pair(name: str, value: object, positive: bool) -> Tuple[float, float]:
    try:
        a, b = value  # type: ignore[misc]
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a (min, max) pair, got {value!r}") from None
    a, b = _number(name, a), _number(name, b)
    if (positive and a <= 0) or a > b:
        raise ValueError(f"{name}: expected 0 < min <= max, got {value!r}")
    return a, b


def _check_flip(p: Sequence[float]) -> Tuple[float, float, float]:
    if len(p) != 3:
        raise ValueError(f"flip_p: expected 3 probabilities (x, y, z), got {tuple(p)!r}")
    for v in p:
        _check_probability("flip_p", v)
    if sum(p) > 1.0 + 1e-12:
        raise ValueError(f"flip_p: the probabilities must sum to <= 1, got {tuple(p)!r}")
    return float(p[0]), float(p[1]), float(p[2])


def _check_points(points: object, name: str = "points") -> np.ndarray:
    """A float32 [N, 3] copy-free view of ``points`` (N >= 1, finite), else ValueError naming it."""
    if not isinstance(points, np.ndarray):
        raise ValueError(f"{name}: expected a numpy array [N, 3], got {type(points).__name__}")
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name}: expected shape [N, 3], got {tuple(points.shape)}")
    if points.shape[0] == 0:
        raise ValueError(f"{name}: the cloud is empty")
    if not (np.issubdtype(points.dtype, np.floating) or np.issubdtype(points.dtype, np.integer)):
        raise ValueError(f"{name}: expected real coordinates, got dtype {points.dtype}")
    p = points.astype(np.float32, copy=False)
    if not np.isfinite(p).all():
        raise ValueError(f"{name}: contains NaN or Inf")
    return p


def _check_clouds(clouds: object) -> List[np.ndarray]:
    if isinstance(clouds, np.ndarray) or not isinstance(clouds, Sequence):
        raise ValueError(f"clouds: expected a list of [N, 3] arrays, got {type(clouds).__name__}")
    return [_check_points(c, f"clouds[{i}]") for i, c in enumerate(clouds)]


def _check_rng(rng: object) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
    return rng


def _check_mode(mode: str) -> str:
    if mode not in _MODES:
        raise ValueError(f"mode: expected one of {_MODES}, got {mode!r}")
    return mode


def make_rng(seed: int, *keys: int) -> np.random.Generator:
    """An independent generator for (seed, *keys), e.g. (seed, epoch, batch): the same stream
    whatever the worker count or order, so augmentation resumes bit-exactly."""
    entropy = [seed, *keys]
    for i, v in enumerate(entropy):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"make_rng: argument {i} must be a non-negative int, got {v!r}")
    return np.random.default_rng(np.random.SeedSequence([int(v) for v in entropy]))


# ----------------------------------------------------------------------------- per cloud

def jitter(points: np.ndarray, rng: np.random.Generator, sigma: float = 0.001,
           clip: Optional[float] = 0.002) -> np.ndarray:
    """Add N(0, sigma) noise to every coordinate, clamped to [-clip, clip] (no clamp when None)."""
    p = _check_points(points)
    _check_rng(rng)
    sigma = _non_negative("sigma", sigma)
    noise = rng.normal(0.0, 1.0, size=p.shape) * sigma
    if clip is not None:
        c = _non_negative("clip", clip)
        noise = np.clip(noise, -c, c)
    return p + noise.astype(np.float32)


def remove_random_points(points: np.ndarray, rng: np.random.Generator, r_min: float = 0.0,
                         r_max: float = 0.1, mode: str = "zero") -> np.ndarray:
    """Remove ``floor(N * r)`` random distinct points, r ~ U(r_min, r_max): set them to (0, 0, 0)
    (``mode="zero"``, as released, shape kept) or delete them (``"drop"``, order kept, at least one
    point kept)."""
    p = _check_points(points)
    _check_rng(rng)
    lo, hi = _check_range("r_min/r_max", r_min, r_max)
    _check_mode(mode)
    n = p.shape[0]
    r = rng.uniform(lo, hi)
    k = int(n * r)
    if mode == "drop":
        k = min(k, n - 1)
    idx = rng.choice(n, size=k, replace=False)
    if mode == "zero":
        out = p.copy()
        out[idx] = 0.0
        return out
    keep = np.ones(n, dtype=bool)
    keep[idx] = False
    return p[keep]


def translate(points: np.ndarray, rng: np.random.Generator, sigma: float = 0.01) -> np.ndarray:
    """Shift the whole cloud by one offset drawn N(0, sigma) per axis (released ``max_delta``)."""
    p = _check_points(points)
    _check_rng(rng)
    sigma = _non_negative("sigma", sigma)
    offset = (rng.normal(0.0, 1.0, size=(1, 3)) * sigma).astype(np.float32)
    return p + offset


def erase_rectangle(points: np.ndarray, rng: np.random.Generator,
                    scale: Tuple[float, float] = (0.02, 0.33),
                    ratio: Tuple[float, float] = (0.3, 3.3)) -> Tuple[float, float, float, float]:
    """Draw the erase rectangle (x0, y0, w, h) over the cloud's XY bounding box, as released."""
    p = _check_points(points)
    _check_rng(rng)
    s_lo, s_hi = _pair("scale", scale, positive=True)
    a_lo, a_hi = _pair("ratio", ratio, positive=True)
    lo = p.min(axis=0).astype(np.float64)
    span = p.max(axis=0).astype(np.float64) - lo
    area = span[0] * span[1]
    erase_area = rng.uniform(s_lo, s_hi) * area
    aspect = rng.uniform(a_lo, a_hi)
    h = math.sqrt(erase_area * aspect)
    w = math.sqrt(erase_area / aspect)
    x0 = lo[0] + rng.uniform(0.0, 1.0) * (span[0] - w)
    y0 = lo[1] + rng.uniform(0.0, 1.0) * (span[1] - h)
    return float(x0), float(y0), float(w), float(h)


def erase_block(points: np.ndarray, rng: np.random.Generator, p: float = 0.4,
                scale: Tuple[float, float] = (0.02, 0.33), ratio: Tuple[float, float] = (0.3, 3.3),
                mode: str = "zero") -> np.ndarray:
    """With probability p remove the points strictly inside a random axis-aligned XY rectangle
    (any z; see ``erase_rectangle``): zeroed (``"zero"``, as released) or deleted (``"drop"``,
    at least one point kept)."""
    pts = _check_points(points)
    _check_rng(rng)
    prob = _check_probability("p", p)
    _check_mode(mode)
    if not rng.random() < prob:
        return pts.copy()
    x0, y0, w, h = erase_rectangle(pts, rng, scale, ratio)
    x = pts[:, 0].astype(np.float64)
    y = pts[:, 1].astype(np.float64)
    inside = (x0 < x) & (x < x0 + w) & (y0 < y) & (y < y0 + h)
    if mode == "zero":
        out = pts.copy()
        out[inside] = 0.0
        return out
    if inside.all():
        inside[0] = False  # never an empty cloud: keep the lowest-indexed point
    return pts[~inside]


def _maybe_draw(points: np.ndarray, rng: np.random.Generator, p: float,
                bounds: Tuple[float, float], name: str) -> Tuple[np.ndarray, Optional[float]]:
    """The checked points and, with probability p, a value ~ U(*bounds) (else None): the one
    draw of a step applied to a cloud at random."""
    pts = _check_points(points)
    _check_rng(rng)
    prob = _check_probability("p", p)
    lo, hi = _pair(name, bounds, positive=True)
    if not rng.random() < prob:
        return pts, None
    return pts, rng.uniform(lo, hi)


def height_slab(points: np.ndarray, rng: np.random.Generator, p: float = 1.0,
                height: Tuple[float, float] = (0.08, 0.14)) -> np.ndarray:
    """With probability p keep only the points at most h ~ U(*height) above the cloud's lowest
    one (deleted, whatever the removal mode: a spinning sensor never saw them): a facade seen
    whole by a push-broom sensor cut to the band a spinning sensor at street level sees."""
    pts, h = _maybe_draw(points, rng, p, height, "height")
    if h is None:
        return pts.copy()
    z = pts[:, 2]
    return pts[z <= z.min() + h]


def squash_z(points: np.ndarray, rng: np.random.Generator, p: float = 1.0,
             scale: Tuple[float, float] = (0.1, 0.2)) -> np.ndarray:
    """With probability p scale the heights above the cloud's lowest point by s ~ U(*scale):
    every point kept, the height spread of a push-broom submap brought to a spinning one's."""
    pts, s = _maybe_draw(points, rng, p, scale, "scale")
    out = pts.copy()
    if s is not None:
        z0 = out[:, 2].min()
        out[:, 2] = z0 + (out[:, 2] - z0) * np.float32(s)
    return out


def augment_cloud(points: np.ndarray, cfg: AugmentationConfig,
                  rng: np.random.Generator) -> np.ndarray:
    """The per-cloud chain: the sensor imitation where asked (``height_slab`` when
    ``cfg.slab_p`` > 0, ``squash_z`` when ``cfg.squash_p`` > 0), then, when ``cfg.enabled``, the
    released jitter, random point removal, translation and block erase. Nothing is drawn from
    rng for a step that is off; with every step off the input comes back unchanged (as
    float32)."""
    p = _check_points(points)
    _check_rng(rng)
    if cfg.slab_p > 0:
        p = height_slab(p, rng, cfg.slab_p, cfg.slab_height)
    if cfg.squash_p > 0:
        p = squash_z(p, rng, cfg.squash_p, cfg.squash_scale)
    if not cfg.enabled:
        return p.copy()
    p = jitter(p, rng, cfg.jitter_sigma, cfg.jitter_clip)
    p = remove_random_points(p, rng, cfg.remove_min, cfg.remove_max, cfg.removal)
    p = translate(p, rng, cfg.translate_sigma)
    return erase_block(p, rng, cfg.erase_p, cfg.erase_scale, cfg.erase_ratio, cfg.removal)


# ----------------------------------------------------------------------------- per batch

def rotation_z(theta: float) -> np.ndarray:
    """The float32 [3, 3] matrix R of ``points @ R`` for angle theta (radians) about z."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=np.float32)


def rotate_z(clouds: Sequence[np.ndarray], rng: np.random.Generator,
             max_deg: float = 5.0) -> List[np.ndarray]:
    """Rotate every cloud of the batch by ONE angle theta ~ U(-max_deg, max_deg) about z."""
    cs = _check_clouds(clouds)
    _check_rng(rng)
    m = _non_negative("max_deg", max_deg)
    theta = math.radians(m) * 2.0 * (rng.random() - 0.5)
    r = rotation_z(theta)
    return [c @ r for c in cs]


def flip(clouds: Sequence[np.ndarray], rng: np.random.Generator,
         p: Tuple[float, float, float] = (0.25, 0.25, 0.0)) -> List[np.ndarray]:
    """Negate at most one axis of every cloud of the batch, chosen by ONE draw: x with
    probability p[0], else y with p[1], else z with p[2]."""
    cs = _check_clouds(clouds)
    _check_rng(rng)
    px, py, pz = _check_flip(tuple(p))
    u = rng.random()
    cum = np.cumsum([px, py, pz])
    axis = next((i for i in range(3) if u <= cum[i] and (px, py, pz)[i] > 0), None)
    out = [c.copy() for c in cs]
    if axis is not None:
        for c in out:
            c[:, axis] = -c[:, axis]
    return out


def augment_batch(clouds: Sequence[np.ndarray], cfg: AugmentationConfig,
                  rng: np.random.Generator) -> List[np.ndarray]:
    """The per-batch chain (as released, after ``augment_cloud`` on each cloud): one rotation
    about z, then one flip, the same for every cloud of the batch; the clouds unchanged (as
    float32) when ``cfg.enabled`` is False, without drawing from rng."""
    cs = _check_clouds(clouds)
    _check_rng(rng)
    if not cfg.enabled:
        return [c.copy() for c in cs]
    cs = rotate_z(cs, rng, cfg.rotate_max_deg)
    return flip(cs, rng, cfg.flip_p)
