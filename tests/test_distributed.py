"""Two gloo processes give the loss and parameter update of one process on the same global batch."""
import os

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from minkunext.data.toy import street_batch
from minkunext.models import create_model
from minkunext.sparse import collate
from minkunext.training import TruncatedSmoothAP, multistaged_step
from minkunext.training.distributed import DistContext

TINY = dict(planes=(4, 4, 8, 8, 8, 8, 4, 4), init_dim=4, descriptor_dim=8)
BATCH, SPLIT = 8, 2


def _masks(n):
    lab = np.arange(n) // 2
    pos = torch.tensor((lab[:, None] == lab[None]) & ~np.eye(n, dtype=bool))
    neg = torch.tensor(np.abs(lab[:, None] - lab[None]) > 1)
    return pos, neg


def _step(clouds, rank=0, world=1, ctx=None):
    torch.manual_seed(0)
    model = create_model("minkunext", **TINY).double().train()
    opt = torch.optim.SGD(model.parameters(), lr=1.0)  # the update is the summed gradient
    bounds = np.linspace(0, BATCH, world + 1).round().astype(int)
    mine = clouds[bounds[rank]:bounds[rank + 1]]
    chunks = [collate(mine[s:s + SPLIT], dtype=torch.float64) for s in range(0, len(mine), SPLIT)]
    pos, neg = _masks(BATCH)
    stats = multistaged_step(
        model, chunks, TruncatedSmoothAP(tau=0.1), pos, neg, opt,
        gather=ctx.gather if ctx else None, local_offset=int(bounds[rank]),
        after_backward=(lambda: ctx.sum_gradients(model)) if ctx else None)
    return stats["loss"], {k: v.detach().clone() for k, v in model.named_parameters()}


def _worker(rank, world, init_file, out_dir):
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    torch.set_num_threads(1)
    try:
        loss, params = _step(street_batch(BATCH, 500, seed=2), rank, world, DistContext(rank, world))
        torch.save({"loss": loss, "params": params}, os.path.join(out_dir, f"rank{rank}.pt"))
    finally:
        dist.destroy_process_group()


@pytest.mark.skipif(not dist.is_available(), reason="torch.distributed not available")
def test_two_process_step_equals_single_process(tmp_path):
    mp.spawn(_worker, args=(2, str(tmp_path / "init"), str(tmp_path)), nprocs=2, join=True)
    loss, params = _step(street_batch(BATCH, 500, seed=2))
    torch.manual_seed(0)
    start = {k: v.detach() for k, v in create_model("minkunext", **TINY).double().named_parameters()}
    moved = max(float((params[k] - start[k]).abs().max()) for k in params)
    assert moved > 1e-4  # the step changed the weights, so equal updates mean something
    # an average over the two processes instead of the sum would move the weights half as far
    for r in range(2):
        got = torch.load(tmp_path / f"rank{r}.pt", weights_only=True)
        assert abs(got["loss"] - loss) < 1e-9
        for k, v in params.items():
            assert torch.allclose(got["params"][k], v, atol=1e-6, rtol=0), (r, k)
