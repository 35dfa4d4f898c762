"""The trainer: Adam + MultiStepLR over pair batches with multistaged backprop, validation with
the PointNetVLAD protocol, atomic resumable checkpoints (every epoch and on SIGINT / SIGTERM)."""
from __future__ import annotations

import hashlib
import json
import logging
import signal
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np
import torch

from ..atomic import atomic_write_bytes
from ..runtime import process_memory_mb, release_free_memory
from ..contract import RELEASED, InferenceContract, recorded_frame
from ..data.pnv.tuples import TrainingSet
from ..models import create_model
from ..models.checkpoint import atomic_save, save_checkpoint
from .config import (FUTURE_CHANGES, RESUMABLE_CHANGES, TrainConfig, config_from_dict,
                     config_to_dict, dump_config, load_config, milestones_change)
from .data import BatchDataset, CloudSource, EpochKeys, to_sparse
from .distributed import DistContext, local_device
from .logger import ScalarLog
from .losses import TruncatedSmoothAP
from .multistage import multistaged_step, split
from .plateau import PlateauDrop
from .sampler import PairBatchSampler, batch_masks

log = logging.getLogger(__name__)

STATE_FORMAT = "minkunext-training-state"
AMP_DTYPES = {None: None, "bf16": torch.bfloat16, "fp16": torch.float16}


class TrainingError(ValueError):
    """Training cannot go on (a non-finite loss, a checkpoint that does not fit)."""


