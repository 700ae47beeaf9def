"""Training the identity head on a trained detector (:func:`train_identity`,
``nmr6d train-identity``).

The detector's weights stay frozen: only :class:`nmr6d.detector.identity.IdentityHead`
learns, so every other output of the checkpoint it writes (boxes, masks, rotations,
translations, sizes) is bit for bit the source detector's. Because nothing below the head
changes, its inputs are computed once per car and kept in memory (fp16): the detector runs on
each training image once, its RoIs are the cars' ground-truth boxes jittered ``draws`` times
(as the detector's RoI heads were trained), and the epochs then train the head alone, about a
minute each on two cores for 2,700 images (the memory: about 125 KB per car and draw, 4.4 GB
for the shipped recipe's 34,758, filled in place).

* Split: when the folder is the one the source detector was trained on (its ``data_ids``
  record), the head trains on the same images and holds out the same ones, so the held-out
  scores stay honest; on another folder it trains on all of it.
* Seeded: the head's initial weights, the jitter (per image and draw), the data order and the
  dropout (per epoch) derive from ``seed``. ``OUT/last.pt`` is written after every epoch; a rerun
  with the same settings resumes it (the cache is recomputed, the same bits).
* Output: a detector checkpoint (``identity_head`` on in its model config) that ``predict``
  and ``export_checkpoint`` take like any other, its ``identity_train`` record (settings,
  source, per-epoch log), ``OUT/identity_log.json`` and, with a held-out split, ``OUT/
  val_metrics.json`` (:func:`nmr6d.train.validation.score_validation`, the sub-class included).
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from nmr6d import fsutil, outdir
from nmr6d.data import load_kaggle

from .config import VAL_IDS_NAME, VAL_METRICS_NAME
from .loop import warmup_cosine
from .samples import load_sample

if TYPE_CHECKING:
    import torch

    from nmr6d.detector import DualHeadsDetector

IDENTITY_LOG_NAME = "identity_log.json"


@dataclass
class IdentityConfig:
    """Settings of one identity-head run (stored in its checkpoint).

    detector: the source checkpoint (file or folder); data: Kaggle-format folder with instance
    masks; out: the new checkpoint's folder; epochs: passes over the cached cars; seed: the
    head's weights, jitter, order, dropout; draws: jittered boxes per car; batch_size: cars per
    step; lr / weight_decay / warmup (steps): AdamW, linear warm-up then cosine decay to 2 %;
    min_pixels: smallest visible car trained on (data px); threads: torch threads (None:
    torch's); progress: tqdm bars; restart: ignore an existing ``OUT/last.pt``; stop_after:
    stop (and save) after this many epochs in all without changing the schedule (a run in
    parts; not a resume key).
    """

    detector: str
    data: str
    out: str
    epochs: int = 10
    seed: int = 0
    draws: int = 2
    batch_size: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-3
    warmup: int = 100
    min_pixels: int = 20
    threads: int | None = None
    progress: bool = True
    restart: bool = False
    stop_after: int | None = None

    #: fields that must match when resuming
    RESUME_KEYS = ("epochs", "seed", "draws", "batch_size", "lr", "weight_decay", "warmup",
                   "min_pixels")


def _lr(step: int, total: int, cfg: IdentityConfig) -> float:
    return warmup_cosine(step, total, cfg.lr, cfg.warmup)


def with_identity_head(src: dict[str, Any]) -> DualHeadsDetector:
    """The source checkpoint's detector with a fresh identity head (``identity_head`` on); its
    own weights loaded and frozen. ValueError when the source already has one."""

    from nmr6d.detector import DetectorConfig, DualHeadsDetector

    cfg = DetectorConfig.from_dict(src["config"])
    if cfg.identity_head:
        raise ValueError("the source detector already has an identity head")
    model = DualHeadsDetector(replace(cfg, identity_head=True))
    res = model.load_state_dict({k: v.float() if v.is_floating_point() else v
                                 for k, v in src["model"].items()}, strict=False)
    new = [k for k in res.missing_keys if not k.startswith("roi_heads.identity.")]
    if new or res.unexpected_keys:
        raise ValueError(f"the source checkpoint's weights do not fit the detector (missing "
                         f"{new[:3]}, unexpected {res.unexpected_keys[:3]})")
    for name, p in model.named_parameters():
        p.requires_grad_(name.startswith("roi_heads.identity."))
    model.eval()
    assert model.roi_heads.identity is not None
    model.roi_heads.identity.train()
    return model


@dataclass
class IdentityCache:
    """The identity head's inputs for every cached car and draw: RoI features (n, C, M, M) and
    mask logits (n, M, M) in fp16, the 6-DoF head's FC features (n, pose_fc) fp16, box
    features (n, 6) and labels (n,)."""

    feats: torch.Tensor
    masks: torch.Tensor
    pose_h: torch.Tensor
    box: torch.Tensor
    labels: torch.Tensor

    def __len__(self) -> int:
        return int(self.labels.shape[0])

    def batch(self, idx: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return (self.feats[idx].float(), self.masks[idx].float(), self.pose_h[idx].float(),
                self.box[idx])


def build_cache(model: DualHeadsDetector, ds: Any, ids: list[str], cfg: IdentityConfig
                ) -> IdentityCache:
    """Run the frozen detector on each image of ``ids`` once and cache the identity head's
    inputs for its cars' ground-truth boxes, jittered ``cfg.draws`` times (the jitter of
    image k, draw d seeded by (seed, k, d))."""
    import torch

    from nmr6d.detector import jitter_boxes, rois_from_boxes
    from nmr6d.detector.identity import identity_features
    from nmr6d.progress import progress_bar

    rh = model.roi_heads
    dcfg = model.cfg
    # filled in place (no concatenation at the end, which would need the memory twice); the
    # labelled cars bound the rows, those under min_pixels are left out
    cap = sum(len(ds.labels[i]) for i in ids) * int(cfg.draws)
    M, C = dcfg.mask_size, dcfg.fpn_channels + dcfg.widths[0]
    cache = IdentityCache(torch.empty((cap, C, M, M), dtype=torch.float16),
                          torch.empty((cap, M, M), dtype=torch.float16),
                          torch.empty((cap, dcfg.pose_fc), dtype=torch.float16),
                          torch.empty((cap, 6)), torch.empty((cap,), dtype=torch.long))
    n = 0
    bar = progress_bar(len(ids), "identity cache", unit="image", enabled=cfg.progress)
    with torch.no_grad():
        for k, iid in enumerate(ids):
            s = load_sample(ds, iid, dcfg, cfg.min_pixels)
            bar.update(1)
            if len(s.targets.boxes) == 0:
                continue
            dense = model(s.image[None])
            for d in range(cfg.draws):
                gen = torch.Generator().manual_seed(int(cfg.seed) * 1_000_003 + k * 16 + d)
                b = jitter_boxes(s.targets.boxes.float(), gen)
                rois = rois_from_boxes([b])
                mask, h, _, bf = rh.shared(dense, rois, s.targets.K[None].expand(len(b), 4))
                sl = slice(n, n + len(b))
                n += len(b)
                cache.feats[sl] = identity_features(dense.p2, dense.c1, rois, dcfg, dense.stride)
                cache.masks[sl] = mask
                cache.pose_h[sl] = h
                cache.box[sl] = bf
                cache.labels[sl] = s.targets.model_ids.long()
    bar.close()
    if n == 0:
        raise ValueError(f"{ds.root}: no car with at least {cfg.min_pixels} visible pixels to "
                         "train the identity head on")
    return IdentityCache(*(getattr(cache, f.name)[:n] for f in fields(IdentityCache)))


def weights_digest(state: dict[str, Any]) -> str:
    """SHA-256 of a state dict's names and values (as fp32: an fp16 export of the same weights
    digests alike), what a resume checks the source detector by."""
    h = hashlib.sha256()
    for k in sorted(state):
        v = state[k]
        h.update(k.encode())
        h.update((v.float() if v.is_floating_point() else v).cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _split(ds: Any, src: dict[str, Any]) -> tuple[list[str], list[str]]:
    """(train ids, held-out ids): the source detector's split on its own folder, else all."""
    from nmr6d.checkpoint import image_ids_record

    tc = src.get("train_config", {})
    vf = float(tc.get("val_fraction", 0.0) or 0.0)
    if vf > 0 and src.get("data_ids") == image_ids_record(ds.image_ids):
        tr, va = ds.split(vf, int(tc.get("seed", 0)))
        return list(tr.image_ids), list(va.image_ids)
    return list(ds.image_ids), []


