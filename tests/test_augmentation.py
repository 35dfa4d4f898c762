"""Training augmentation (released MinkLoc3Dv2 / MinkUNeXt ``aug_mode = 1`` semantics)."""
import math

import numpy as np
import pytest

from minkunext.training.augmentation import (
    AugmentationConfig, augment_batch, augment_cloud, erase_block, erase_rectangle, flip, jitter,
    height_slab, make_rng, remove_random_points, rotate_z, rotation_z, squash_z, translate)


def cloud(n=4096, seed=1):
    """A random cloud in [-1, 1]^3 without zero rows."""
    return np.random.default_rng(seed).uniform(-1, 1, size=(n, 3)).astype(np.float32)


def grid_cloud(step=0.005):
    """A dense XY grid over [0, 1]^2 with distinct random z (erased sets well resolved)."""
    g = np.arange(0.0025, 1.0, step)
    xx, yy = np.meshgrid(g, g, indexing="ij")
    z = np.random.default_rng(3).permutation(np.linspace(-1, 1, xx.size))  # distinct z
    return np.stack([xx.ravel(), yy.ravel(), z], 1).astype(np.float32)


def row_set(a):
    return {tuple(r) for r in np.asarray(a, dtype=np.float32).tolist()}


# ----------------------------------------------------------------------------- jitter

def test_jitter_clipped_gaussian_per_coordinate():
    sigma, clip = 0.001, 0.002
    p = cloud(50_000)
    noise = (jitter(p, np.random.default_rng(0), sigma, clip).astype(np.float64) - p)
    assert np.abs(noise).max() <= clip + 1e-6
    # clamped (not truncated/resampled) normal at 2 sigma: std 0.9594 sigma, 4.55 % at the bound
    phi2 = math.exp(-2.0) / math.sqrt(2 * math.pi)
    tail = 0.5 * math.erfc(2 / math.sqrt(2))
    expected = sigma * math.sqrt((1 - 2 * tail) - 4 * phi2 + 8 * tail)
    assert abs(noise.std() - expected) / expected < 0.02
    assert abs(noise.mean()) < 2e-5
    at_bound = np.mean(np.abs(noise) > clip - 1e-6)
    assert 0.04 < at_bound < 0.051
    # independent per point and per axis, not one offset
    assert abs(np.corrcoef(noise[:, 0], noise[:, 1])[0, 1]) < 0.02
    assert noise[:, 0].std() > 0.9 * expected


def test_jitter_without_clip_is_plain_gaussian():
    p = cloud(50_000)
    noise = jitter(p, np.random.default_rng(0), 0.001, None).astype(np.float64) - p
    assert abs(noise.std() - 0.001) < 2e-5
    assert np.abs(noise).max() > 0.003


# ----------------------------------------------------------------------------- removal

def test_remove_random_points_zero_mode_as_released():
    p = cloud(2000)
    fracs = []
    for s in range(300):
        out = remove_random_points(p, np.random.default_rng(s), 0.0, 0.1, mode="zero")
        assert out.shape == p.shape and out.dtype == np.float32
        zero = np.all(out == 0, axis=1)
        k = int(zero.sum())
        assert 0 <= k <= int(2000 * 0.1)
        np.testing.assert_array_equal(out[~zero], p[~zero])  # others untouched, in place
        fracs.append(k / 2000)
    fracs = np.array(fracs)
    assert abs(fracs.mean() - 0.05) < 0.006 and fracs.max() > 0.09 and fracs.min() < 0.01


def test_remove_random_points_drop_mode_subset_and_order():
    p = cloud(2000)
    for s in range(50):
        out = remove_random_points(p, np.random.default_rng(s), 0.0, 0.1, mode="drop")
        assert 1800 <= len(out) <= 2000
        # a subsequence of the input: kept points are input rows, order kept
        idx = [int(np.flatnonzero(np.all(p == r, axis=1))[0]) for r in out[:50]]
        assert idx == sorted(idx)
        assert row_set(out) <= row_set(p)


def test_removal_never_leaves_an_empty_cloud():
    one = np.array([[0.1, 0.2, 0.3]], dtype=np.float32)
    out = remove_random_points(one, np.random.default_rng(0), 1.0, 1.0, mode="drop")
    np.testing.assert_array_equal(out, one)
    p = cloud(10)
    assert len(remove_random_points(p, np.random.default_rng(0), 1.0, 1.0, mode="drop")) == 1
    # a block covering everything still keeps one point
    tight = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.5, 0.5, 1.0]], dtype=np.float32)
    kept = []
    for s in range(200):
        kept.append(len(erase_block(tight, np.random.default_rng(s), 1.0, (1.0, 1.0), (1.0, 1.0),
                                    mode="drop")))
    assert min(kept) >= 1


