"""The released augmentation recipe pinned value by value (REFERENCE.md, "Training"), and the
statistics of the default chains on known clouds: what a changed default would move."""
import inspect
import math

import numpy as np
import pytest

from minkunext.training import augmentation as aug
from minkunext.training.augmentation import AugmentationConfig, augment_batch, augment_cloud
from minkunext.training.config import PRESETS, TrainConfig

# REFERENCE.md, "Training": per cloud jitter N(0, 0.001) clipped to 0.002; remove U(0, 0.1) of the
# points; translate N(0, 0.01) per axis; with probability 0.4 erase an XY rectangle of 2-33 % of
# the extent, aspect 0.3-3.3. Per batch: rotate about z by up to +-5 degrees, flip x or y with
# probability 0.25 each. Removed points are zeroed as released (augmentation.py's docstring).
RELEASED = {"enabled": True, "jitter_sigma": 0.001, "jitter_clip": 0.002, "remove_min": 0.0,
            "remove_max": 0.1, "translate_sigma": 0.01, "erase_p": 0.4,
            "erase_scale": (0.02, 0.33), "erase_ratio": (0.3, 3.3), "rotate_max_deg": 5.0,
            "flip_p": (0.25, 0.25, 0.0), "removal": "zero"}
# not released (imitating a spinning sensor): off by default, so the recipe stays the released one
OFF = {"slab_p": 0.0, "squash_p": 0.0}

# the same values as each transform's own defaults
FUNCTION_DEFAULTS = {
    "jitter": {"sigma": 0.001, "clip": 0.002},
    "remove_random_points": {"r_min": 0.0, "r_max": 0.1, "mode": "zero"},
    "translate": {"sigma": 0.01},
    "erase_rectangle": {"scale": (0.02, 0.33), "ratio": (0.3, 3.3)},
    "erase_block": {"p": 0.4, "scale": (0.02, 0.33), "ratio": (0.3, 3.3), "mode": "zero"},
    "rotate_z": {"max_deg": 5.0},
    "flip": {"p": (0.25, 0.25, 0.0)},
}


def test_default_config_is_the_released_recipe():
    cfg = AugmentationConfig()
    extra = {"slab_height", "squash_scale"}  # ranges of the steps that are off
    assert set(AugmentationConfig.field_names()) == set(RELEASED) | set(OFF) | extra
    for name, value in {**RELEASED, **OFF}.items():
        assert getattr(cfg, name) == value, name
    assert TrainConfig().augmentation == AugmentationConfig()
    for preset in ("baseline", "refined"):
        assert PRESETS[preset].augmentation == AugmentationConfig(), preset


@pytest.mark.parametrize("name", sorted(FUNCTION_DEFAULTS))
def test_transform_defaults_are_the_released_values(name):
    params = inspect.signature(getattr(aug, name)).parameters
    for arg, value in FUNCTION_DEFAULTS[name].items():
        assert params[arg].default == value, f"{name}({arg}=...)"


# ----------------------------------------------------------------------------- per batch

def batch_map(a: np.ndarray, b: np.ndarray):
    """(theta in degrees, flipped axis or None, residual) of ``b = a @ R(theta) @ F``, F a flip of
    x, of y or none, solved by least squares; of the two flips that fit a reflection, the one with
    the smaller angle."""
    m, *_ = np.linalg.lstsq(a.astype(np.float64), b.astype(np.float64), rcond=None)
    resid = float(np.abs(a.astype(np.float64) @ m - b).max())
    flips = [None] if np.linalg.det(m) > 0 else [0, 1]
    best = None
    for axis in flips:
        f = np.eye(3)
        if axis is not None:
            f[axis, axis] = -1
        r = m @ f
        theta = math.degrees(math.atan2(r[1, 0], r[0, 0]))
        if best is None or abs(theta) < abs(best[0]):
            best = (theta, axis, max(resid, float(np.abs(r[2] - [0, 0, 1]).max()),
                                     float(np.abs(r[:2, 2]).max())))
    return best


