"""The training run: optimiser, schedule, the loop, checkpoints and resuming, DDP
(:func:`train`).

* Optimiser: AdamW (no weight decay on norms, biases and the log-variances), linear warm-up then
  cosine decay to 2 % over the planned steps (``epochs`` x steps per epoch, or ``--max-steps``
  when fewer: it shortens the schedule), gradient-norm clipping.
* Checkpoints: ``CKPT/last.pt`` every ``--save-every`` steps, at the end of each epoch and at the
  end, written atomically (temporary file + ``os.replace``). A rerun with the same ``--out``
  resumes from it (same seed, batch size, world size, model and schedule -- ``--epochs``,
  ``--lr``, ``--max-steps`` -- required, else an error naming what differs; ``--restart``
  starts over; ``stop_after`` ends a run early without changing the schedule). The data
  order of epoch e is ``numpy.random.default_rng([seed, e])``'s permutation and
  the box jitter of step k is seeded by (seed, k, rank), so an interrupted and resumed run gives
  the same weights as an uninterrupted one, and the same seed gives the same weights (one
  process, same thread count).
* Validation: ``--val-fraction F`` holds out a seeded split (``KaggleDataset.split(F, seed)``)
  and trains on the rest; at the end of training the held-out images are scored
  (:func:`nmr6d.train.validation.score_validation`) into ``CKPT/val_metrics.json``, and
  ``CKPT/val_ids.json`` lists them (``nmr6d predict --split val`` runs on exactly those).
* Distributed: ``--world-size N`` spawns N local processes (``torch.multiprocessing``) joined by
  ``torch.distributed`` (gloo on the CPU, nccl on CUDA) through a ``file://`` rendezvous in the
  checkpoint folder; the model is wrapped in ``DistributedDataParallel`` (gradients averaged).
  Each step takes ``N x batch_size`` images; rank r uses its ``batch_size`` slice. Rank 0 writes
  the checkpoints and logs.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from nmr6d import fsutil, outdir
from nmr6d.data import KaggleDataset, load_kaggle
from nmr6d.devices import check_torch_device

from .config import VAL_IDS_NAME, VAL_METRICS_NAME, TrainConfig
from .logs import write_logs
from .samples import _targets_to, collate, load_sample, model_dims
from .validation import score_validation

# torch, the detector and the checkpoints load where there is work
if TYPE_CHECKING:
    import torch

    from nmr6d.detector import DetectorConfig, Targets


def warmup_cosine(step: int, total: int, lr: float, warmup: int) -> float:
    """The learning rate of step ``step`` of ``total``: linear warm-up to ``lr`` over ``warmup``
    steps, then cosine decay to 2 % of it (training and the identity head share it)."""
    if step < warmup:
        return lr * (step + 1) / warmup
    p = min(1.0, (step - warmup) / max(1, total - warmup))
    return lr * (0.02 + 0.98 * 0.5 * (1.0 + math.cos(math.pi * p)))


def _lr_at(step: int, total: int, cfg: TrainConfig) -> float:
    return warmup_cosine(step, total, cfg.lr, cfg.warmup)


def _param_groups(module: torch.nn.Module, wd: float) -> list[dict[str, Any]]:
    decay, no_decay = [], []
    for name, p in module.named_parameters():
        if not p.requires_grad:
            continue
        (no_decay if p.ndim <= 1 or "log_var" in name else decay).append(p)
    return [{"params": decay, "weight_decay": wd}, {"params": no_decay, "weight_decay": 0.0}]


def _train_ids(ds: KaggleDataset, cfg: TrainConfig) -> list[str]:
    if cfg.val_fraction > 0:
        return list(ds.split(cfg.val_fraction, cfg.seed)[0].image_ids)
    return list(ds.image_ids)


def _shape_targets(cfg: TrainConfig, ds: Any, ids: list[str]) -> torch.Tensor | None:
    """The soft sub-class labels of ``cfg.soft_labels`` over the models the training images
    label (None without soft labels)."""
    if cfg.soft_labels is None:
        return None
    import torch

    from nmr6d.similarity import folder_similarity, soft_labels

    used = {int(c.model_id) for i in ids for c in ds.labels[i]}
    return torch.from_numpy(soft_labels(folder_similarity(cfg.data), sorted(used),
                                        float(cfg.soft_labels))).float()


def _dims_targets(cfg: TrainConfig) -> dict[int, Any] | None:
    """The dimensions head's targets (model id -> size, metres) from the data folder's meshes
    (None without the head)."""
    if not cfg.dims_head:
        return None
    from nmr6d.corpus import load_corpus

    folder = Path(cfg.data) / "car_models_json"
    if not folder.is_dir():
        raise FileNotFoundError(2, "no car_models_json folder (the dimensions head's targets; "
                                "train with --no-dims-head to do without)", str(folder))
    return model_dims(load_corpus(folder))


def _check_resume(ck: dict[str, Any], cfg: TrainConfig, dcfg: DetectorConfig, path: Path) -> None:
    from nmr6d.detector import DetectorConfig

    old = ck.get("train_config", {})
    diff = [f"{k} {old[k]!r} -> {getattr(cfg, k)!r}" for k in TrainConfig.RESUME_KEYS
            if k in old and old[k] != getattr(cfg, k)]
    if DetectorConfig.from_dict(ck["config"]) != dcfg:
        diff.append("model (preset, input scale or crop)")
    if diff:
        raise ValueError(f"{path}: cannot resume, the checkpoint was trained with other "
                         f"settings ({'; '.join(diff)}); use the same ones, another --out or "
                         "--restart")


def _worker(rank: int, cfg: TrainConfig, init_file: str | None) -> dict[str, Any]:
    """Train on one process (rank ``rank`` of ``cfg.world_size``); returns a summary."""
    import torch
    import torch.distributed as dist

    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    ws = int(cfg.world_size)
    device = torch.device(cfg.device if cfg.device != "cuda" else f"cuda:{rank}")
    if ws > 1:
        backend = "nccl" if device.type == "cuda" else "gloo"
        dist.init_process_group(backend, init_method=rendezvous_url(init_file), rank=rank,
                                world_size=ws)
    try:
        return _train_loop(rank, cfg, device)
    finally:
        if ws > 1 and dist.is_initialized():
            dist.destroy_process_group()


def _train_loop(rank: int, cfg: TrainConfig, device: torch.device) -> dict[str, Any]:
    import torch

    from nmr6d.checkpoint import (
        CHECKPOINT_FORMAT,
        CHECKPOINT_NAME,
        CHECKPOINT_VERSION,
        atomic_torch_save,
        image_ids_record,
        load_checkpoint,
    )
    from nmr6d.detector import PAPER_INIT_WEIGHTS, DetectorLoss, DualHeadsDetector, TrainModule
    from nmr6d.progress import progress_bar

    out = Path(cfg.out)
    ws = int(cfg.world_size)
    dcfg = cfg.detector_config()
    ds = load_kaggle(cfg.data)
    ids = _train_ids(ds, cfg)
    gb = cfg.batch_size * ws
    if len(ids) < gb:
        raise ValueError(f"{cfg.data}: {len(ids)} training images is fewer than one global "
                         f"batch ({cfg.batch_size} x {ws} processes)")
    steps_per_epoch = len(ids) // gb
    total = steps_per_epoch * cfg.epochs
    if cfg.max_steps is not None:
        total = min(total, int(cfg.max_steps))

    torch.manual_seed(cfg.seed)
    model = DualHeadsDetector(dcfg)
    loss = DetectorLoss(dcfg, bayesian=cfg.bayesian, init_weights=PAPER_INIT_WEIGHTS,
                        shape_targets=_shape_targets(cfg, ds, ids), shape_weight=cfg.shape_weight)
    dims_of = _dims_targets(cfg)
    module = TrainModule(model, loss).to(device)
    if cfg.channels_last:
        module = module.to(memory_format=torch.channels_last)
    opt = torch.optim.AdamW(_param_groups(module, cfg.weight_decay), lr=cfg.lr)
    step, epoch, it0, history = 0, 0, 0, []
    ck_path = out / CHECKPOINT_NAME
    if ck_path.exists() and not cfg.restart:
        ck = load_checkpoint(ck_path)
        _check_resume(ck, cfg, dcfg, ck_path)
        module.load_state_dict({**{f"model.{k}": v for k, v in ck["model"].items()},
                                **{f"loss.{k}": v for k, v in ck["loss"].items()}})
        opt.load_state_dict(ck["optimizer"])
        step, epoch, it0 = int(ck["step"]), int(ck["epoch"]), int(ck["iteration"])
        history = list(ck.get("history", []))
    train_mod: torch.nn.Module = module
    if ws > 1:
        train_mod = torch.nn.parallel.DistributedDataParallel(
            module, device_ids=[device.index] if device.type == "cuda" else None)
    module.train()

    from nmr6d.resolution import INPUT_KEY, input_record

    resolution = input_record(dcfg, ds.intrinsics())  # what the network sees per full-res px

    def save(epoch_: int, it_: int) -> None:
        if rank != 0:
            return
        atomic_torch_save({
            "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
            "config": dcfg.to_dict(), "train_config": _cfg_dict(cfg), INPUT_KEY: resolution,
            "data_ids": image_ids_record(ds.image_ids),  # predict --split checks the folder
            "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
            "loss": {k: v.detach().cpu() for k, v in loss.state_dict().items()},
            "optimizer": opt.state_dict(), "step": step, "epoch": epoch_, "iteration": it_,
            "history": history}, ck_path)
        write_logs(out, history)

    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    stop_at = total if cfg.stop_after is None else min(total, int(cfg.stop_after))
    bar = progress_bar(stop_at, "train", unit="step", initial=min(step, stop_at),
                       enabled=cfg.progress and rank == 0)
    t_start = time.perf_counter()
    steps_run = 0
    mf = torch.channels_last if cfg.channels_last else torch.contiguous_format

    def load_batch(perm: np.ndarray, it: int) -> tuple[torch.Tensor, list[Targets]]:
        sel = perm[it * gb + rank * cfg.batch_size: it * gb + (rank + 1) * cfg.batch_size]
        return collate([load_sample(ds, ids[j], dcfg, cfg.min_pixels, dims_of) for j in sel])

    pool = ThreadPoolExecutor(max_workers=1)  # loads the next batch while this one trains
    try:
        while epoch < cfg.epochs and step < stop_at:
            perm = np.random.default_rng([cfg.seed, epoch]).permutation(len(ids))
            fut = pool.submit(load_batch, perm, it0) if it0 < steps_per_epoch else None
            for it in range(it0, steps_per_epoch):
                if step >= stop_at:
                    break
                t0 = time.perf_counter()
                images, targets = fut.result()
                more = it + 1 < steps_per_epoch and step + 1 < stop_at
                fut = pool.submit(load_batch, perm, it + 1) if more else None
                images = images.to(device).contiguous(memory_format=mf)
                targets = [_targets_to(t, device) for t in targets]
                lr = _lr_at(step, total, cfg)
                for g in opt.param_groups:
                    g["lr"] = lr
                gen = torch.Generator().manual_seed(int(cfg.seed) * 1_000_003 + step * 64
                                                    + rank)
                res = train_mod(images, targets, gen)
                opt.zero_grad(set_to_none=True)
                res.total.backward()
                if cfg.grad_clip:
                    torch.nn.utils.clip_grad_norm_(module.parameters(), cfg.grad_clip)
                opt.step()
                step += 1
                steps_run += 1
                dt = time.perf_counter() - t0
                row = {"step": step, "epoch": epoch, "lr": lr, **res.parts, "step_s": dt}
                if not all(math.isfinite(v) for v in res.parts.values()):
                    raise FloatingPointError(f"non-finite loss at step {step}: {res.parts}")
                history.append(row)
                bar.update(1)
                bar.set_postfix(loss=f"{res.parts['loss']:.3f}",
                                w_rot=f"{res.parts['w_rot']:.2f}",
                                w_trans=f"{res.parts['w_trans']:.2f}")
                last_in_epoch = it + 1 == steps_per_epoch
                if last_in_epoch or step % cfg.save_every == 0 or step >= stop_at:
                    save(epoch + 1 if last_in_epoch else epoch,
                         0 if last_in_epoch else it + 1)
                elif rank == 0 and step % cfg.log_every == 0:
                    write_logs(out, history)
            else:
                epoch += 1
                it0 = 0
                continue
            break
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    bar.close()
    if steps_run == 0 and rank == 0 and not ck_path.exists():
        save(epoch, it0)
    if cfg.dump_rank_weights:
        torch.save({k: v.detach().cpu() for k, v in module.named_parameters()},
                   out / f"rank{rank}_params.pt")
    elapsed = time.perf_counter() - t_start
    summary = {"steps": step, "steps_run": steps_run, "seconds": elapsed,
               "step_s": elapsed / max(1, steps_run), "checkpoint": str(ck_path)}
    if rank == 0 and cfg.val_fraction > 0 and step >= total:
        val = ds.split(cfg.val_fraction, cfg.seed)[1]
        fsutil.atomic_write_text(out / VAL_IDS_NAME, json.dumps(val.image_ids) + "\n")
        model.eval()
        scores = score_validation(model, val, progress=cfg.progress)
        model.train()
        fsutil.atomic_write_text(out / VAL_METRICS_NAME, json.dumps(scores, indent=1) + "\n")
        summary["val"] = scores
    return summary



def _cfg_dict(cfg: TrainConfig) -> dict[str, Any]:
    return {k: v for k, v in asdict(cfg).items()}


def rendezvous_file(folder: str | os.PathLike) -> str:
    """The DDP rendezvous file in ``folder``, as an absolute path: in ``file://`` + a relative
    path the first component would be read as a host name and the processes would wait for
    ever."""
    return os.path.join(os.path.abspath(folder), "rendezvous")


def rendezvous_url(init_file: str) -> str:
    """``file://`` URL of an absolute rendezvous file (ValueError for a relative one)."""
    if not os.path.isabs(init_file):
        raise ValueError(f"the rendezvous file must be an absolute path, got {init_file!r}")
    return f"file://{init_file}"