# ----------------------------------------------------------------------------- translation

def test_translate_one_vector_per_cloud_with_sigma_per_axis():
    p = cloud(500)
    offsets = []
    for s in range(3000):
        out = translate(p, np.random.default_rng(s), 0.01).astype(np.float64)
        d = out - p
        assert np.abs(d - d[0]).max() < 1e-6  # common to every point
        offsets.append(d[0])
    offsets = np.array(offsets)
    np.testing.assert_allclose(offsets.std(axis=0), 0.01, rtol=0.06)
    assert np.abs(offsets.mean(axis=0)).max() < 0.001
    assert abs(np.corrcoef(offsets[:, 0], offsets[:, 1])[0, 1]) < 0.08
    assert np.abs(offsets).max() > 0.025  # Gaussian, not a bound of 0.01


# ----------------------------------------------------------------------------- block erase

def _check_erased(p, removed, kept, scale=(0.02, 0.33)):
    """Removed = the points inside one axis-aligned XY rectangle; its area within scale."""
    lo, hi = removed[:, :2].min(0), removed[:, :2].max(0)
    inside = np.all((kept[:, :2] >= lo) & (kept[:, :2] <= hi), axis=1)
    assert not inside.any()  # no kept point in the rectangle spanned by the removed ones
    extent = np.prod(p[:, :2].max(0) - p[:, :2].min(0))
    frac = np.prod(hi - lo) / extent
    assert 0.7 * scale[0] <= frac <= scale[1] + 1e-6
    assert removed[:, 2].min() < -0.8 and removed[:, 2].max() > 0.8  # any z
    return frac


def test_erase_block_removes_an_xy_rectangle_zero_mode():
    p = grid_cloud()
    hits, fracs = 0, []
    for s in range(250):
        out = erase_block(p, np.random.default_rng(s), 0.4, mode="zero")
        assert out.shape == p.shape
        zero = np.all(out == 0, axis=1)
        np.testing.assert_array_equal(out[~zero], p[~zero])
        if zero.any():
            hits += 1
            fracs.append(_check_erased(p, p[zero], p[~zero]))
    assert 0.3 < hits / 250 < 0.5  # p = 0.4
    assert max(fracs) > 0.2 and min(fracs) < 0.06


def test_erase_block_drop_mode_and_rectangle():
    p = grid_cloud()
    assert len(np.unique(p[:, 2])) == len(p)  # z identifies a grid point
    for s in range(40):
        out = erase_block(p, np.random.default_rng(s), 1.0, mode="drop")
        kept = np.isin(p[:, 2], out[:, 2])
        np.testing.assert_array_equal(out, p[kept])  # a subset of the input, order kept
        assert (~kept).any()
        _check_erased(p, p[~kept], out)
    for s in range(200):
        x0, y0, w, h = erase_rectangle(p, np.random.default_rng(s))
        extent = np.prod(p[:, :2].max(0) - p[:, :2].min(0))
        assert 0.02 - 1e-9 <= w * h / extent <= 0.33 + 1e-9
        assert 0.3 - 1e-9 <= h / w <= 3.3 + 1e-9


# ----------------------------------------------------------------------------- batch transforms

def _angle(a, b):
    """Angle about z mapping each cloud a to b, in degrees (row-vector convention)."""
    ang = np.degrees(np.arctan2(b[:, 1], b[:, 0]) - np.arctan2(a[:, 1], a[:, 0]))
    return (ang + 180) % 360 - 180