def test_batch_map_decodes_a_known_transform():
    a = np.random.default_rng(0).uniform(-1, 1, (50, 3)).astype(np.float32)
    b = a @ aug.rotation_z(math.radians(3.0))
    b[:, 1] = -b[:, 1]
    theta, axis, resid = batch_map(a, b)
    assert theta == pytest.approx(3.0, abs=1e-4) and axis == 1 and resid < 1e-5


def test_default_batch_chain_statistics():
    """augment_batch with the default config over 2000 batches: one angle and one flip per batch,
    angles U(-5, 5) degrees, x flipped 1/4, y 1/4, neither 1/2 of the time (bounds ~4 sigma)."""
    rng0 = np.random.default_rng(5)
    batch = [rng0.uniform(-1, 1, (40, 3)).astype(np.float32) for _ in range(2)]
    cfg = AugmentationConfig()
    n = 2000
    angles, flips = [], []
    for s in range(n):
        out = augment_batch(batch, cfg, np.random.default_rng(s))
        maps = [batch_map(a, b) for a, b in zip(batch, out)]
        assert all(m[2] < 1e-5 for m in maps), maps  # a rotation about z and a flip, nothing else
        assert maps[0][1] == maps[1][1] and abs(maps[0][0] - maps[1][0]) < 1e-3  # one per batch
        angles.append(maps[0][0])
        flips.append(maps[0][1])
    angles = np.array(angles)
    assert np.abs(angles).max() <= 5.0 + 1e-3
    assert np.abs(angles).max() > 4.9  # bounded by the max, and reaching it
    assert abs(np.mean(np.abs(angles) < 2.5) - 0.5) < 0.05  # uniform in |theta|
    assert abs(angles.std() - 5.0 / math.sqrt(3)) < 0.15
    assert abs(angles.mean()) < 0.3
    freq = {k: sum(f == k for f in flips) / n for k in (0, 1, None)}
    assert abs(freq[0] - 0.25) < 0.04 and abs(freq[1] - 0.25) < 0.04
    assert abs(freq[None] - 0.5) < 0.045


def test_batch_chain_reads_the_config():
    """A config of its own: no flip and a 30 degree bound reach the transforms."""
    batch = [np.random.default_rng(1).uniform(-1, 1, (40, 3)).astype(np.float32)]
    cfg = AugmentationConfig(rotate_max_deg=30.0, flip_p=(0.0, 0.0, 0.0))
    maps = [batch_map(batch[0], augment_batch(batch, cfg, np.random.default_rng(s))[0])
            for s in range(300)]
    assert all(m[1] is None for m in maps)
    assert 25.0 < max(abs(m[0]) for m in maps) <= 30.0 + 1e-3


# ----------------------------------------------------------------------------- per cloud

def grid(n_side=45):
    """Distinct points at least 0.1 from the origin: an XY grid over [-1, 1]^2, 0.1 <= |z| <= 1."""
    g = np.linspace(-0.99, 0.99, n_side)
    xx, yy = np.meshgrid(g, g, indexing="ij")
    rng = np.random.default_rng(2)
    z = rng.uniform(0.1, 1.0, xx.size) * rng.choice([-1.0, 1.0], xx.size)
    return np.stack([xx.ravel(), yy.ravel(), z], 1).astype(np.float32)


def decompose(p: np.ndarray, out: np.ndarray):
    """The released per-cloud chain's parts in its output: (offset, jitter of the kept rows,
    number of removed rows, number of erased rows). Removed rows (zeroed before the translation)
    all equal the offset, erased rows (zeroed after it) are exactly 0; every point of ``p`` is
    at least 0.1 from the origin, so a row within 0.05 of the offset is a removed one."""
    erased = np.all(out == 0, axis=1)
    d = out.astype(np.float64) - p
    offset = np.median(d[~erased], axis=0)
    removed = np.all(np.abs(out - offset) < 0.05, axis=1) & ~erased
    if removed.any():
        assert np.all(out[removed] == out[removed][0])  # zeroed, then translated with the rest
        offset = out[removed][0].astype(np.float64)
    kept = ~erased & ~removed
    return offset, d[kept] - offset, int(removed.sum()), int(erased.sum())


