"""Two gloo processes give the loss and parameter update of one process on the same global batch."""
import os
from pathlib import Path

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


def _fit(root: str, out: str, dist_ctx=None):
    from minkunext.data.pnv.tuples import area_training_tuples
    from minkunext.training.config import load_config
    from minkunext.training.trainer import Trainer
    from training_fixtures import toy_training_area
    area = toy_training_area(Path(root))
    cfg = load_config("tiny", ["device=cpu"])
    return Trainer(cfg, area_training_tuples(root, area), root, out, dist=dist_ctx,
                   progress=False).fit()


def _trainer_worker(rank, world, init_file, root, out):
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    torch.set_num_threads(1)
    try:
        _fit(root, out, DistContext(rank, world))
    finally:
        dist.destroy_process_group()


@pytest.mark.skipif(not dist.is_available(), reason="torch.distributed not available")
def test_two_process_trainer_equals_single_process(tmp_path):
    """Trainer.fit under 2 gloo processes (each embeds half of every batch) ends at the weights
    of one process training on the same batches."""
    root = str(tmp_path / "data")
    mp.spawn(_trainer_worker, args=(2, str(tmp_path / "init"), root, str(tmp_path / "two")),
             nprocs=2, join=True)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the workers: the same GEMM blocking, the same rounding
    try:
        one = _fit(root, str(tmp_path / "one"))
    finally:
        torch.set_num_threads(threads)
    assert one["status"] == "completed" and one["steps"] > 2
    a = torch.load(tmp_path / "one" / "model.pth", weights_only=True)["state_dict"]
    b = torch.load(tmp_path / "two" / "model.pth", weights_only=True)["state_dict"]
    torch.manual_seed(0)
    start = create_model("minkunext", planes=(4, 4, 8, 8, 8, 8, 4, 4), init_dim=4,
                         descriptor_dim=16).state_dict()
    weights = [k for k in a if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))]
    assert max(float((a[k] - start[k]).abs().max()) for k in weights) > 1e-3  # training moved them
    for k in weights:
        assert torch.allclose(a[k], b[k], atol=1e-5, rtol=1e-4), k


def test_local_device_checks_the_request(monkeypatch):
    from minkunext.training.distributed import local_device
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert local_device(None) == torch.device("cpu")
    assert local_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match="CUDA is not available"):
        local_device("cuda")
    with pytest.raises(ValueError, match="not a device"):
        local_device("gpu0")
