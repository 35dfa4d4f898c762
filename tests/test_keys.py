"""The one key-packing helper (quantisation, coordinate sets, preprocessing) and its guard."""
import numpy as np
import pytest
import torch

from minkunext.keys import KEY_LIMIT, cell_keys, keys_fit, pack_keys
from minkunext.sparse.quantize import quantize


def test_pack_keys_is_row_major_and_injective(rng):
    span = (3, 5, 7)
    grid = np.stack(np.meshgrid(*[np.arange(s) for s in span], indexing="ij"), -1).reshape(-1, 3)
    keys = pack_keys([grid[:, 0], grid[:, 1], grid[:, 2]], span)
    assert np.array_equal(keys, np.arange(3 * 5 * 7))  # row-major order, no gaps, no repeats
    t = torch.as_tensor(grid)
    assert torch.equal(pack_keys([t[:, 0], t[:, 1], t[:, 2]], span), torch.arange(105))


def test_overflow_guard():
    assert keys_fit([2 ** 20] * 3) and not keys_fit([2 ** 21] * 3)
    assert not keys_fit([0, 5]) and keys_fit([KEY_LIMIT - 1]) and not keys_fit([KEY_LIMIT])
    with pytest.raises(ValueError, match="span of 2097152 x 2097152 x 2097152 cells is too large"):
        pack_keys([np.zeros(1, np.int64)] * 3, [2 ** 21] * 3)


def test_cell_keys_never_collide_for_huge_spans():
    # the former preprocessing packer wrapped here: (2^24, 0) and (0, 2^24) got the same key
    ij = np.array([[0, 0], [2 ** 24, 0], [0, 2 ** 24], [0, 2 ** 40], [2 ** 24, 0], [-5, 3]])
    keys = cell_keys(ij)
    assert len(np.unique(keys)) == 5 and keys[1] == keys[4]
    small = np.array([[2, -1], [0, 0], [2, -1]])
    assert cell_keys(small).tolist() == [4, 1, 4]  # shifted by (0, -1), span (3, 2): 2 * 2 + 0
    assert cell_keys(np.zeros((0, 3), np.int64)).shape == (0,)


def test_quantize_across_a_huge_extent():
    # cells span more than 2^62 in total: unique rows instead of packed keys, same result
    p = torch.tensor([[0.0, 0.0, 0.0], [1e12, 0.0, 0.0], [0.0, 1e12, 5.0], [1e12, 0.0, 0.0]])
    cells, first = quantize(p, 0.01)
    assert first.tolist() == [0, 1, 2] and cells.shape == (3, 3)
