"""Bad input at the pickle / array-resource boundary: untrusted pickles may not allocate more
than a bound proportional to their size nor hand numpy inconsistent array states; cell
coordinates near the int64 limits are refused instead of wrapping."""
import pickle

import numpy as np
import pytest
import torch

from minkunext.data.safe_pickle import safe_load


class _Call:
    """Pickles as ``func(*args)`` (how a hostile pickle reaches an admitted constructor)."""

    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


class _State:
    """Pickles as ``_reconstruct(ndarray, (0,), b'b')`` followed by BUILD ``state``."""

    def __init__(self, state):
        self.state = state

    def __reduce__(self):
        from numpy._core.multiarray import _reconstruct
        return _reconstruct, (np.ndarray, (0,), b"b"), self.state


def _reconstruct():
    from numpy._core.multiarray import _reconstruct as r
    return r


BIG = 10 ** 7  # 80 MB of float64: over the 32 MiB floor of a tiny file
HOSTILE = {
    "ndarray_call_f8": lambda: _Call(np.ndarray, (BIG,), np.dtype("f8")),
    "ndarray_call_object": lambda: _Call(np.ndarray, (BIG,), np.dtype("O")),
    "ndarray_call_2d": lambda: _Call(np.ndarray, (4000, 4000), np.dtype("f8")),
    "reconstruct_big_shape": lambda: _Call(_reconstruct(), np.ndarray, (BIG,), np.dtype("f8")),
    "reconstruct_subarray_dtype": lambda: _Call(_reconstruct(), np.ndarray, (1000,),
                                                np.dtype(("f8", (100, 100)))),
    "many_small_arrays": lambda: _many_small(),
    "object_state_short_list": lambda: _State((1, (100,), np.dtype("O"), False, [1, 2])),
    "object_state_long_list": lambda: _State((1, (2,), np.dtype("O"), False, list(range(9)))),
}
MESSAGES = {
    "object_state_short_list": "an object array of 100 elements needs a list of 100 items",
    "object_state_long_list": "an object array of 2 elements needs a list of 2 items",
}


def _many_small(n=200):
    """200 x 1 MiB arrays from one memoised argument tuple: a pickle of a few kB."""
    args = ((1 << 17,), np.dtype("f8"))
    return [_Call(np.ndarray, *args) for _ in range(n)]


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_hostile_array_pickles_are_refused_by_name(tmp_path, case):
    obj = HOSTILE[case]()
    path = tmp_path / f"{case}.pickle"
    path.write_bytes(pickle.dumps(obj, protocol=4))
    assert path.stat().st_size < 20_000
    msg = MESSAGES.get(case, r"over the bound of \d+ bytes for a \d+-byte pickle")
    with pytest.raises(ValueError, match=rf"{case}\.pickle: not a safe pickle .*{msg}"):
        safe_load(path, allow_numpy=True)


def test_plain_arrays_still_load_as_ndarrays(tmp_path):
    data = {"f": np.arange(6.0).reshape(2, 3), "i": np.arange(5, dtype=np.int64),
            "fortran": np.asfortranarray(np.arange(12).reshape(3, 4)),
            "obj": np.array([np.arange(3), [1, 2]], dtype=object), "list": [np.ones(2)] * 2}
    path = tmp_path / "ok.pickle"
    path.write_bytes(pickle.dumps(data, protocol=4))
    got = safe_load(path, allow_numpy=True)
    for k in ("f", "i", "fortran"):
        assert type(got[k]) is np.ndarray and np.array_equal(got[k], data[k])
    assert got["fortran"].flags.f_contiguous
    assert type(got["obj"]) is np.ndarray and type(got["obj"][0]) is np.ndarray
    assert got["obj"][1] == [1, 2] and np.array_equal(got["obj"][0], [0, 1, 2])
    assert got["list"][0] is got["list"][1] and type(got["list"][0]) is np.ndarray


def test_a_large_honest_array_fits_its_own_bound(tmp_path):
    a = np.arange(6 << 20, dtype=np.float64)  # 48 MiB: over the floor, within 16 x its file
    path = tmp_path / "big.pickle"
    path.write_bytes(pickle.dumps(a, protocol=4))
    assert np.array_equal(safe_load(path, allow_numpy=True), a)


# ---- cell coordinates near the int64 limits ----------------------------------------------------

@pytest.mark.parametrize("coords", [[[0, 2 ** 63 - 10, 0, 0]], [[0, -2 ** 63 + 10, 0, 0]],
                                    [[0, 5, 2 ** 63 - 1, 0], [0, 5, 2 ** 63 - 30, 0]],
                                    [[0, 0, 0, 2 ** 62]]],
                         ids=["x_near_max", "x_near_min", "y_pair_near_max", "z_2^62"])
def test_sparse_coordinates_near_int64_limits_are_refused(coords):
    from minkunext.sparse import SparseTensor
    c = torch.tensor(coords)
    with pytest.raises(ValueError, match=r"coords: spatial coordinates from .* outside \+-"):
        SparseTensor(c, torch.ones(len(c), 1))


def test_quantize_refuses_points_beyond_int64_cells():
    from minkunext.sparse.quantize import quantize
    with pytest.raises(ValueError, match=r"points: coordinates up to 1e\+20 are beyond 2\^62"):
        quantize(np.array([[1e20, 0, 0], [0, 0, 0.0]]), 0.01)


def test_ordinary_coordinates_still_index():
    from minkunext.sparse import SparseTensor
    t = SparseTensor(torch.tensor([[0, 5, 6, 7], [0, -3, 2, 1], [1, 2 ** 20, 0, 0]]),
                     torch.ones(3, 1))
    assert len(t) == 3 and t.cset.lookup(torch.tensor([[0, -3, 2, 1]])).tolist() == [1]
