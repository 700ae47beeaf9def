"""Train the Dual Heads Base Model: ``nmr6d train --data DIR --out CKPT --epochs E --seed S``.

What it does
------------
* Data: a Kaggle-format folder (:class:`nmr6d.data.KaggleDataset`) that has per-image instance
  masks (``train_instances/<id>.png``, written by ``nmr6d synth``): the masks give the visible
  boxes and the mask targets. Cars with fewer than ``min_pixels`` visible pixels (data
  resolution) are not trained on; their boxes and the ignore masks are "don't care" for the
  heatmap. ``--val-fraction F`` holds out a seeded split (``KaggleDataset.split(F, seed)``) and
  trains on the rest; at the end of training the held-out images are scored (box recall at IoU
  0.5, median mask IoU, median rotation error, A3DP-Rel; :func:`score_validation`) into
  ``CKPT/val_metrics.json``, and ``CKPT/val_ids.json`` lists them (``nmr6d predict --split val``
  runs on exactly those).
* Input: ``--input-scale`` (network px per data px) and ``--crop-top`` (fraction of the rows
  cut at the top) override the model preset's; they are saved in the checkpoint's model
  config, so ``predict`` uses what training used.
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
* Logs (``CKPT/``): ``weights.csv`` / ``weights.json``, one row per step: step, epoch, lr, the
  loss parts, and the Bayesian weights ``w_k = exp(-s_k) = 1 / sigma_k^2`` of shape / rot /
  trans; ``weights.png``: those weights against the step (the paper's Fig. 3).
* Distributed: ``--world-size N`` spawns N local processes (``torch.multiprocessing``) joined by
  ``torch.distributed`` (gloo on the CPU, nccl on CUDA) through a ``file://`` rendezvous in the
  checkpoint folder; the model is wrapped in ``DistributedDataParallel`` (gradients averaged).
  Each step takes ``N x batch_size`` images; rank r uses its ``batch_size`` slice. Rank 0 writes
  the checkpoints and logs.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import tempfile
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from nmr6d import fsutil, outdir
from nmr6d.data import KaggleDataset, load_kaggle
from nmr6d.devices import check_torch_device
from nmr6d.errors import DefaultsHelpFormatter
from nmr6d.geometry import euler_to_quat

# torch, the detector and the checkpoints load where there is work (``train --help`` stays light)
if TYPE_CHECKING:
    import torch

    from nmr6d.detector import DetectorConfig, DualHeadsDetector, InputTransform, Targets

_CHECKPOINT_NAMES = ("CHECKPOINT_NAME", "CheckpointError", "atomic_torch_save",
                     "export_checkpoint", "load_checkpoint", "load_detector")


def __getattr__(name: str) -> Any:
    """``nmr6d.train.load_checkpoint`` and the other checkpoint names, from nmr6d.checkpoint."""
    if name in _CHECKPOINT_NAMES:
        from nmr6d import checkpoint

        return getattr(checkpoint, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

VAL_IDS_NAME = "val_ids.json"
VAL_METRICS_NAME = "val_metrics.json"
LOG_FIELDS = ("step", "epoch", "lr", "loss", "heatmap", "size", "offset", "mask", "shape", "rot",
              "trans", "w_shape", "w_rot", "w_trans", "n_rois", "step_s")


@dataclass
class TrainConfig:
    """Settings of one training run (stored in the checkpoint).

    data: Kaggle-format folder with instance masks; out: checkpoint folder; epochs: passes over
    the training images; seed: everything random; batch_size: images per process and step;
    lr / weight_decay / warmup (steps) / grad_clip: the optimiser; bayesian: learn the
    log-variances (False: fixed weights 1, 8, 2, "w/o BWL"); val_fraction: held-out split not
    trained on; min_pixels: smallest visible car (data px) trained on; max_steps: stop (and
    save) after this many steps in total (None: all epochs); save_every / log_every: steps
    between checkpoints / log writes; world_size: processes; threads: torch threads per process
    (None: leave torch's default); model: "base" or "tiny" (:meth:`DetectorConfig.tiny`);
    device: "cpu" or "cuda"; channels_last: NHWC memory format (about 8 % faster on the
    CPU); progress: tqdm bar; dump_rank_weights: every rank writes its final
    parameters to ``out/rank<r>_params.pt`` (a testing aid for the DDP check);
    input_scale / crop_top: override the preset's ``DetectorConfig.input_scale`` /
    ``crop_top_frac`` (None: keep); stop_after: stop (and save) after this many steps in
    total without changing the schedule (a run in parts; not a resume key); soft_labels: when
    set, the sub-class loss takes soft labels from the data folder's similarity matrix at this
    temperature (:func:`nmr6d.similarity.soft_labels`; None: one-hot labels).
    """

    data: str
    out: str
    epochs: int = 1
    seed: int = 0
    batch_size: int = 4
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup: int = 50
    grad_clip: float = 10.0
    bayesian: bool = True
    val_fraction: float = 0.0
    min_pixels: int = 20
    max_steps: int | None = None
    save_every: int = 200
    log_every: int = 20
    world_size: int = 1
    threads: int | None = None
    model: str = "base"
    device: str = "cpu"
    channels_last: bool = True
    progress: bool = True
    dump_rank_weights: bool = False
    restart: bool = False
    input_scale: float | None = None
    crop_top: float | None = None
    stop_after: int | None = None
    soft_labels: float | None = None

    #: fields that must match when resuming (the schedule included)
    RESUME_KEYS = ("seed", "batch_size", "world_size", "epochs", "lr", "max_steps",
                   "weight_decay", "warmup", "bayesian", "val_fraction", "min_pixels",
                   "grad_clip", "soft_labels")

    def detector_config(self) -> DetectorConfig:
        """The preset with this run's input scale / crop."""
        cfg = detector_config_for(self.model)
        if self.input_scale is not None:
            cfg = replace(cfg, input_scale=float(self.input_scale))
        if self.crop_top is not None:
            cfg = replace(cfg, crop_top_frac=float(self.crop_top))
        return cfg


def detector_config_for(name: str) -> DetectorConfig:
    """The model preset ``name``: "base" (the default: ~1.7 M parameters, widths 16-128) or
    "tiny" (:meth:`DetectorConfig.tiny`: a few thousand parameters for tests and smoke runs;
    it learns little)."""
    from nmr6d.detector import DetectorConfig

    if name == "base":
        return DetectorConfig()
    if name == "tiny":
        return DetectorConfig.tiny()
    raise ValueError(f"unknown model preset {name!r} (expected 'base' or 'tiny')")


# --------------------------------------------------------------------------------------------
# Samples
# --------------------------------------------------------------------------------------------


@dataclass
class Sample:
    """One training image at network resolution: uint8 (3, Hp, Wp) input, its targets, the
    input transform and the data-resolution visible pixel count of each target car."""

    image_id: str
    image: torch.Tensor
    targets: Targets
    transform: InputTransform
    visible_pixels: np.ndarray


def load_sample(ds: KaggleDataset, image_id: str, cfg: DetectorConfig,
                min_pixels: int = 20) -> Sample:
    """Image, instance masks and labels of ``image_id`` -> a :class:`Sample`.

    Raises FileNotFoundError naming the instance PNG when the folder has none (training needs
    the per-car masks of a synthetic set).
    """
    import torch

    from nmr6d.detector import Targets, net_intrinsics, prepare_array, prepare_image

    img = ds.load_image(image_id)
    H, W = img.shape[:2]
    x, tf = prepare_image(img, cfg)
    K = net_intrinsics(ds.intrinsics((W, H)), tf)
    inst = ds.instance_mask(image_id)
    if inst is None:
        raise FileNotFoundError(f"{ds.instance_path(image_id)}: instance mask not found "
                                "(training needs train_instances/<id>.png: run nmr6d prepare "
                                f"--data {ds.root})")
    if inst.shape != (H, W):
        raise ValueError(f"{ds.instance_path(image_id)}: size {inst.shape[::-1]} differs from "
                         f"the image's {W}x{H}")
    ign = ds.ignore_mask(image_id)
    ign = np.zeros((H, W), bool) if ign is None else ign
    inst_n = prepare_array(inst, tf, nearest=True)
    ign_n = prepare_array(ign.astype(np.uint8), tf, nearest=True).astype(bool)
    ign_n[tf.height:, :] = True
    ign_n[:, tf.width:] = True
    cars = ds.labels[image_id]
    counts = np.bincount(inst.ravel(), minlength=len(cars) + 1)
    boxes, ids, quats, ts, masks, vis = [], [], [], [], [], []
    for k, car in enumerate(cars, 1):
        m = inst_n == k
        ys, xs = np.nonzero(m)
        if counts[k] < min_pixels or len(ys) == 0:
            if len(ys):
                ign_n[ys.min():ys.max() + 1, xs.min():xs.max() + 1] = True
            continue
        boxes.append([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
        ids.append(int(car.model_id))
        quats.append(euler_to_quat(car.angles))
        ts.append(car.translation)
        masks.append(m)
        vis.append(int(counts[k]))
    n = len(boxes)
    hp, wp = inst_n.shape
    tg = Targets(
        boxes=torch.tensor(np.array(boxes, dtype=np.float32).reshape(n, 4)),
        model_ids=torch.tensor(ids, dtype=torch.long),
        quats=torch.tensor(np.array(quats, dtype=np.float32).reshape(n, 4)),
        t=torch.tensor(np.array(ts, dtype=np.float32).reshape(n, 3)),
        masks=torch.from_numpy(np.array(masks, dtype=bool).reshape(n, hp, wp)),
        ignore=torch.from_numpy(ign_n),
        K=torch.tensor([K.fx, K.fy, K.cx, K.cy], dtype=torch.float32))
    return Sample(image_id, x, tg, tf, np.array(vis, dtype=np.int64))


def collate(samples: Sequence[Sample]) -> tuple[torch.Tensor, list[Targets]]:
    """Stack same-size samples -> (uint8 (B, 3, Hp, Wp), targets)."""
    import torch

    shapes = {tuple(s.image.shape) for s in samples}
    if len(shapes) != 1:
        raise ValueError(f"images of one batch must share their size, got {sorted(shapes)}")
    return torch.stack([s.image for s in samples]), [s.targets for s in samples]


def _targets_to(t: Targets, device: torch.device) -> Targets:
    from nmr6d.detector import Targets

    return Targets(*(getattr(t, f.name).to(device) for f in fields(Targets)))


# --------------------------------------------------------------------------------------------
# Logs and the weight plot
# --------------------------------------------------------------------------------------------


def write_logs(folder: str | os.PathLike, history: Sequence[dict[str, float]]) -> None:
    """Write ``weights.csv``, ``weights.json`` and ``weights.png`` (atomic) from the history."""
    folder = Path(folder)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(LOG_FIELDS)
    for row in history:
        w.writerow([repr(row[k]) if isinstance(row.get(k), float) else row.get(k, "")
                    for k in LOG_FIELDS])
    fsutil.atomic_write_text(folder / "weights.csv", buf.getvalue(), fsync=False)
    fsutil.atomic_write_text(folder / "weights.json", json.dumps(list(history)) + "\n",
                             fsync=False)
    fsutil.atomic_write_image(folder / "weights.png", plot_weights(history), fsync=False)


def plot_weights(history: Sequence[dict[str, float]], width: int = 720,
                 height: int = 420) -> np.ndarray:
    """BGR uint8 plot of the Bayesian weights 1 / sigma^2 (shape, rot, trans) against the step
    (the paper's Fig. 3), drawn with cv2 (axes, ticks, legend)."""
    img = np.full((height, width, 3), 255, np.uint8)
    L, R, T, B = 60, 20, 30, 45
    cv2.rectangle(img, (L, T), (width - R, height - B), (0, 0, 0), 1)
    cv2.putText(img, "Bayesian loss weights 1/sigma^2", (L, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "step", (width // 2 - 15, height - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                (0, 0, 0), 1, cv2.LINE_AA)
    if not history:
        return img
    steps = np.array([r["step"] for r in history], dtype=np.float64)
    series = [("shape", "w_shape", (200, 60, 30)), ("rot", "w_rot", (40, 40, 210)),
              ("trans", "w_trans", (30, 150, 30))]
    ys = np.array([[r[k] for r in history] for _, k, _ in series], dtype=np.float64)
    x0, x1 = float(steps.min()), float(max(steps.max(), steps.min() + 1))
    y0, y1 = 0.0, float(np.nanmax(ys)) * 1.1 + 1e-9

    def px(s: np.ndarray, v: np.ndarray) -> np.ndarray:
        u = L + (s - x0) / (x1 - x0) * (width - L - R)
        w = height - B - (v - y0) / (y1 - y0) * (height - T - B)
        return np.stack([u, w], -1).round().astype(np.int32)

    for k in range(6):  # ticks
        v = y0 + (y1 - y0) * k / 5
        p = px(np.array([x0]), np.array([v]))[0]
        cv2.line(img, (L - 4, int(p[1])), (L, int(p[1])), (0, 0, 0), 1)
        cv2.putText(img, f"{v:.3g}", (4, int(p[1]) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.38,
                    (0, 0, 0), 1, cv2.LINE_AA)
        s = x0 + (x1 - x0) * k / 5
        q = px(np.array([s]), np.array([y0]))[0]
        cv2.line(img, (int(q[0]), height - B), (int(q[0]), height - B + 4), (0, 0, 0), 1)
        cv2.putText(img, f"{s:.0f}", (int(q[0]) - 12, height - B + 16), cv2.FONT_HERSHEY_SIMPLEX,
                    0.38, (0, 0, 0), 1, cv2.LINE_AA)
    for j, (name, _, col) in enumerate(series):
        pts = px(steps, ys[j])
        cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, col, 2, cv2.LINE_AA)
        ly = T + 18 + 18 * j
        cv2.line(img, (width - R - 150, ly), (width - R - 120, ly), col, 2)
        cv2.putText(img, f"{name} ({ys[j, -1]:.3g})", (width - R - 115, ly + 4),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    return img


# --------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------


def _lr_at(step: int, total: int, cfg: TrainConfig) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    p = min(1.0, (step - cfg.warmup) / max(1, total - cfg.warmup))
    return cfg.lr * (0.02 + 0.98 * 0.5 * (1.0 + math.cos(math.pi * p)))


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
                        shape_targets=_shape_targets(cfg, ds, ids))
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
        return collate([load_sample(ds, ids[j], dcfg, cfg.min_pixels) for j in sel])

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


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU matrix of boxes a (n, 4) and b (m, 4), (u0, v0, u1, v1) px."""
    a, b = a.reshape(-1, 4)[:, None], b.reshape(-1, 4)[None]
    iw = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0, None)
    ih = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0, None)
    inter = iw * ih
    area_a = (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1])
    area_b = (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
    return inter / np.maximum(area_a + area_b - inter, 1e-9)


def instance_boxes(inst: np.ndarray, n_cars: int) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth boxes (n, 4) (u0, v0, u1, v1) px, float64, of the cars ``1..n_cars`` of an
    instance image (the tight box of ``inst == k``; zeros for a car with no pixel) and their
    visible pixel counts (n,)."""
    boxes, px = [], []
    for k in range(1, n_cars + 1):
        ys, xs = np.nonzero(inst == k)
        px.append(len(ys))
        boxes.append([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1] if len(ys) else
                     [0, 0, 0, 0])
    return np.array(boxes, dtype=np.float64).reshape(-1, 4), np.array(px)


def score_validation(model: DualHeadsDetector, ds: KaggleDataset, min_pixels: int = 200,
                     progress: bool = False) -> dict[str, Any]:
    """Score the detector on the images of ``ds`` (with instance masks).

    Detections (the model's score threshold) are matched greedily by score to ground-truth
    boxes (tight boxes of the instance masks) at box IoU >= 0.5. Reported: ``box_recall`` of
    cars with more than ``min_pixels`` visible pixels (data resolution), ``precision``,
    ``median_mask_iou`` and ``median_rot_err_deg`` (geodesic angle between the rotations) of
    the matched such cars, and ``a3dp_rel`` (:func:`nmr6d.metrics.evaluate_rel` mAP over all
    detections and labelled cars), plus the counts.
    """
    from nmr6d.detections import to_submission
    from nmr6d.geometry import euler_to_matrix, quat_to_matrix, rotation_angle_deg
    from nmr6d.metrics import evaluate_rel
    from nmr6d.predict import predict_dataset

    res = predict_dataset(model, ds, progress=progress)
    n_elig = n_hit = n_det = n_det_hit = 0
    mask_iou: list[float] = []
    rot_err: list[float] = []
    for iid, r in res.items():
        inst = ds.instance_mask(iid)
        cars = ds.labels[iid]
        if inst is None:
            raise FileNotFoundError(f"{ds.instance_path(iid)}: instance mask not found")
        boxes, px = instance_boxes(inst, len(cars))
        elig = px > min_pixels
        n_elig += int(elig.sum())
        n_det += len(r.detections)
        hit = np.zeros(len(cars), bool)
        if r.detections and cars:
            iou = box_iou(np.array([d.box for d in r.detections]), boxes)
            for i, d in enumerate(r.detections):
                cand = np.where(hit, -1.0, iou[i])
                j = int(np.argmax(cand))
                if cand[j] < 0.5:
                    continue
                hit[j] = True
                if elig[j]:
                    pm, gm = d.full_mask(r.width, r.height), inst == j + 1
                    mask_iou.append(float((pm & gm).sum() / max(1, (pm | gm).sum())))
                    rot_err.append(float(rotation_angle_deg(
                        quat_to_matrix(d.quat), euler_to_matrix(cars[j].angles))))
        n_hit += int((hit & elig).sum())
        n_det_hit += int(hit.sum())
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        rel = evaluate_rel({i: ds.labels[i] for i in res}, to_submission(res))

    def med(x: list[float]) -> float | None:
        return float(np.median(x)) if x else None

    return {"images": len(res), "eligible_cars": n_elig, "detections": n_det,
            "box_recall": n_hit / n_elig if n_elig else None,
            "precision": n_det_hit / n_det if n_det else None,
            "median_mask_iou": med(mask_iou), "median_rot_err_deg": med(rot_err),
            "a3dp_rel": float(rel.map), "min_pixels": min_pixels}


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


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    from nmr6d.cliargs import (
        add_progress,
        nonneg_int,
        open_fraction,
        positive_float,
        positive_int,
    )

    p.add_argument("--data", required=True,
                   help="Kaggle-format folder with train_instances/ (nmr6d synth, or nmr6d "
                        "prepare for a real download)")
    p.add_argument("--out", required=True, help="checkpoint folder (a rerun resumes it)")
    p.add_argument("--epochs", type=positive_int, default=1, help="passes over the training images")
    p.add_argument("--seed", type=nonneg_int, default=0, help="seed of weights, data order, jitter")
    p.add_argument("--batch-size", type=positive_int, default=4, help="images per process and step")
    p.add_argument("--lr", type=positive_float, default=1e-3, help="peak learning rate (AdamW)")
    p.add_argument("--val-fraction", type=open_fraction, default=0.0,
                   help="hold out this seeded fraction of the images; scored at the end into "
                        "OUT/val_metrics.json")
    p.add_argument("--fixed-weights", action="store_true",
                   help="fixed loss weights 1, 8, 2 instead of the Bayesian ones (w/o BWL)")
    p.add_argument("--max-steps", type=positive_int, default=None,
                   help="train this many steps at most: shortens the lr schedule (default: "
                        "all epochs)")
    p.add_argument("--input-scale", type=positive_float, default=None,
                   help="network px per data-image px (default: the preset's, 1.0; e.g. 0.25 "
                        "for full-resolution 3384x2710 frames)")
    p.add_argument("--crop-top", type=open_fraction, default=None,
                   help="fraction of the image rows cut at the top (default: the preset's, "
                        "1480/2710 as the paper)")
    p.add_argument("--save-every", type=positive_int, default=200, help="steps between checkpoints")
    p.add_argument("--world-size", type=positive_int, default=1,
                   help="local processes for DistributedDataParallel")
    p.add_argument("--threads", type=positive_int, default=None,
                   help="torch threads per process (default: torch's)")
    p.add_argument("--model", choices=("base", "tiny"), default="base",
                   help="model preset: base (~1.7 M parameters) or tiny (tests and smoke runs; "
                        "learns little)")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                   help="torch device (cuda: checked before any work)")
    p.add_argument("--restart", action="store_true", help="ignore an existing checkpoint")
    add_progress(p)
    p.add_argument("--soft-labels", type=positive_float, default=None, metavar="TAU",
                   help="sub-class soft labels from the data's similarity matrix at "
                        "temperature TAU (e.g. 0.02; default: one-hot labels)")


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    return TrainConfig(data=args.data, out=args.out, epochs=args.epochs, seed=args.seed,
                       batch_size=args.batch_size, lr=args.lr, val_fraction=args.val_fraction,
                       bayesian=not args.fixed_weights, max_steps=args.max_steps,
                       save_every=args.save_every, world_size=args.world_size,
                       threads=args.threads, model=args.model, device=args.device,
                       restart=args.restart, progress=args.progress,
                       input_scale=args.input_scale, crop_top=args.crop_top,
                       soft_labels=args.soft_labels)


def _run(args: argparse.Namespace) -> int:
    res = train(config_from_args(args))
    print(json.dumps(res))
    return 0


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``train`` sub-command (sets ``func``)."""
    p = subparsers.add_parser(
        "train", help="train the dual-heads detector on a Kaggle-format folder",
        description="Train the Dual Heads Base Model (CenterNet detector + mask and 6-DoF RoI "
                    "heads, Bayesian loss weighting) on the CPU; resumes from --out/last.pt.",
        formatter_class=DefaultsHelpFormatter)
    add_arguments(p)
    p.set_defaults(func=_run)
    return p


__all__ = [
    "Sample", "TrainConfig", "collate", "detector_config_for", "load_sample",
    "plot_weights", "register", "rendezvous_file", "rendezvous_url", "score_validation",
    "train", "write_logs", *_CHECKPOINT_NAMES,
]