def _spawn_entry(rank: int, cfg: TrainConfig, init_file: str, result_dir: str) -> None:
    res = _worker(rank, cfg, init_file)
    if rank == 0:
        Path(result_dir, "summary.json").write_text(json.dumps(res))


def train(cfg: TrainConfig) -> dict[str, Any]:
    """Train (or resume) per ``cfg``; returns {steps, steps_run, seconds, step_s, checkpoint}.

    With ``cfg.world_size > 1`` spawns that many local processes (see the module docs).
    """
    if cfg.epochs < 1:
        raise ValueError(f"epochs must be >= 1, got {cfg.epochs}")
    if cfg.batch_size < 1 or cfg.world_size < 1:
        raise ValueError("batch_size and world_size must be >= 1")
    if cfg.soft_labels is not None and not (math.isfinite(cfg.soft_labels)
                                            and cfg.soft_labels > 0):
        raise ValueError(f"soft_labels (--soft-labels) must be a positive temperature, got "
                         f"{cfg.soft_labels!r}")
    cfg.detector_config()  # a bad preset / scale / crop fails before any work
    check_torch_device(cfg.device, int(cfg.world_size))  # before any work
    out = Path(cfg.out)
    # checked and marked before any work; the checkpoint's own settings decide a resume
    from nmr6d.checkpoint import CHECKPOINT_NAME

    outdir.claim(out, None, {"data": cfg.data}, command="train",
                 adopt=lambda folder, names: (folder / CHECKPOINT_NAME).is_file())
    if cfg.world_size == 1:
        return _worker(0, cfg, None)
    if cfg.threads is None:  # do not oversubscribe the cores with N processes
        cfg = replace(cfg, threads=max(1, (os.cpu_count() or 1) // int(cfg.world_size)))
    import torch.multiprocessing as mp

    with tempfile.TemporaryDirectory(dir=out, prefix=".ddp_") as tmp:
        init_file = rendezvous_file(tmp)
        mp.spawn(_spawn_entry, args=(cfg, init_file, tmp), nprocs=int(cfg.world_size), join=True)
        return json.loads(Path(tmp, "summary.json").read_text())
