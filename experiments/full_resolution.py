"""The same synthetic scenes at full resolution (3384 x 2710) and at quarter scale, through
``nmr6d run`` with the shipped detector: do both give the same scores, and what does the
refine stage cost at each?

    python experiments/full_resolution.py [--images 24 --seed 27027 --work /tmp/nmr6d_fullres]

1. ``nmr6d synth --scale 1`` writes the full-resolution set.
2. Its quarter-scale twin is that set downscaled by exactly 4 (:func:`downscale_folder`: the
   frame padded to 3384 x 2712 by repeating its last row, then area-averaged, so u -> u / 4
   exactly; ignore masks the same, instance PNGs by the majority of each 4 x 4 block; labels,
   meta and the full-resolution visible areas unchanged), written as JPEG at quality 100 (the
   least the format changes), and once more at quality 90 (as ``synth`` writes) to show what
   the encoder alone moves. ``nmr6d synth --scale 0.25`` with the
   same seed does not give the same scenes: a distant car visible at one scale and not at the
   other changes the scene's random stream; the script counts how many images it changes
   (``synth_scale_same_labels``).
3. ``nmr6d run --data <set> --ckpt nmr6d/assets/detector_demo.pt`` on each (the CLI, as a user
   runs it), then the table: A3DP-Rel and A3DP-Abs mAP per stage at both scales and their
   relative difference, each stage's seconds per image (its per-image work, as ``nmr6d run``
   reports it; the refine stage's the mean of two runs per scale, in the order full, quarter,
   quarter, full) and the ratio, the CPU and its load (``os.getloadavg``) before and after.

Writes ``experiments/results/full_resolution.md`` and ``.json``. The times are from whatever
else shares the machine; the load is recorded beside them.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from nmr6d import formats  # noqa: E402
from nmr6d.data import CAMERA_FILE, load_kaggle, write_camera_file  # noqa: E402
from nmr6d.geometry import Intrinsics  # noqa: E402
from nmr6d.study.pipeline_bench import cpu_model  # noqa: E402

SHIPPED = ROOT / "nmr6d" / "assets" / "detector_demo.pt"
RESULTS = ROOT / "experiments" / "results"
FACTOR = 4


def _cli(*args: str) -> float:
    """Run ``nmr6d ARGS`` (this checkout) and return its wall seconds; exits on failure."""
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    tic = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "nmr6d.cli", *args], env=env, text=True,
                       capture_output=True)
    if r.returncode != 0:
        sys.exit(f"nmr6d {' '.join(args)} failed ({r.returncode}):\n{r.stderr[-3000:]}")
    return time.perf_counter() - tic


def _shrink(a: np.ndarray, factor: int, majority: bool = False) -> np.ndarray:
    """Downscale (H, W[, C]) by an integer ``factor``: the bottom / right edge repeated up to a
    multiple of it, then area-averaged (or, ``majority``, each block's most common value)."""
    H, W = a.shape[:2]
    ph, pw = -H % factor, -W % factor
    pad = [(0, ph), (0, pw)] + [(0, 0)] * (a.ndim - 2)
    a = np.pad(a, pad, mode="edge")
    h, w = a.shape[0] // factor, a.shape[1] // factor
    if not majority:
        return cv2.resize(a, (w, h), interpolation=cv2.INTER_AREA)
    blocks = a.reshape(h, factor, w, factor).transpose(0, 2, 1, 3).reshape(h, w, -1)
    vals = np.sort(blocks, axis=-1)
    out = np.empty((h, w), a.dtype)
    best = np.zeros((h, w), np.int64)
    for k in range(blocks.shape[-1]):  # the value with the most copies in each block
        cnt = (blocks == vals[..., k:k + 1]).sum(-1)
        take = cnt > best
        out[take], best[take] = vals[..., k][take], cnt[take]
    return out


def downscale_folder(src: Path, dst: Path, factor: int = FACTOR, quality: int = 90) -> None:
    """The Kaggle-format folder ``src`` (synthetic, images of one size) at 1 / ``factor`` of
    its scale in ``dst`` (made; must not exist): images, ignore masks, instance PNGs, camera
    file (intrinsics / factor exactly, size rounded up); labels, car models and meta (poses,
    full-resolution areas) as they are."""
    dst.mkdir(parents=True)
    ds = load_kaggle(src)
    for sub in ("train_images", "train_masks", "train_instances"):
        (dst / sub).mkdir()
    for iid in ds.image_ids:
        rgb = ds.load_image(iid)
        out = _shrink(rgb, factor)
        cv2.imwrite(str(dst / "train_images" / f"{iid}.jpg"),
                    cv2.cvtColor(out, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
        ign = ds.ignore_mask(iid)
        if ign is not None:
            m = _shrink(ign.astype(np.uint8) * 255, factor)
            cv2.imwrite(str(dst / "train_masks" / f"{iid}.jpg"), np.where(m > 127, 255, 0)
                        .astype(np.uint8))
        inst = ds.instance_mask(iid)
        if inst is not None:
            cv2.imwrite(str(dst / "train_instances" / f"{iid}.png"),
                        _shrink(inst, factor, majority=True))
    K0 = ds.intrinsics()
    K = K0.scaled(1.0 / factor)
    K = Intrinsics(K.fx, K.fy, K.cx, K.cy, -(-K0.width // factor), -(-K0.height // factor))
    write_camera_file(dst / CAMERA_FILE, K)
    shutil.copytree(src / "car_models_json", dst / "car_models_json")
    shutil.copy2(src / "train.csv", dst / "train.csv")
    if (src / "train_meta").is_dir():
        (dst / "train_meta").mkdir()
        for p in sorted((src / "train_meta").glob("*.json")):
            meta = formats.load_json(p)
            meta.update(scale=float(meta.get("scale", 1.0)) / factor, width=K.width,
                        height=K.height,
                        intrinsics={"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy},
                        derived_from=f"{src.name} downscaled by {factor}")
            (dst / "train_meta" / p.name).write_text(json.dumps(meta) + "\n")


def _same_labels(a: Path, b: Path) -> int:
    la, lb = load_kaggle(a).label_array, load_kaggle(b).label_array
    ids = load_kaggle(a).image_ids
    return sum(np.array_equal(la(i), lb(i)) for i in ids)


def _stages(run_dir: Path) -> dict:
    metrics = json.loads((run_dir / "metrics.json").read_text())
    out = {}
    for name, m in metrics.items():
        if not isinstance(m, dict) or "rel" not in m:
            continue
        rec = json.loads((run_dir / name / "stage.json").read_text())
        sec = rec["seconds"]
        out[name] = {"rel": m["rel"]["mAP"], "abs": m["abs"]["AP"],
                     "seconds": sec.get("total", sec.get("work", sec.get("wall"))),
                     "wall": sec.get("wall")}
    return out


def _rel_diff(a: float, b: float) -> float:
    return abs(a - b) / max(abs(a), abs(b), 1e-12)


def _refine_seconds(run_dir: Path) -> float:
    sec = json.loads((run_dir / "refine_0" / "stage.json").read_text())["seconds"]
    return float(sec.get("total", sec.get("wall", 0.0)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--images", type=int, default=24)
    ap.add_argument("--seed", type=int, default=27027)
    ap.add_argument("--work", default="/tmp/nmr6d_fullres")
    ap.add_argument("--ckpt", default=str(SHIPPED))
    ap.add_argument("--out", default=str(RESULTS / "full_resolution"),
                    help="results prefix (.md and .json are written)")
    a = ap.parse_args(argv)
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    full, direct = work / "full", work / "synth_quarter"
    twins = {"quarter": (work / "quarter_q100", 100), "quarter_q90": (work / "quarter_q90", 90)}
    load0 = os.getloadavg()
    t_synth = _cli("synth", "--out", str(full), "--images", str(a.images), "--seed",
                   str(a.seed), "--scale", "1")
    for folder, quality in twins.values():
        if not folder.exists():
            downscale_folder(full, folder, quality=quality)
    _cli("synth", "--out", str(direct), "--images", str(a.images), "--seed", str(a.seed),
         "--scale", "0.25")
    same = _same_labels(full, direct)
    arms = {"full": full, **{k: v[0] for k, v in twins.items()}}
    res, walls = {}, {}
    for name, folder in arms.items():
        walls[name] = _cli("run", "--data", str(folder), "--ckpt", a.ckpt, "--out",
                           str(work / f"run_{name}"), "--no-progress")
        res[name] = _stages(work / f"run_{name}")
    # the refine stage again, quarter then full (A B B A with the runs above), so a drift in
    # the machine's load does not favour one scale: its seconds are the mean of both runs
    refine_s = {k: [_refine_seconds(work / f"run_{k}")] for k in ("full", "quarter")}
    for name in ("quarter", "full"):
        _cli("run", "--data", str(arms[name]), "--ckpt", a.ckpt, "--out",
             str(work / f"run_{name}"), "--from", "refine", "--no-progress")
        refine_s[name].append(_refine_seconds(work / f"run_{name}"))
    for name in ("full", "quarter"):
        res[name]["refine_0"]["seconds"] = float(np.mean(refine_s[name]))
    load1 = os.getloadavg()
    rows = []
    for stage in res["quarter"]:
        f, q, q9 = res["full"][stage], res["quarter"][stage], res["quarter_q90"][stage]
        rows.append({"stage": stage, "rel_full": f["rel"], "rel_quarter": q["rel"],
                     "rel_diff": _rel_diff(f["rel"], q["rel"]), "abs_full": f["abs"],
                     "abs_quarter": q["abs"], "abs_diff": _rel_diff(f["abs"], q["abs"]),
                     "s_full": f["seconds"], "s_quarter": q["seconds"],
                     "ratio": f["seconds"] / max(q["seconds"], 1e-9),
                     "rel_quarter_q90": q9["rel"], "abs_quarter_q90": q9["abs"]})
    doc = {"images": a.images, "seed": a.seed, "ckpt": os.path.relpath(a.ckpt, ROOT),
           "cpu": cpu_model(), "cpus": os.cpu_count(), "loadavg_before": load0,
           "loadavg_after": load1, "synth_full_seconds": t_synth,
           "run_wall_seconds": walls, "refine_seconds_runs": refine_s,
           "synth_scale_same_labels": same, "stages": rows}
    lines = [
        f"# Full resolution against quarter scale: the same {a.images} scenes",
        "",
        f"`python experiments/full_resolution.py --images {a.images} --seed {a.seed}`: "
        "`nmr6d synth --scale 1` (3384 x 2710 frames), their quarter-scale twins (the same "
        "images downscaled by exactly 4, written as JPEG at quality 100, and at 90 as `synth` "
        f"writes), `nmr6d run` with `{doc['ckpt']}` on each. Seconds per image: each stage's "
        "per-image work as `nmr6d run` reports it; the refine stage's the mean of two runs per "
        "scale in the order full, quarter, quarter, full.",
        "",
        "| stage | A3DP-Rel full | quarter | rel. diff | A3DP-Abs full | quarter | rel. diff "
        "| s / image full | quarter | ratio |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['stage']} | {r['rel_full']:.4f} | {r['rel_quarter']:.4f} | "
                     f"{100 * r['rel_diff']:.1f} % | {r['abs_full']:.4f} | "
                     f"{r['abs_quarter']:.4f} | {100 * r['abs_diff']:.1f} % | "
                     f"{r['s_full']:.3f} | {r['s_quarter']:.3f} | "
                     f"{r['ratio']:.2f} |")
    lines += [
        "",
        "The quarter-scale twin at JPEG quality 90 instead of 100 (the same pixels before the "
        "encoder):",
        "",
        "| stage | A3DP-Rel q90 | A3DP-Abs q90 |",
        "|---|---|---|",
        *[f"| {r['stage']} | {r['rel_quarter_q90']:.4f} | {r['abs_quarter_q90']:.4f} |"
          for r in rows],
        "",
        f"CPU: {doc['cpu']} ({doc['cpus']} logical); load average (1, 5, 15 min) "
        f"{', '.join(f'{x:.2f}' for x in load0)} before, "
        f"{', '.join(f'{x:.2f}' for x in load1)} after. `nmr6d run` wall: "
        + ", ".join(f"{k} {v:.0f} s" for k, v in walls.items())
        + f"; full-resolution synthesis {t_synth:.0f} s (0 when the folder was already there).",
        "",
        f"`nmr6d synth --scale 0.25 --seed {a.seed}` gives the same labels as `--scale 1` on "
        f"{same} of {a.images} images: a scale changes which distant cars are visible, and so "
        "the rest of a scene's random draws; hence the downscaled twins.",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".md").write_text(text)
    out.with_suffix(".json").write_text(json.dumps(doc, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
