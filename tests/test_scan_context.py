"""Scan Context baseline: the model matches a numpy reference, the column-shift distance matches a
brute-force loop, rotated copies are found at the right shift, the re-rank hook is used."""
import numpy as np
import pytest
import torch

from minkunext import embed_clouds
from minkunext.data.toy import street_batch
from minkunext.models import create_model
from minkunext.models.scan_context import (column_shift_distance, ring_key, scan_context_matrix,
                                           scan_context_search, split_descriptor)
from minkunext.sparse import collate


def rotate_z(points, degrees):
    a = np.deg2rad(degrees)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    return points @ rot.T


def brute_distance(q, c):
    """Loop over shifts and columns: 1 - mean cosine of the columns occupied in both."""
    rings, sectors = q.shape
    best, best_shift = np.inf, -1
    for s in range(sectors):
        sims = []
        for j in range(sectors):
            a, b = q[:, (j + s) % sectors], c[:, j]
            if np.linalg.norm(a) > 0 and np.linalg.norm(b) > 0:
                sims.append(a @ b / np.linalg.norm(a) / np.linalg.norm(b))
        d = 1.0 - np.mean(sims) if sims else 1.0
        if d < best - 1e-12:
            best, best_shift = d, s
    return best, best_shift


def test_model_matches_numpy_reference_on_cell_centres():
    clouds = street_batch(3, 1024, seed=2)
    model = create_model("scan_context", rings=8, sectors=12)
    out = embed_clouds(model, clouds, quantization_size=0.01)
    assert out.shape == (3, 8 + 8 * 12) and model.descriptor_dim == 8 + 8 * 12
    x = collate(clouds, 0.01)
    for b in range(3):
        cells = x.coords[x.coords[:, 0] == b, 1:].double().numpy()
        ref = scan_context_matrix((cells + 0.5) * 0.01, 8, 12)
        key, mat = split_descriptor(out[b:b + 1], 8, 12)
        np.testing.assert_allclose(mat[0], ref, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(key[0], ring_key(ref), atol=1e-6)
        assert (ref > 0).sum() > 20  # the reference is not trivially empty


def test_column_shift_distance_matches_brute_force(rng):
    q = rng.random((5, 9)) * (rng.random((1, 9)) > 0.3)  # some empty columns
    c = rng.random((6, 5, 9)) * (rng.random((6, 1, 9)) > 0.3)
    c[0] = 0.0  # a candidate with no occupied column: distance 1
    dist, shift = column_shift_distance(q, c)
    for i in range(len(c)):
        d, s = brute_distance(q, c[i])
        assert dist[i] == pytest.approx(d, abs=1e-9)
        if i > 0:
            assert shift[i] == s
    assert dist[0] == 1.0


@pytest.mark.parametrize("sectors_turned", [0, 7, 31])
def test_rotated_copy_matches_itself_at_the_right_shift(sectors_turned):
    cloud = street_batch(1, 4096, seed=5)[0]
    sectors = 60
    rotated = rotate_z(cloud, sectors_turned * 360.0 / sectors + 0.5)  # off the bin edges
    m, mr = scan_context_matrix(cloud), scan_context_matrix(rotated)
    others = np.stack([scan_context_matrix(c) for c in street_batch(4, 4096, seed=6)])
    dist, shift = column_shift_distance(mr, np.concatenate([m[None], others]))
    assert shift[0] == sectors_turned
    assert dist[0] < 0.05 and dist[0] < dist[1:].min() - 0.05
    np.testing.assert_allclose(ring_key(m), ring_key(mr), atol=0.02)


def test_search_re_ranks_ring_key_candidates(rng):
    rings, sectors = 6, 10
    mats = rng.random((30, rings, sectors)) * (rng.random((30, 1, sectors)) > 0.4)
    desc = np.concatenate([ring_key(mats), mats.reshape(30, -1)], 1)
    queries = desc[[3, 17]] + rng.normal(0, 0.01, (2, desc.shape[1])).clip(0) * (desc[[3, 17]] > 0)
    idx, dist, _ = scan_context_search(desc, queries, 5, rings, sectors, num_candidates=30,
                                       return_details=True)
    for i, q in enumerate(queries):  # every row a candidate: exact ranking by brute force
        ref = [brute_distance(q[rings:].reshape(rings, sectors), m)[0] for m in mats]
        np.testing.assert_array_equal(idx[i], np.argsort(ref, kind="stable")[:5])
        np.testing.assert_allclose(dist[i], np.sort(ref)[:5], atol=1e-6)
    few = scan_context_search(desc, queries, 3, rings, sectors, num_candidates=4)
    key_d = ((queries[:, None, :rings] - desc[None, :, :rings]) ** 2).sum(-1)
    for i in range(2):  # with 4 candidates, results come from the ring key's 4 nearest
        assert set(few[i]) <= set(np.argsort(key_d[i])[:4])


def test_recall_hook_finds_rotated_copies():
    clouds = street_batch(8, 2048, seed=3)
    model = create_model("scan_context")
    db = embed_clouds(model, clouds)
    q = embed_clouds(model, [rotate_z(c, 100.0 + 40 * i) for i, c in enumerate(clouds)])
    np.testing.assert_array_equal(model.retrieval_search(db, q, 1)[:, 0], np.arange(8))
    plain = np.argmin(((q[:, None] - db[None]) ** 2).sum(-1), 1)  # L2 on the flat descriptor
    assert (plain != np.arange(8)).any()  # ... is not rotation invariant: the hook matters


def test_bad_input():
    with pytest.raises(ValueError, match="Scan Context"):
        split_descriptor(np.zeros((2, 7)), 2, 3)
    with pytest.raises(ValueError, match="rings"):
        create_model("scan_context", rings=0)
    with pytest.raises(ValueError, match="non-empty"):
        scan_context_matrix(np.zeros((0, 3)))
    assert not any(p.requires_grad for p in create_model("scan_context").parameters())
    assert torch.is_tensor(create_model("scan_context").anchor)


def test_evaluate_area_uses_the_re_rank_hook(tmp_path):
    """Two runs of the same 8 places, the second turned by 100+ degrees: the hook finds them all;
    L2 on the flat descriptor (no hook) does not."""
    from minkunext.data.pnv.areas import Area
    from minkunext.data.pnv.layout import Locations, write_locations, write_submap
    from minkunext.evaluation.benchmark import evaluate_area
    clouds = street_batch(8, 1024, seed=11)
    area = Area(name="t", folder="t", test_runs=None, test_dir="sub", test_csv="loc.csv",
                all_queries=True, points_per_submap=1024)
    for r, run in enumerate(("run_a", "run_b")):
        stamps = [str(i) for i in range(8)]
        for i, c in enumerate(clouds):
            write_submap(tmp_path / "t" / run / "sub" / f"{i}.bin",
                         rotate_z(c, 100.0 + 30 * i) if r else c)
        write_locations(tmp_path / "t" / run / "loc.csv",
                        Locations(stamps, np.arange(8) * 100.0, np.zeros(8)))
    model = create_model("scan_context")
    assert evaluate_area(model, tmp_path, area, progress=False)["ar@1"] == 100.0
    model.retrieval_search = None  # what evaluate_area would do without the hook
    assert evaluate_area(model, tmp_path, area, progress=False)["ar@1"] < 100.0
