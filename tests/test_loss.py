"""Truncated Smooth-AP against a brute-force loop (values) and finite differences (gradients)."""
import math

import numpy as np
import pytest
import torch

from minkunext.training import TruncatedSmoothAP


def brute_force_tsap(emb: np.ndarray, pos: np.ndarray, neg: np.ndarray, tau: float, k: int) -> float:
    """A direct loop over queries, chosen positives and every other batch item."""
    b = len(emb)

    def sim(q, z):
        return -math.sqrt(sum((emb[q, d] - emb[z, d]) ** 2 for d in range(emb.shape[1])))

    def sig(x):
        e = max(-50.0, min(50.0, -x / tau))
        return 1.0 / (1.0 + math.exp(e))

    aps = []
    for q in range(b):
        positives = [z for z in range(b) if pos[q, z]]
        if not positives:
            continue
        chosen = sorted(positives, key=lambda z: -sim(q, z))[:k]
        ratios = []
        for p in chosen:
            r_p = 1.0 + sum(sig(sim(q, z) - sim(q, p)) for z in positives if z != p)
            r_all = r_p + sum(sig(sim(q, z) - sim(q, p)) for z in range(b) if neg[q, z])
            ratios.append(r_p / r_all)
        aps.append(sum(ratios) / len(ratios))
    return 1.0 - sum(aps) / len(aps)


def random_case(b=12, d=5, seed=0, p_pos=0.3, p_neg=0.5):
    rng = np.random.default_rng(seed)
    emb = rng.normal(size=(b, d)) * 0.5
    r = rng.uniform(size=(b, b))
    r = np.minimum(r, r.T)
    pos = r < p_pos
    neg = r > 1 - p_neg
    np.fill_diagonal(pos, False)
    np.fill_diagonal(neg, False)
    pos[0] = False  # a query without positives is skipped
    pos[:, 0] = False
    return emb, pos, neg


# max_elements: one block for the whole batch (default), one query a block, 5 queries a block
BLOCKS = [1 << 22, 1, 5 * 4 * 12]


@pytest.mark.parametrize("max_elements", BLOCKS)
@pytest.mark.parametrize("tau,k,seed", [(0.01, 4, 0), (0.1, 4, 1), (0.5, 2, 2), (0.05, 1, 3)])
def test_value_matches_brute_force(tau, k, seed, max_elements):
    emb, pos, neg = random_case(seed=seed)
    loss, stats = TruncatedSmoothAP(tau, k, max_elements)(
        torch.tensor(emb), torch.tensor(pos), torch.tensor(neg))
    ref = brute_force_tsap(emb, pos, neg, tau, k)
    assert abs(float(loss) - ref) < 1e-10
    assert abs(stats["ap"] - (1 - ref)) < 1e-10
    assert stats["num_queries"] == int((pos.sum(1) > 0).sum())
    assert stats["positives_per_query"] == pytest.approx(pos.sum(1).mean())
    assert stats["negatives_per_query"] == pytest.approx(neg.sum(1).mean())
    dist = np.linalg.norm(emb[:, None] - emb[None], axis=-1)
    assert stats["positive_distance"] == pytest.approx(dist[pos].mean())
    assert stats["negative_distance"] == pytest.approx(dist[neg].mean())


@pytest.mark.parametrize("max_elements", [1 << 22, 1, 3 * 4 * 8])
@pytest.mark.parametrize("tau,seed", [(0.1, 4), (0.5, 5)])
def test_gradient_matches_finite_differences(tau, seed, max_elements):
    emb, pos, neg = random_case(b=8, d=3, seed=seed)
    x = torch.tensor(emb, requires_grad=True)
    loss, _ = TruncatedSmoothAP(tau, 4, max_elements)(x, torch.tensor(pos), torch.tensor(neg))
    loss.backward()
    eps = 1e-6
    fd = np.zeros_like(emb)
    for i in range(emb.shape[0]):
        for j in range(emb.shape[1]):
            e1, e2 = emb.copy(), emb.copy()
            e1[i, j] += eps
            e2[i, j] -= eps
            fd[i, j] = (brute_force_tsap(e1, pos, neg, tau, 4)
                        - brute_force_tsap(e2, pos, neg, tau, 4)) / (2 * eps)
    assert np.abs(fd).max() > 1e-3  # the case has a gradient to compare
    np.testing.assert_allclose(x.grad.numpy(), fd, atol=1e-6, rtol=1e-5)


def test_neutral_items_take_no_part():
    emb, pos, neg = random_case(seed=6)
    loss_fn = TruncatedSmoothAP(0.1, 4)
    pos[:, -1] = pos[-1, :] = False  # the last item is neither positive nor negative of anyone
    neg[:, -1] = neg[-1, :] = False
    l1, _ = loss_fn(torch.tensor(emb), torch.tensor(pos), torch.tensor(neg))
    for shift in (0.0, 0.05, 10.0):  # wherever it moves, it takes no part in any ranking
        emb2 = emb.copy()
        emb2[-1] = emb[1] + shift
        l2, _ = loss_fn(torch.tensor(emb2), torch.tensor(pos), torch.tensor(neg))
        assert float(l1) == pytest.approx(float(l2), abs=1e-12)


def test_perfect_ranking_gives_zero_loss():
    # two tight clusters far apart: every positive ranks above every negative
    emb = np.concatenate([np.zeros((4, 2)) + [0, 0], np.zeros((4, 2)) + [10, 0]])
    emb += np.random.default_rng(0).normal(size=emb.shape) * 0.01
    lab = np.array([0] * 4 + [1] * 4)
    pos = (lab[:, None] == lab[None]) & ~np.eye(8, dtype=bool)
    neg = lab[:, None] != lab[None]
    loss, stats = TruncatedSmoothAP()(torch.tensor(emb), torch.tensor(pos), torch.tensor(neg))
    assert float(loss) < 1e-12 and stats["ap"] == pytest.approx(1.0)


def test_bad_masks_are_refused():
    emb = torch.zeros(4, 3)
    eye = torch.eye(4, dtype=torch.bool)
    none = torch.zeros(4, 4, dtype=torch.bool)
    with pytest.raises(ValueError, match="diagonal"):
        TruncatedSmoothAP()(emb, eye, none)
    with pytest.raises(ValueError, match="boolean"):
        TruncatedSmoothAP()(emb, none.float(), none)
    with pytest.raises(ValueError, match="no query"):
        TruncatedSmoothAP()(emb, none, ~eye)