def test_default_cloud_chain_statistics():
    """augment_cloud with the default config over 400 clouds of 2025 points: jitter bounded by
    0.002 with the clamped normal's spread, removed fraction in [0, 0.1] with mean 0.05, one
    N(0, 0.01) offset per cloud, a block erased in 40 % of the clouds, in that order (removed
    points are translated, erased ones are not)."""
    p = grid()
    n_pts = len(p)
    cfg = AugmentationConfig()
    offsets, jit, removed, erased = [], [], [], []
    for s in range(400):
        out = augment_cloud(p, cfg, np.random.default_rng(s))
        assert out.shape == p.shape and out.dtype == np.float32
        off, j, r, e = decompose(p, out)
        offsets.append(off)
        if r:  # the offset is exact (the removed rows'), so is the jitter
            jit.append(j)
        if e == 0:  # else some removed rows may have been erased as well
            removed.append(r / n_pts)
        erased.append(e / n_pts)
    jit = np.concatenate(jit)
    assert np.abs(jit).max() <= 0.002 + 1e-6
    assert np.mean(np.abs(jit) > 0.002 - 1e-6) == pytest.approx(0.0455, abs=0.006)
    assert jit.std() == pytest.approx(0.9594e-3, rel=0.03)
    removed = np.array(removed)
    assert removed.max() <= 0.1 and removed.max() > 0.09 and removed.min() < 0.01
    assert removed.mean() == pytest.approx(0.05, abs=0.007)
    offsets = np.array(offsets)
    np.testing.assert_allclose(offsets.std(axis=0), 0.01, rtol=0.12)
    assert np.abs(offsets).max() > 0.02  # a normal's tail, not a bound of 0.01
    erased = np.array(erased)
    assert np.mean(erased > 0) == pytest.approx(0.4, abs=0.1)
    hit = erased[erased > 0]
    # at most 33 % of the extent (grid edges: 5 %), plus removed rows inside the rectangle
    assert hit.max() <= 0.33 * 1.05 + 0.1 and hit.max() > 0.2 and hit.min() < 0.05


# ----------------------------------------------------------------------------- the recipe's ranges

REFUSED = [
    ({"erase_scale": (0.0, 0.1)}, "erase_scale"), ({"erase_scale": (-0.1, 0.1)}, "erase_scale"),
    ({"erase_ratio": (0.0, 1.0)}, "erase_ratio"), ({"erase_ratio": (2.0, 1.0)}, "erase_ratio"),
    ({"erase_scale": 0.1}, "erase_scale"), ({"flip_p": (0.5, 0.5)}, "flip_p"),
    ({"flip_p": (0.5, 0.5, 0.01)}, "flip_p"), ({"flip_p": (-0.1, 0.1, 0.0)}, "flip_p"),
    ({"flip_p": 0.25}, "flip_p"), ({"enabled": 1}, "enabled"),
    ({"jitter_sigma": -1e-9}, "jitter_sigma"), ({"translate_sigma": -1.0}, "translate_sigma"),
    ({"rotate_max_deg": -5.0}, "rotate_max_deg"), ({"jitter_clip": -0.002}, "jitter_clip"),
    ({"remove_min": 0.2, "remove_max": 0.1}, "remove_min/remove_max"),
    ({"remove_min": -0.1}, "remove_min/remove_max"), ({"erase_p": 1.0 + 1e-9}, "erase_p"),
    ({"erase_p": -1e-9}, "erase_p"), ({"erase_p": float("nan")}, "erase_p"),
    ({"erase_p": True}, "erase_p"), ({"erase_p": "0.4"}, "erase_p"),
    ({"removal": "keep"}, "removal"),
]
# the edges of every range are accepted
ACCEPTED = [{"jitter_sigma": 0.0, "translate_sigma": 0.0, "rotate_max_deg": 0.0,
             "jitter_clip": 0.0},
            {"jitter_clip": None}, {"remove_min": 0.0, "remove_max": 1.0},
            {"remove_min": 0.1, "remove_max": 0.1}, {"erase_p": 0.0}, {"erase_p": 1.0},
            {"erase_scale": (0.1, 0.1), "erase_ratio": (1.0, 1.0)},
            {"flip_p": (0.5, 0.5, 0.0)}, {"flip_p": [0.0, 0.0, 1.0]}, {"enabled": False},
            {"erase_p": np.float32(0.5), "rotate_max_deg": 3}, {"removal": "drop"}]