def test_rotate_z_one_angle_per_batch_norms_and_z_kept():
    batch = [cloud(300, seed=i) for i in range(4)]
    angles = []
    for s in range(400):
        out = rotate_z(batch, np.random.default_rng(s), 5.0)
        per = []
        for a, b in zip(batch, out):
            np.testing.assert_allclose(np.linalg.norm(b, axis=1), np.linalg.norm(a, axis=1),
                                       rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(b[:, 2], a[:, 2], atol=1e-7)
            per.append(np.median(_angle(a, b)))
        assert max(per) - min(per) < 1e-3  # the same rotation for the whole batch
        angles.append(per[0])
    angles = np.array(angles)
    assert np.abs(angles).max() <= 5.0 + 1e-3
    assert angles.max() > 4.5 and angles.min() < -4.5 and abs(angles.mean()) < 0.5
    np.testing.assert_allclose(rotation_z(0.3) @ rotation_z(0.3).T, np.eye(3), atol=1e-6)


def test_flip_frequencies_one_draw_per_batch():
    batch = [cloud(50, seed=i) for i in range(3)]
    counts = {"x": 0, "y": 0, "none": 0}
    n = 4000
    for s in range(n):
        out = flip(batch, np.random.default_rng(s), (0.25, 0.25, 0.0))
        kinds = set()
        for a, b in zip(batch, out):
            np.testing.assert_array_equal(b[:, 2], a[:, 2])  # z never flipped
            fx = np.array_equal(b[:, 0], -a[:, 0])
            fy = np.array_equal(b[:, 1], -a[:, 1])
            assert not (fx and fy)
            if not fx:
                np.testing.assert_array_equal(b[:, 0], a[:, 0])
            if not fy:
                np.testing.assert_array_equal(b[:, 1], a[:, 1])
            kinds.add("x" if fx else "y" if fy else "none")
        assert len(kinds) == 1  # the same flip for the whole batch
        counts[kinds.pop()] += 1
    assert abs(counts["x"] / n - 0.25) < 0.025
    assert abs(counts["y"] / n - 0.25) < 0.025
    assert abs(counts["none"] / n - 0.5) < 0.03


# ----------------------------------------------------------------------------- whole chain

def full_chain(batch, cfg, seed):
    """Per cloud with its own stream, then the batch transforms (as the trainer does)."""
    clouds = [augment_cloud(c, cfg, make_rng(seed, 0, i)) for i, c in enumerate(batch)]
    return augment_batch(clouds, cfg, make_rng(seed, 1))


def test_augmentation_deterministic_for_a_seed():
    cfg = AugmentationConfig()
    batch = [cloud(1000, seed=i) for i in range(6)]
    a, b, c = full_chain(batch, cfg, 7), full_chain(batch, cfg, 7), full_chain(batch, cfg, 8)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert all(not np.array_equal(x, y) for x, y in zip(a, c))
    # resuming from a saved generator state continues the same stream
    rng = np.random.default_rng(3)
    augment_cloud(batch[0], cfg, rng)
    augment_batch(batch, cfg, rng)
    state = rng.bit_generator.state
    first = [augment_cloud(batch[1], cfg, rng)] + augment_batch(batch, cfg, rng)
    rng2 = np.random.default_rng()
    rng2.bit_generator.state = state
    again = [augment_cloud(batch[1], cfg, rng2)] + augment_batch(batch, cfg, rng2)
    assert all(np.array_equal(x, y) for x, y in zip(first, again))
    # inputs are never modified
    assert all(np.array_equal(x, cloud(1000, seed=i)) for i, x in enumerate(batch))


def test_augment_batch_is_only_the_batch_transforms():
    batch = [cloud(200, seed=i) for i in range(3)]
    angles, dets = [], []
    for s in range(40):
        out = augment_batch(batch, AugmentationConfig(), np.random.default_rng(s))
        for a, b in zip(batch, out):  # b = a @ M, M a rotation about z, maybe a flip: no jitter
            assert b.shape == a.shape
            m = np.linalg.lstsq(a.astype(np.float64), b.astype(np.float64), rcond=None)[0]
            np.testing.assert_allclose(a @ m, b, atol=1e-5)
            np.testing.assert_allclose(m.T @ m, np.eye(3), atol=1e-5)
            np.testing.assert_allclose(m[2], [0, 0, 1], atol=1e-6)
        dets.append(np.linalg.det(m))
        angles.append(np.degrees(np.arccos(np.clip(abs(m[0, 0]), -1, 1))))  # |angle| for any flip
    assert max(angles) > 2.0 and max(angles) <= 5.0 + 1e-3  # a rotation within +-5 degrees
    assert 0.2 < np.mean(np.array(dets) < 0) < 0.8  # a flip in about half of the batches


def test_augment_cloud_changes_and_keeps_shape_in_zero_mode():
    p = cloud()
    out = augment_cloud(p, AugmentationConfig(), np.random.default_rng(0))
    assert out.shape == p.shape and out.dtype == np.float32 and not np.array_equal(out, p)
    drop = augment_cloud(p, AugmentationConfig(removal="drop"), np.random.default_rng(0))
    assert 1 <= len(drop) <= len(p)


def test_disabled_is_identity_and_draws_nothing():
    cfg = AugmentationConfig(enabled=False)
    batch = [cloud(100, seed=i) for i in range(3)]
    rng = np.random.default_rng(0)
    before = rng.bit_generator.state
    out = augment_batch(batch, cfg, rng)
    assert all(np.array_equal(x, y) for x, y in zip(out, batch))
    np.testing.assert_array_equal(augment_cloud(batch[0], cfg, rng), batch[0])
    assert rng.bit_generator.state == before


# ----------------------------------------------------------------------------- sensor imitation

def test_height_slab_keeps_exactly_the_band_above_the_lowest_point():
    p = cloud(4096)
    rng, twin = np.random.default_rng(5), np.random.default_rng(5)
    out = height_slab(p, rng, 1.0, (0.1, 0.3))
    twin.random()
    h = twin.uniform(0.1, 0.3)
    want = p[p[:, 2] <= p[:, 2].min() + h]
    np.testing.assert_array_equal(out, want)  # the band, in order, nothing else
    assert 0.04 * len(p) < len(out) < 0.16 * len(p)  # a band of 0.1-0.3 of a height span of 2
    # probability 0: the cloud unchanged; the lowest point is always kept
    np.testing.assert_array_equal(height_slab(p, rng, 0.0), p)
    assert len(height_slab(p, rng, 1.0, (1e-9, 1e-9))) >= 1


def test_squash_z_scales_heights_about_the_lowest_point():
    p = cloud(500)
    rng, twin = np.random.default_rng(2), np.random.default_rng(2)
    out = squash_z(p, rng, 1.0, (0.1, 0.2))
    twin.random()
    s = twin.uniform(0.1, 0.2)
    np.testing.assert_array_equal(out[:, :2], p[:, :2])
    z0 = p[:, 2].min()
    np.testing.assert_allclose(out[:, 2], z0 + (p[:, 2] - z0) * s, rtol=0, atol=1e-6)
    assert out[:, 2].std() == pytest.approx(p[:, 2].std() * s, rel=1e-4)
    np.testing.assert_array_equal(squash_z(p, rng, 0.0), p)


def test_sensor_imitation_runs_without_the_released_chain_and_off_draws_nothing():
    p = cloud(2000)
    cfg = AugmentationConfig(enabled=False, slab_p=1.0, slab_height=(0.2, 0.2))
    out = augment_cloud(p, cfg, np.random.default_rng(0))
    np.testing.assert_array_equal(out, p[p[:, 2] <= p[:, 2].min() + 0.2])
    cfg = AugmentationConfig(enabled=False, squash_p=1.0, squash_scale=(0.5, 0.5))
    assert augment_cloud(p, cfg, np.random.default_rng(0))[:, 2].std() == pytest.approx(
        0.5 * p[:, 2].std(), rel=1e-4)
    # off (the default): the released chain draws exactly what it drew before these steps existed
    released = AugmentationConfig()
    a = augment_cloud(p, released, np.random.default_rng(7))
    rng = np.random.default_rng(7)
    b = jitter(p, rng)
    b = remove_random_points(b, rng)
    b = translate(b, rng)
    b = erase_block(b, rng)
    np.testing.assert_array_equal(a, b)
    # and the training data takes it with the released chain off (the demo recipe's setting)
    from minkunext.training.data import prepare_clouds
    cfg = AugmentationConfig(enabled=False, slab_p=1.0, slab_height=(0.2, 0.2))
    assert cfg.active and not AugmentationConfig(enabled=False).active
    got = prepare_clouds([p, p], [0, 1], [0, 1], cfg, seed=0, epoch=0, batch_no=0)
    for c in got:
        np.testing.assert_array_equal(c, p[p[:, 2] <= p[:, 2].min() + 0.2])
    with pytest.raises(ValueError, match="slab_p"):
        AugmentationConfig(slab_p=1.5)
    with pytest.raises(ValueError, match="squash_scale"):
        AugmentationConfig(squash_scale=(0.3, 0.1))


# ----------------------------------------------------------------------------- bad input

def test_bad_inputs_name_the_argument():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match=r"points: expected shape \[N, 3\]"):
        jitter(np.zeros((5, 4), np.float32), rng)
    with pytest.raises(ValueError, match="points: contains NaN"):
        translate(np.array([[0, np.nan, 0]], np.float32), rng)
    with pytest.raises(ValueError, match="points: the cloud is empty"):
        augment_cloud(np.zeros((0, 3), np.float32), AugmentationConfig(), rng)
    with pytest.raises(ValueError, match=r"clouds\[1\]: contains NaN or Inf"):
        augment_batch([cloud(5), np.full((3, 3), np.inf, np.float32)], AugmentationConfig(), rng)
    with pytest.raises(TypeError, match="rng"):
        jitter(cloud(5), 0)
    with pytest.raises(ValueError, match="mode"):
        erase_block(cloud(5), rng, mode="delete")
    with pytest.raises(ValueError, match="flip_p"):
        AugmentationConfig(flip_p=(0.6, 0.6, 0.0))
    with pytest.raises(ValueError, match="erase_scale"):
        AugmentationConfig(erase_scale=(0.5, 0.1))
    with pytest.raises(ValueError, match="remove_min/remove_max"):
        AugmentationConfig(remove_max=1.5)
    with pytest.raises(ValueError, match="jitter_sigma"):
        AugmentationConfig(jitter_sigma=-1)
    with pytest.raises(ValueError, match="removal"):
        AugmentationConfig(removal="delete")
    assert AugmentationConfig(erase_ratio=[0.5, 2.0]).erase_ratio == (0.5, 2.0)