class Trainer:
    """Trains ``cfg.model`` on a TrainingSet whose submaps lie under ``root``; validates on
    ``val_areas`` ([(benchmark root, Area)]); writes ``out/last.pth``, ``out/model.pth``,
    ``out/config.yaml``, ``out/history.json`` and ``out/scalars.csv``."""

    def __init__(self, cfg: TrainConfig, training_set: TrainingSet, root, out_dir,
                 val_areas: Sequence = (), dist: Optional[DistContext] = None,
                 progress: bool = True, protocol: Optional[str] = None):
        self.cfg = cfg
        self.ts = training_set
        self.root = Path(root)
        self.out = Path(out_dir)
        self.val_areas = list(val_areas)
        self.dist = dist or DistContext()
        self.progress = progress and self.dist.is_main
        self.device = local_device(cfg.device)
        self.amp = _amp_of(cfg.amp, self.device)
        if self.amp == "fp16" and self.device.type != "cuda":
            raise ValueError("amp: fp16 needs a CUDA device; use bf16 on the CPU")
        usable = sum(len(training_set.positives(i)) > 0 for i in range(len(training_set)))
        if usable < 4:
            raise ValueError(f"training set: {usable} submap(s) with a positive; at least 4 are "
                             "needed to form a batch of two pairs")
        _check_tuples(training_set)
        # the frame the training submaps were built in (their build records), None if unrecorded
        self.data_frame = recorded_frame(self.root / p for p in training_set.paths)
        self.source = CloudSource(self.root, training_set, cache=cfg.cache_clouds,
                                  points_per_submap=(self.data_frame or RELEASED.frame).num_points)
        self._data: Optional[torch.utils.data.DataLoader] = None  # made at the first epoch
        torch.manual_seed(cfg.seed)
        self.model = create_model(cfg.model, **cfg.model_options).to(self.device)
        # what the model is trained for: validation, model.pth and every map use it
        self.contract = training_contract(cfg, training_set, self.data_frame, self.model,
                                          protocol)
        self.model.contract = self.contract
        self.dist.broadcast_parameters(self.model)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=cfg.lr,
                                          weight_decay=cfg.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.MultiStepLR(
            self.optimizer, milestones=list(cfg.milestones), gamma=cfg.gamma)
        self.plateau = _plateau_of(cfg, self.val_areas)
        self.scaler = torch.amp.GradScaler("cuda") if self.amp == "fp16" else None
        self.sampler = PairBatchSampler(training_set, cfg.batch_size, seed=cfg.seed,
                                        rank=self.dist.rank, world_size=self.dist.world_size)
        self.loss_fn = TruncatedSmoothAP(cfg.tau, cfg.positives_per_query)
        self.epoch, self.batch, self.step = 0, 0, 0
        self.elapsed = 0.0
        self.history: List[Dict] = []
        self.skipped_batches = 0
        self._partial = _new_partial()  # sums of the epoch in progress (kept in last.pth)
        self._stop: Optional[str] = None

    # -- checkpoints -------------------------------------------------------------------------
    def state(self) -> Dict:
        sched = self.scheduler.state_dict()
        sched["milestones"] = dict(sched["milestones"])
        return {"format": STATE_FORMAT, "version": 1, "config": config_to_dict(self.cfg),
                "model_name": self.model.model_name, "model_config": self.model.model_config,
                "model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                "scheduler": sched, "scaler": self.scaler.state_dict() if self.scaler else None,
                "epoch": self.epoch, "batch": self.batch, "step": self.step,
                "elapsed_s": self.elapsed, "history": self.history,
                "skipped_batches": self.skipped_batches, "torch_rng": torch.get_rng_state(),
                "epoch_partial": self._partial, "contract": self.contract.to_dict(),
                "num_training_submaps": len(self.ts),
                "plateau": self.plateau.state_dict() if self.plateau else None}

    def save_state(self, path: Optional[Path] = None) -> Path:
        path = path or self.out / "last.pth"
        bad = [n for n, p in self.model.named_parameters() if not bool(torch.isfinite(p).all())]
        if bad:
            raise TrainingError(f"non-finite weights ({', '.join(bad[:5])}); not saved, the last "
                                f"good checkpoint is kept at {path}")
        if self.dist.is_main:
            atomic_save(self.state(), path)
        return path

    def load_state(self, path) -> None:
        """Continue from a checkpoint written by :meth:`save_state` (same model and config)."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no checkpoint to resume from")
        try:
            st = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # noqa: BLE001 - name the file
            raise TrainingError(f"{path}: not a loadable training checkpoint ({e})") from None
        if not isinstance(st, dict) or st.get("format") != STATE_FORMAT:
            raise TrainingError(f"{path}: not a minkunext training checkpoint (a final model.pth "
                                "or an authors' checkpoint cannot be resumed)")
        if st["model_name"] != self.model.model_name or st["model_config"] != self.model.model_config:
            raise TrainingError(f"{path}: holds model {st['model_name']} {st['model_config']}, but "
                                f"this run trains {self.model.model_name} {self.model.model_config}")
        saved = config_to_dict(config_from_dict(st["config"], where=f"{path} config"))
        now = config_to_dict(self.cfg)
        changed = sorted(k for k in now if now[k] != saved.get(k))
        fatal = [k for k in changed if k not in RESUMABLE_CHANGES + FUTURE_CHANGES]
        if fatal:
            raise TrainingError(f"{path}: was written with another {', '.join(fatal)} "
                                f"({', '.join(f'{k}={saved.get(k)!r}' for k in fatal)}); resuming "
                                "would not continue that run (start a new --out instead)")
        if "milestones" in changed:
            why = milestones_change(saved["milestones"], now["milestones"], st["epoch"])
            if why:
                raise TrainingError(f"{path}: {why} (start a new --out instead)")
        if changed:
            log.warning("resuming %s with changed %s", path, ", ".join(changed))
        if st["num_training_submaps"] != len(self.ts):
            raise TrainingError(f"{path}: was trained on {st['num_training_submaps']} submaps, "
                                f"this training set has {len(self.ts)}")
        self.model.load_state_dict(st["model"])
        self.optimizer.load_state_dict(st["optimizer"])
        sched = dict(st["scheduler"])
        sched["milestones"] = Counter(sched["milestones"])
        self.scheduler.load_state_dict(sched)
        self.scheduler.milestones = Counter(self.cfg.milestones)  # the same past, checked above
        if self.plateau is not None and st.get("plateau"):
            self.plateau.load_state_dict(st["plateau"])
        if self.scaler is not None and st.get("scaler"):
            self.scaler.load_state_dict(st["scaler"])
        self.epoch, self.batch, self.step = st["epoch"], st["batch"], st["step"]
        self.elapsed, self.history = st["elapsed_s"], list(st["history"])
        self.skipped_batches = st.get("skipped_batches", 0)
        self._partial = _checked_partial(st.get("epoch_partial"), self.batch)
        torch.set_rng_state(st["torch_rng"])
        if self.step > 0:  # the optimizer stepped in the run continued here: no false warning
            self.optimizer._opt_called = True  # that the scheduler steps before it

    # -- the loop ----------------------------------------------------------------------------
    def _loader(self, epoch: int, batches: List[List[int]], start: int):
        """The loader over batches ``start..`` of ``epoch`` (its workers live across epochs)."""
        keys = []
        for b in range(start, len(batches)):
            if len(batches[b]) < self.dist.world_size:
                continue  # a process would get no cloud
            lo, hi = self.sampler.shard_bounds(len(batches[b]))
            keys.append((epoch, b, tuple(batches[b][lo:hi]), tuple(range(lo, hi))))
        if self._data is None:
            ds = BatchDataset(self.source, self.cfg.augmentation, self.cfg.quantization_size,
                              self.cfg.seed)
            workers = self.cfg.num_workers
            self._data = torch.utils.data.DataLoader(
                ds, batch_size=None, sampler=EpochKeys(), num_workers=workers,
                pin_memory=self.device.type == "cuda", persistent_workers=workers > 0,
                worker_init_fn=_ignore_signals)
        self._data.sampler.keys = keys
        return self._data

    def _train_batch(self, item: Dict, batch: List[int]) -> Optional[Dict[str, float]]:
        pos, neg = batch_masks(self.ts, batch)
        if not bool(pos.any()):
            self.skipped_batches += 1
            log.warning("epoch %d batch %d: no positive pair, skipped", self.epoch, item["batch_no"])
            return None
        coords = item["coords"]
        parts = split(coords, self.cfg.batch_split_size)
        if self.cfg.reuse_kernel_maps:  # one tensor a chunk: stage 3 reuses stage 1's kernel maps
            chunks = [to_sparse(c, self.device) for c in parts]
        else:  # rebuilt in each stage: memory holds one chunk's maps at a time
            chunks = [(lambda c=c: to_sparse(c, self.device)) for c in parts]
        offset, _ = self.sampler.shard_bounds(len(batch))
        self.model.train()
        stats = multistaged_step(
            self.model, chunks, self.loss_fn, pos, neg, self.optimizer,
            amp_dtype=AMP_DTYPES[self.amp], scaler=self.scaler,
            gather=self.dist.gather if self.dist.enabled else None, local_offset=offset,
            after_backward=(lambda: self.dist.sum_gradients(self.model)) if self.dist.enabled else None)
        self.dist.broadcast_buffers(self.model)
        return stats

    def validate(self) -> Dict[str, Dict[str, float]]:
        """AR@1 / AR@1% of the current model on every validation area."""
        from ..evaluation.benchmark import evaluate_area
        out = {}
        for root, area in self.val_areas:
            r = evaluate_area(self.model, root, area, batch_size=self.cfg.val_batch_size,
                              device=self.device, progress=False)
            out[r["area"]] = {"ar@1": r["ar@1"], "ar@1%": r["ar@1%"],
                              "recall_at_n": r["recall_at_n"]}
        return out

    def _signal(self, signum, frame) -> None:  # noqa: ARG002
        self._stop = signal.Signals(signum).name

    def fit(self, resume: bool = False, overwrite: bool = False) -> Dict:
        """Train to ``cfg.epochs`` (or until the time budget / a signal); returns a summary.
        A run already in ``out`` (``model.pth`` or ``last.pth``) is continued with ``resume``,
        replaced with ``overwrite``, and otherwise refused before any work."""
        if not resume and not overwrite:
            held = [n for n in ("model.pth", "last.pth") if (self.out / n).is_file()]
            if held:
                raise TrainingError(f"{self.out}: already holds a training run ({held[0]}); "
                                    "fit(resume=True) to continue it, overwrite=True to "
                                    "replace it")
        self.out.mkdir(parents=True, exist_ok=True)
        if resume:
            self.load_state(self.out / "last.pth")
        if self.dist.is_main:
            atomic_write_bytes(self.out / "config.yaml", dump_config(self.cfg).encode())
        handlers = {}
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                handlers[s] = signal.signal(s, self._signal)
        scalars = ScalarLog(self.out, self.cfg.tensorboard, resume=resume) if self.dist.is_main else None
        status = "completed"
        try:
            status = self._run(scalars)
        finally:
            self._end_workers()
            for s, h in handlers.items():
                signal.signal(s, h)
            if scalars is not None:
                scalars.close()
        summary = {"status": status, "epochs": self.epoch, "steps": self.step,
                   "elapsed_s": self.elapsed, "history": self.history,
                   "skipped_batches": self.skipped_batches, "last": str(self.out / "last.pth")}
        if status in ("completed", "time budget"):
            summary["model"] = str(self.out / "model.pth")
        return summary

    def _end_workers(self) -> None:
        """Stop the loader's worker processes now (a traceback may keep the loader alive)."""
        shutdown = getattr(getattr(self._data, "_iterator", None), "_shutdown_workers", None)
        if shutdown is not None:
            shutdown()
        self._data = None

    def _tick(self) -> None:
        now = time.perf_counter()
        self.elapsed += now - self._mark
        self._mark = now

    def _run(self, scalars: Optional[ScalarLog]) -> str:
        from tqdm import tqdm
        cfg = self.cfg
        self._mark = time.perf_counter()
        status = "completed"
        while self.epoch < cfg.epochs:
            batches = self.sampler.generate(self.epoch)
            loader = self._loader(self.epoch, batches, self.batch)
            t_epoch = time.perf_counter()
            acc = self._partial  # the epoch so far (from the checkpoint when resumed mid-epoch)
            bar = tqdm(total=len(batches), initial=self.batch, disable=not self.progress,
                       desc=f"epoch {self.epoch + 1}/{cfg.epochs}", unit="batch", leave=False)
            t0 = time.perf_counter()
            stop = False
            for item in loader:
                t1 = time.perf_counter()
                acc["data_s"] += t1 - t0
                b = int(item["batch_no"])
                try:
                    stats = self._train_batch(item, batches[b])
                except FloatingPointError as e:
                    raise TrainingError(
                        f"epoch {self.epoch + 1} batch {b}: {e}; stopped, the last good checkpoint "
                        f"is kept at {self.out / 'last.pth'}") from None
                t0 = time.perf_counter()
                acc["step_s"] += t0 - t1
                self._tick()
                self.batch = b + 1
                if stats is not None:
                    self.step += 1
                    acc["steps"] += 1
                    for k, v in stats.items():
                        acc["sums"][k] = acc["sums"].get(k, 0.0) + float(v)
                    if scalars is not None:
                        scalars.add_many("train", {k: stats[k] for k in ("loss", "ap",
                                         "positive_distance", "negative_distance")}, self.step)
                    bar.set_postfix(loss=f"{stats['loss']:.4f}", ap=f"{stats['ap']:.4f}")
                bar.update(1)
                (stop,) = self.dist.any_flags(bool(self._stop))
                if stop and self.batch < len(batches):
                    bar.close()
                    acc["epoch_s"] += time.perf_counter() - t_epoch
                    path = self.save_state()
                    log.warning("stopped by signal %s at epoch %d batch %d; resumable checkpoint "
                                "%s", self._stop, self.epoch + 1, self.batch, path)
                    return "interrupted"
                if stop:  # after the epoch's last batch: end the epoch, then stop
                    break
            bar.close()
            lr = self.optimizer.param_groups[0]["lr"]  # the rate this epoch trained with
            self.scheduler.step()
            self.epoch += 1
            self.batch = 0
            n = acc["steps"]
            record = {"epoch": self.epoch, "lr": lr,
                      "epoch_s": acc["epoch_s"] + time.perf_counter() - t_epoch,
                      "data_s": acc["data_s"], "step_s": acc["step_s"], "steps": n,
                      **{k: v / max(n, 1) for k, v in acc["sums"].items()}}
            release_free_memory()  # the heap's free pages back to the OS: RSS follows live memory
            rss = process_memory_mb()
            if rss is not None:  # a run whose memory grows epoch by epoch shows it here
                record["rss_mb"] = rss
            self._partial = _new_partial()
            data_s, step_s = acc["data_s"], acc["step_s"]
            due = cfg.val_every and self.epoch % cfg.val_every == 0
            if self.val_areas and (due or self.epoch == cfg.epochs):
                if self.dist.is_main:
                    record["validation"] = self.validate()
                self.dist.barrier()
            if self.plateau is not None and due:
                self._plateau_step(record)
            self._tick()
            self.history.append(record)
            if scalars is not None:
                scalars.add("epoch/lr", record["lr"], self.epoch)
                scalars.add("epoch/data_share", data_s / max(data_s + step_s, 1e-9), self.epoch)
                for area, v in record.get("validation", {}).items():
                    scalars.add(f"val/{area}/ar@1", v["ar@1"], self.epoch)
                    scalars.add(f"val/{area}/ar@1%", v["ar@1%"], self.epoch)
                scalars.flush()
            if self.progress:
                print(_epoch_line(record, cfg.epochs), flush=True)
            self.save_state()
            if stop and self.epoch < cfg.epochs:
                log.warning("stopped by signal %s at the end of epoch %d; resumable checkpoint "
                            "%s", self._stop, self.epoch, self.out / "last.pth")
                return "interrupted"
            if cfg.time_budget_s is not None and self.elapsed >= cfg.time_budget_s:
                if self.epoch < cfg.epochs:
                    status = "time budget"
                    log.warning("time budget of %.0f s reached after epoch %d of %d: the model "
                                "of this epoch is the final one", cfg.time_budget_s, self.epoch,
                                cfg.epochs)
                break
        self._finish()
        return status

    def _plateau_step(self, record: Dict) -> None:
        """Drop the learning rate after this validation when the plateau rule says so (the
        main process decides; every process applies it)."""
        drop = False
        if self.dist.is_main:
            ars = [v["ar@1"] for v in record["validation"].values()]
            drop = self.plateau.update(float(np.mean(ars)))
        (drop,) = self.dist.any_flags(drop)
        if drop:
            for g in self.optimizer.param_groups:
                g["lr"] *= self.cfg.gamma
            record["lr_drop_to"] = self.optimizer.param_groups[0]["lr"]
            log.warning("validation AR@1 on a plateau after epoch %d: learning rate now %g",
                        self.epoch, record["lr_drop_to"])

    def _finish(self) -> None:
        cfg = self.cfg
        if self.dist.is_main:
            save_checkpoint(self.model, self.out / "model.pth",
                            extra={"config": config_to_dict(cfg), "history": self.history},
                            contract=self.contract)
            atomic_write_bytes(self.out / "history.json", json.dumps(self.history, indent=1).encode())