@pytest.mark.parametrize("kwargs,name", REFUSED)
def test_config_refuses_values_outside_the_recipe_ranges(kwargs, name):
    with pytest.raises(ValueError, match=f"^{name}:"):
        AugmentationConfig(**kwargs)


@pytest.mark.parametrize("kwargs", ACCEPTED)
def test_config_accepts_the_edges_of_the_ranges(kwargs):
    cfg = AugmentationConfig(**kwargs)
    for k, v in kwargs.items():
        assert getattr(cfg, k) == (tuple(v) if isinstance(v, list) else v)


def test_transforms_take_integer_clouds_and_refuse_others():
    rng = np.random.default_rng(0)
    ints = np.arange(12).reshape(4, 3)
    assert aug.translate(ints, rng, 0.0).dtype == np.float32
    np.testing.assert_array_equal(aug.translate(ints, rng, 0.0), ints)
    with pytest.raises(ValueError, match="points: expected real coordinates"):
        aug.jitter(np.ones((4, 3), bool), rng)
    with pytest.raises(ValueError, match="points: expected a numpy array"):
        aug.jitter([[0.0, 0.0, 0.0]], rng)
    with pytest.raises(ValueError, match=r"points: expected shape \[N, 3\]"):
        aug.jitter(np.zeros(3, np.float32), rng)
    for bad in (np.zeros((2, 4, 3), np.float32), iter([np.zeros((4, 3), np.float32)]), 3):
        with pytest.raises(ValueError, match="clouds: expected a list"):
            augment_batch(bad, AugmentationConfig(), rng)
    for bad in (-1, True, 1.5):
        with pytest.raises(ValueError, match="make_rng: argument 1"):
            aug.make_rng(0, bad)
    assert aug.make_rng(0, 0).random() == aug.make_rng(0, 0).random()


def test_erase_rectangle_corner_uniform_over_the_free_span():
    """x0 = min_x + U(0, 1) (span_x - w), y0 likewise (as released): the corner's relative
    position over the span left free is U(0, 1) along both axes."""
    p = grid() * np.float32([0.5, 1.0, 1.0]) + np.float32([2.0, 0.0, 0.0])  # x 1.5-2.5, y +-1
    lo, span = p[:, :2].min(0).astype(np.float64), np.ptp(p[:, :2], 0).astype(np.float64)
    rel = []
    for s in range(400):
        x0, y0, w, h = aug.erase_rectangle(p, np.random.default_rng(s))
        if w < span[0] and h < span[1]:
            rel.append([(x0 - lo[0]) / (span[0] - w), (y0 - lo[1]) / (span[1] - h)])
    rel = np.array(rel)
    assert len(rel) > 300
    assert rel.min() >= 0.0 and rel.max() <= 1.0
    np.testing.assert_allclose(rel.mean(0), 0.5, atol=0.05)
    np.testing.assert_allclose(np.mean(rel < 0.25, 0), 0.25, atol=0.06)


def test_erase_functions_refuse_a_scale_or_ratio_from_zero():
    rng = np.random.default_rng(0)
    p = grid(5)
    for kw in ({}, {"p": 1.0}):  # erase_block checks them when it draws a rectangle
        fn = aug.erase_block if kw else aug.erase_rectangle
        with pytest.raises(ValueError, match="^scale:"):
            fn(p, rng, scale=(0.0, 0.1), **kw)
        with pytest.raises(ValueError, match="^ratio:"):
            fn(p, rng, ratio=(0.0, 1.0), **kw)


def test_drop_mode_keeps_the_lowest_indexed_point_of_a_whole_cloud_erase():
    """A rectangle over the whole cloud in "drop" mode keeps row 0 (never an empty cloud)."""
    p = np.array([[0.5, 0.5, 0.1], [0.4, 0.6, 0.2], [0.6, 0.4, 0.3], [0.45, 0.55, 0.4]],
                 np.float32)
    for s in range(20):  # a huge scale: every rectangle covers every point
        out = aug.erase_block(p, np.random.default_rng(s), 1.0, (50.0, 50.0), (1.0, 1.0),
                              mode="drop")
        np.testing.assert_array_equal(out, p[:1])