def train_identity(cfg: IdentityConfig) -> dict[str, Any]:
    """Train an identity head on ``cfg.detector``'s frozen detector (module docs); returns
    {epochs, cars, seconds, checkpoint, val?}."""
    import torch
    import torch.nn.functional as F

    from nmr6d.checkpoint import (
        CHECKPOINT_NAME,
        atomic_torch_save,
        image_ids_record,
        load_checkpoint,
    )
    from nmr6d.progress import progress_bar

    if cfg.epochs < 1 or cfg.draws < 1 or cfg.batch_size < 1:
        raise ValueError("epochs, draws and batch_size must be >= 1")
    out = Path(cfg.out)
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    # the inputs are read and checked before the output folder is claimed (a bad one leaves
    # no folder behind)
    src = load_checkpoint(cfg.detector)
    torch.manual_seed(cfg.seed)
    try:
        model = with_identity_head(src)
    except ValueError as e:  # the message names the file
        raise ValueError(f"{cfg.detector}: {e}") from None
    ds = load_kaggle(cfg.data)
    outdir.claim(out, None, {"data": cfg.data, "detector": cfg.detector},
                 command="train-identity",
                 adopt=lambda folder, names: (folder / CHECKPOINT_NAME).is_file())
    head = model.roi_heads.identity
    assert head is not None
    opt = torch.optim.AdamW(head.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    ck_path = out / CHECKPOINT_NAME
    epoch, history = 0, []
    inputs = {"source_weights": weights_digest(src["model"]),
              "data_ids": image_ids_record(ds.image_ids)}
    if ck_path.exists() and not cfg.restart:
        ck = load_checkpoint(ck_path)
        rec = ck.get("identity_train", {})
        old = rec.get("config", {})
        diff = [f"{k} {old.get(k)!r} -> {getattr(cfg, k)!r}" for k in IdentityConfig.RESUME_KEYS
                if old.get(k) != getattr(cfg, k)]
        diff += [{"source_weights": "another --detector (its weights differ)",
                  "data_ids": "another --data (its images differ)"}[k]
                 for k, v in inputs.items() if rec.get(k) != v]
        if diff:
            raise ValueError(f"{ck_path}: cannot resume, made with other settings "
                             f"({'; '.join(diff)}); use the same ones, another --out or "
                             "--restart")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(rec["optimizer"])
        epoch = int(rec["epoch"])
        history = list(rec["history"])
    train_ids, val_ids = _split(ds, src)
    t0 = time.perf_counter()
    stop = cfg.epochs if cfg.stop_after is None else min(cfg.epochs, int(cfg.stop_after))
    cache = build_cache(model, ds, train_ids, cfg) if epoch < stop else None
    n = 0 if cache is None else len(cache)
    steps_per_epoch = max(1, n // cfg.batch_size)
    total = steps_per_epoch * cfg.epochs

    def save() -> None:
        keep = {k: src[k] for k in ("format", "version", "train_config", "data_ids", "input",
                                    "step", "epoch", "iteration") if k in src}
        atomic_torch_save({
            **keep, "config": model.cfg.to_dict(),
            "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
            "identity_train": {"config": asdict(cfg), "source": str(cfg.detector), **inputs,
                               "epoch": epoch, "history": history,
                               "optimizer": opt.state_dict()}}, ck_path)
        fsutil.atomic_write_text(out / IDENTITY_LOG_NAME, json.dumps(history, indent=1) + "\n")

    out.mkdir(parents=True, exist_ok=True)
    bar = progress_bar(total, "identity", unit="step", initial=epoch * steps_per_epoch,
                       enabled=cfg.progress)
    while cache is not None and epoch < stop:
        torch.manual_seed(int(cfg.seed) * 1_000_003 + 7919 * (epoch + 1))  # dropout
        perm = torch.from_numpy(np.random.default_rng([cfg.seed, epoch]).permutation(n))
        head.train()
        te, loss_sum, right = time.perf_counter(), 0.0, 0
        for it in range(steps_per_epoch):
            step = epoch * steps_per_epoch + it
            for g in opt.param_groups:
                g["lr"] = _lr(step, total, cfg)
            idx = perm[it * cfg.batch_size:(it + 1) * cfg.batch_size]
            logits = head(*cache.batch(idx))
            y = cache.labels[idx]
            loss = F.cross_entropy(logits, y)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            lv = float(loss.detach())
            if not math.isfinite(lv):
                raise FloatingPointError(f"non-finite identity loss at epoch {epoch}, step {it}")
            loss_sum += lv
            right += int((logits.detach().argmax(-1) == y).sum())
            bar.update(1)
        epoch += 1
        history.append({"epoch": epoch, "loss": loss_sum / steps_per_epoch,
                        "train_top1": right / (steps_per_epoch * cfg.batch_size),
                        "lr_end": _lr(epoch * steps_per_epoch - 1, total, cfg),
                        "seconds": time.perf_counter() - te})
        save()
    bar.close()
    if not ck_path.exists():
        save()
    summary: dict[str, Any] = {"epochs": epoch, "cars": n, "seconds": time.perf_counter() - t0,
                               "checkpoint": str(ck_path)}
    if val_ids and epoch >= cfg.epochs:
        from nmr6d.train.validation import score_validation

        model.eval()
        val = ds.subset(val_ids)
        fsutil.atomic_write_text(out / VAL_IDS_NAME, json.dumps(val.image_ids) + "\n")
        scores = score_validation(model, val, progress=cfg.progress)
        fsutil.atomic_write_text(out / VAL_METRICS_NAME, json.dumps(scores, indent=1) + "\n")
        summary["val"] = scores
    return summary