def resume_config(out_dir, config: Optional[str] = None,
                  overrides: Sequence[str] = ()) -> TrainConfig:
    """The config a resumed run goes on with: the run's own ``out_dir/config.yaml`` with
    ``overrides`` applied. ``config`` (a preset or YAML) and ``overrides`` may only change keys
    a resumed run may change (:data:`RESUMABLE_CHANGES`, and milestones after the epochs
    trained, checked when the checkpoint is loaded); any other differing key is refused by
    name."""
    path = Path(out_dir) / "config.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not found, so {out_dir} holds no run to resume "
                                "(start it without --resume)")
    saved = load_config(path)
    given = load_config(config if config is not None else path, overrides)
    a, b = config_to_dict(saved), config_to_dict(given)
    bad = [k for k in a if a[k] != b.get(k) and k not in RESUMABLE_CHANGES + FUTURE_CHANGES]
    if bad:
        k = bad[0]
        src = "--set" if config is None else f"--config {config}" + (" / --set" if overrides
                                                                    else "")
        raise ValueError(f"{src}: {k}={b.get(k)!r} conflicts with the run's {k}={a[k]!r} in "
                         f"{path}" + (f" (and {len(bad) - 1} more key(s))" if len(bad) > 1 else "")
                         + "; resume with --out alone, or start a new --out")
    return given


