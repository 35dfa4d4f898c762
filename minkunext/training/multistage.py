"""One optimiser step over a large batch by multistaged backpropagation (as MinkLoc3Dv2 /
MinkUNeXt train): memory scales with the chunk, not the batch."""
from __future__ import annotations

import contextlib
from typing import Callable, Dict, List, Optional, Sequence

import torch
from torch import nn

from ..sparse import SparseTensor

Gather = Callable[[torch.Tensor], torch.Tensor]


def _autocast(device: torch.device, dtype: Optional[torch.dtype]):
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=dtype)


def _check_gradients(model: nn.Module) -> None:
    bad = [n for n, p in model.named_parameters() if p.grad is not None
           and not bool(torch.isfinite(p.grad).all())]
    if bad:
        raise FloatingPointError(f"non-finite gradients in {', '.join(bad[:5])}")


def _checked_loss(loss_fn, embeddings: torch.Tensor, positives_mask: torch.Tensor,
                  negatives_mask: torch.Tensor):
    loss, stats = loss_fn(embeddings, positives_mask, negatives_mask)
    if not torch.isfinite(loss.detach()):
        raise FloatingPointError(f"non-finite loss {loss.item()} (statistics {stats})")
    return loss, stats


def _step(model: nn.Module, optimizer, scaler, after_backward) -> None:
    """The end of a step: ``after_backward``, then the optimiser step on finite gradients."""
    if after_backward is not None:
        after_backward()
    if optimizer is None:
        return
    if scaler is not None:  # the scaler skips steps with non-finite gradients itself
        scaler.step(optimizer)
        scaler.update()
    else:
        _check_gradients(model)
        optimizer.step()


def _input(chunk) -> SparseTensor:
    return chunk() if callable(chunk) else chunk


def _done(chunk, x: SparseTensor) -> None:
    """Free the kernel maps of a chunk built for one stage (kept ones are freed after stage 3)."""
    if callable(chunk):
        x.manager.release()


def multistaged_step(model: nn.Module, chunks: Sequence, loss_fn, positives_mask: torch.Tensor,
                     negatives_mask: torch.Tensor, optimizer: Optional[torch.optim.Optimizer] = None,
                     amp_dtype: Optional[torch.dtype] = None, scaler=None,
                     gather: Optional[Gather] = None, local_offset: int = 0,
                     after_backward: Optional[Callable[[], None]] = None) -> Dict[str, float]:
    """(1) embed every chunk without gradients (the model in its current mode), (2) the loss on
    all embeddings and its gradient w.r.t. them, (3) embed each chunk again with gradients and
    backpropagate its slice of that gradient; then one optimiser step (when ``optimizer``).

    ``chunks``: SparseTensors or callables returning one (called once per stage). Distributed:
    ``gather`` turns this process's embeddings into the global batch's, ``local_offset`` is where
    this process's rows start in it and ``after_backward`` runs before the step (e.g. an all-reduce of the parameter gradients).
    Returns the loss statistics; raises FloatingPointError on a non-finite loss (no step taken).
    """
    if not chunks:
        raise ValueError("chunks: empty batch")
    device = next(model.parameters()).device
    if len(chunks) == 1 and gather is None and scaler is None:
        # one chunk: a plain pass gives the same gradients (BatchNorm statistics move once)
        if optimizer is not None:
            optimizer.zero_grad(set_to_none=True)
        with _autocast(device, amp_dtype):
            x = _input(chunks[0])
            y = model(x).float()
        x.manager.release()
        loss, stats = _checked_loss(loss_fn, y, positives_mask, negatives_mask)
        loss.backward()
        _step(model, optimizer, None, after_backward)
        return stats
    parts = []
    with torch.no_grad(), _autocast(device, amp_dtype):
        for c in chunks:
            x = _input(c)
            parts.append(model(x).float())
            _done(c, x)
    local = torch.cat(parts)
    embeddings = gather(local) if gather is not None else local
    embeddings = embeddings.detach().requires_grad_(True)
    with torch.enable_grad():
        loss, stats = _checked_loss(loss_fn, embeddings, positives_mask, negatives_mask)
        loss.backward()
    grad = embeddings.grad[local_offset:local_offset + local.shape[0]]
    del embeddings, loss
    if optimizer is not None:
        optimizer.zero_grad(set_to_none=True)
    row = 0
    for c in chunks:
        with _autocast(device, amp_dtype):
            x = _input(c)
            y = model(x).float()
        g = grad[row:row + y.shape[0]]
        if scaler is not None:
            g = scaler.scale(g)
        y.backward(g)
        x.manager.release()
        row += y.shape[0]
    _step(model, optimizer, scaler, after_backward)
    return stats


def single_pass_step(model: nn.Module, batch: SparseTensor, loss_fn, positives_mask: torch.Tensor,
                     negatives_mask: torch.Tensor,
                     optimizer: Optional[torch.optim.Optimizer] = None) -> Dict[str, float]:
    """The plain step (one forward of the whole batch with gradients): the reference."""
    if optimizer is not None:
        optimizer.zero_grad(set_to_none=True)
    loss, stats = loss_fn(model(batch).float(), positives_mask, negatives_mask)
    loss.backward()
    if optimizer is not None:
        optimizer.step()
    return stats


def split(items: Sequence, size: int) -> List[Sequence]:
    """Consecutive chunks of at most ``size`` items."""
    if size < 1:
        raise ValueError(f"batch_split_size: expected >= 1, got {size}")
    return [items[s:s + size] for s in range(0, len(items), size)]