def _plateau_of(cfg: TrainConfig, val_areas: Sequence) -> Optional[PlateauDrop]:
    """The plateau rule of ``cfg`` (None without plateau_patience); refused without the
    validations it reads."""
    if cfg.plateau_patience is None:
        return None
    if not val_areas or cfg.val_every < 1:
        raise ValueError("plateau_patience: the learning-rate drop on a plateau reads the "
                         "validation AR@1; give validation areas and val_every >= 1 "
                         f"(val_every={cfg.val_every}, {len(val_areas)} validation area(s))")
    return PlateauDrop(cfg.plateau_patience, cfg.plateau_min_delta, cfg.plateau_drops)


def _new_partial() -> Dict:
    return {"sums": {}, "steps": 0, "data_s": 0.0, "step_s": 0.0, "epoch_s": 0.0}


def _checked_partial(p, batch: int) -> Dict:
    """The epoch-so-far sums of a checkpoint (none in older ones: an empty epoch so far)."""
    if not isinstance(p, dict) or batch == 0:
        return _new_partial()
    out = _new_partial()
    out.update({k: p[k] for k in out if k in p})
    out["sums"] = {str(k): float(v) for k, v in dict(out["sums"]).items()}
    return out


def _amp_of(amp: Optional[str], device: torch.device) -> Optional[str]:
    """The autocast of training: None (fp32), "bf16" or "fp16"; ``auto`` is bf16 where the
    hardware runs it (:func:`minkunext.embedding.resolve_precision`), else fp32."""
    if amp in (None, "fp32"):
        return None
    if amp == "auto":
        from ..embedding import resolve_precision
        return "bf16" if resolve_precision("auto", device) == "bf16" else None
    return amp


def data_fingerprint(ts: TrainingSet) -> str:
    """A digest of a training set: its submap paths and positions (to the millimetre)."""
    h = hashlib.sha256("\n".join(ts.paths).encode())
    h.update(np.ascontiguousarray(np.round(np.asarray(ts.positions, np.float64), 3)).tobytes())
    return "sha256:" + h.hexdigest()


def training_contract(cfg: TrainConfig, ts: TrainingSet, frame, model: torch.nn.Module,
                      protocol: Optional[str] = None) -> InferenceContract:
    """The contract a run trains its model for: the config's cell size, the training submaps'
    ``frame`` as their build records give it (None: the released frame, assumed), the model's
    descriptor size, the protocol and the training set's fingerprint."""
    assumed = () if frame is not None else ("frame",)
    return InferenceContract(
        quantization_size=cfg.quantization_size, frame=frame or RELEASED.frame,
        descriptor_dim=int(model.descriptor_dim), protocol=protocol,
        data_fingerprint=data_fingerprint(ts), assumed=assumed,
        source="training run" + ("" if frame is not None else
                                 " (training submaps record no frame: the released one assumed)"))


def _ignore_signals(worker_id: int) -> None:  # noqa: ARG001
    """Data-loading workers leave SIGINT / SIGTERM to the trainer (which checkpoints)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def _check_tuples(ts: TrainingSet) -> None:
    """Every positive must also be a non-negative (else a pair would be both)."""
    for i in range(len(ts)):
        extra = np.setdiff1d(ts.positives(i), ts.non_negatives(i))
        if len(extra):
            raise ValueError(f"training tuples: element {i} ({ts.paths[i]}) has positive(s) "
                             f"{extra[:5].tolist()} outside its non-negatives")


def _epoch_line(r: Dict, epochs: int) -> str:
    s = (f"epoch {r['epoch']}/{epochs}: loss {r.get('loss', float('nan')):.4f} "
         f"AP {r.get('ap', float('nan')):.4f} lr {r['lr']:.2g} "
         f"{r['epoch_s']:.1f} s (data {100 * r['data_s'] / max(r['data_s'] + r['step_s'], 1e-9):.0f} %)")
    if "rss_mb" in r:
        s += f" RSS {r['rss_mb']:.0f} MB"
    for area, v in r.get("validation", {}).items():
        s += f" | {area} AR@1 {v['ar@1']:.1f} AR@1% {v['ar@1%']:.1f}"
    return s
