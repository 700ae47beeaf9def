"""A stage's identity (:mod:`nmr6d.outdir`): every setting and every input's digest, one key
read by the runner's per-image resume, by ``nmr6d run``'s skip of a finished stage and by the
refusal of a rerun with other settings (issue 28: "a resume key that ignores the settings, or
a calibration file's digest"). Each setting and input is changed one at a time."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from nmr6d import outdir, pipeline, synth
from nmr6d.cli import main
from nmr6d.corpus import builtin_corpus
from nmr6d.data import load_kaggle
from nmr6d.demo import DEMO_CHECKPOINT
from nmr6d.detections import write_stage_outputs
from nmr6d.ensemble import ensemble
from nmr6d.errors import UsageError
from nmr6d.gt_detections import gt_image_detections
from nmr6d.predict import predict
from nmr6d.refine.fusion import FusionCalibration
from nmr6d.refine.prior import PriorCalibration
from nmr6d.refine.settings import PRESET_MESH, PRESETS, StageConfig
from nmr6d.refine.stage import refine
from nmr6d.runner import IMAGES_DIR, map_images

KW = {"iterations": 2}


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    full = builtin_corpus()
    return synth.generate_dataset(tmp_path_factory.mktemp("ident") / "data", 2, 5, 0.1,
                                  models={i: full[i] for i in (2, 20)}, model_ids=(2, 20),
                                  progress=False)


@pytest.fixture(scope="module")
def dets(data, tmp_path_factory) -> Path:
    ds = load_kaggle(data)
    rng = np.random.default_rng(2)
    out = tmp_path_factory.mktemp("dets")
    write_stage_outputs(out, {i: gt_image_detections(ds, i, rng, 0.05, 0.1, min_pixels=20)
                              for i in ds.image_ids}, {"stage": "gt"})
    return out


def _fusion(path: Path, w: float, refine_kw: dict) -> str:
    FusionCalibration((), ((w, w, w),), (3,), refine_kw).save(path)
    return str(path)


def _prior(path: Path, s: float) -> str:
    PriorCalibration((), ((s, s, s),), (3,)).save(path)
    return str(path)


def _copy(src: Path, dst: Path) -> Path:
    (shutil.copytree if src.is_dir() else shutil.copyfile)(src, dst)
    return dst


def _all_differ(keys: dict[str, str]) -> None:
    base = keys.pop("base")
    same = [name for name, k in keys.items() if k == base]
    assert not same, f"the key ignores {same}"


# ---------------------------------------------------------------------------- the runner


def _count(context, image_id):
    return {"v": int(image_id) + context["add"]}


def test_runner_resume_key_is_the_stage_identity(tmp_path):
    """Under a claim the runner stores and compares the stage's identity key, not the context:
    the same context under another identity (another setting, another input digest) is
    recomputed, the same identity is resumed."""
    folder, ids, ctx = tmp_path / "s", ["1", "2"], {"add": 10}
    a = outdir.Identity("toy", {"add": 10, "mode": "a"}, {"calib": "d1"})

    def go(ident: outdir.Identity) -> dict:
        with outdir.Claim(folder, ident, {}).active():
            return map_images(_count, ctx, ids, stage_dir=folder, progress=False)

    assert go(a)["1"]["v"] == 11
    stored = json.loads((folder / IMAGES_DIR / "1.json").read_text())
    assert stored["key"] == a.key
    stored["result"]["v"] = -7  # marks a resumed image
    (folder / IMAGES_DIR / "1.json").write_text(json.dumps(stored))
    assert go(a)["1"]["v"] == -7
    assert go(dataclasses.replace(a, settings={"add": 10, "mode": "b"}))["1"]["v"] == 11
    (folder / IMAGES_DIR / "1.json").write_text(json.dumps(stored))
    assert go(dataclasses.replace(a, inputs={"calib": "d2"}))["1"]["v"] == 11


def test_identity_key_covers_command_settings_and_inputs():
    a = outdir.Identity("refine", {"x": 1, "cfg": {"fusion_digest": "f1"}}, {"data": "d"})
    assert a.key == outdir.Identity("refine", {"cfg": {"fusion_digest": "f1"}, "x": 1},
                                    {"data": "d"}).key
    _all_differ({"base": a.key,
                 "command": dataclasses.replace(a, command="predict").key,
                 "a setting": dataclasses.replace(a, settings={**a.settings, "x": 2}).key,
                 "a nested setting": dataclasses.replace(
                     a, settings={"x": 1, "cfg": {"fusion_digest": "f2"}}).key,
                 "an input": dataclasses.replace(a, inputs={"data": "e"}).key})
    assert a.differences({"settings": {"x": 2, "cfg": {"fusion_digest": "f1"}},
                          "inputs": {"data": {"digest": "e"}}}) == ["setting x", "input data"]


# ---------------------------------------------------------------------------- each stage's key


def test_refine_key_changes_with_each_setting_and_input(data, dets, tmp_path):
    refine_kw = {**PRESETS["default"], **KW}
    fus = _fusion(tmp_path / "fusion.json", 0.5, refine_kw)
    pri = _prior(tmp_path / "prior.json", 0.02)
    base = StageConfig(refine=refine_kw, fusion=fus, prior_calibration=pri)
    out = tmp_path / "o"

    def key(d=data, det=dets, cfg=base, **kw):
        return refine.identity(d, det, out, cfg, **kw).key

    keys = {"base": key()}
    for field, value in [("gsi", "code"), ("nmr", False), ("min_score", 0.5), ("top_k", 2),
                         ("mesh_choice", "screened"), ("mask_target", "binary"),
                         ("fusion", None), ("prior_calibration", None)]:
        keys[field] = key(cfg=dataclasses.replace(base, **{field: value}))
    # the mesh choices of the same candidates
    for choice in ("refined", "screened", "expected"):
        keys[f"top_k 3 {choice}"] = key(cfg=dataclasses.replace(base, top_k=3,
                                                                mesh_choice=choice))
    # the refiner's own settings (without the fusion file, which holds for one setting only)
    no_fusion = dataclasses.replace(base, fusion=None)
    assert key(cfg=dataclasses.replace(no_fusion, refine={**refine_kw, "iterations": 3})
               ) != key(cfg=no_fusion)
    keys["image_ids"] = key(image_ids=list(load_kaggle(data).image_ids[:1]))
    # the same paths, other contents
    det2 = _copy(dets, tmp_path / "det2")
    assert key(det=det2) == keys["base"]  # the content counts, not the path
    doc = json.loads((det2 / "detections.json").read_text())
    (det2 / "detections.json").write_text(json.dumps({**doc, "note": 1}))
    keys["detections content"] = key(det=det2)
    data2 = _copy(data, tmp_path / "data2")
    (data2 / "car_models_json" / "extra.json").write_text("{}")
    keys["data folder"] = key(d=data2)
    _fusion(Path(fus), 0.6, refine_kw)
    keys["fusion file content"] = key()
    _prior(Path(pri), 0.03)
    keys["prior file content"] = key()
    _all_differ(keys)
    # how it is run is not part of it
    _prior(Path(pri), 0.02)
    _fusion(Path(fus), 0.5, refine_kw)
    assert key(workers=2, ray="local", progress=False) == key()


def test_predict_key_changes_with_each_setting_and_input(data, tmp_path):
    ck = _copy(DEMO_CHECKPOINT, tmp_path / "c.pt")
    out = tmp_path / "o"

    def key(d=data, c=ck, **kw):
        return predict.identity(d, c, out, **kw).key

    keys = {"base": key()}
    for name, v in [("part", "test"), ("split", "val"), ("score_threshold", 0.5),
                    ("image_ids", ["x"])]:
        keys[name] = key(**{name: v})
    with open(ck, "ab") as f:
        f.write(b"\0")
    keys["checkpoint content"] = key()
    img = next((data / "train_images").iterdir())
    data2 = _copy(data, tmp_path / "data2")
    (data2 / "train_images" / img.name).write_bytes(img.read_bytes() + b"\0")
    keys["an image"] = key(d=data2)
    _all_differ(keys)
    assert key(workers=3, progress=False) == key()


def test_ensemble_key_changes_with_each_setting_and_input(data, dets, tmp_path):
    other = _copy(dets, tmp_path / "b")
    out = tmp_path / "o"

    def key(files=(dets, other), d=data, **kw):
        return ensemble.identity(list(files), d, out, **kw).key

    same_content = key()
    (other / "detections.json").write_text((other / "detections.json").read_text() + " ")
    keys = {"base": key(), "votes": key(votes=1), "mean": key(mean=True),
            "box_iou": key(box_iou=0.5), "no data": key(d=None),
            "inputs in another order": key(files=(other, dets)),
            "second input content": same_content}
    _all_differ(keys)


def test_run_key_changes_with_each_setting_and_input(data, tmp_path):
    refine_kw = {**PRESETS["default"], **KW}
    fus = _fusion(tmp_path / "fusion.json", 0.5, refine_kw)
    base = StageConfig(refine=refine_kw, fusion=fus)
    out = tmp_path / "o"

    def key(ck=(DEMO_CHECKPOINT,), cfg=base, **kw):
        return pipeline.run.identity(data, list(ck), out, refine_config=cfg, **kw).key

    keys = {"base": key(), "part": key(part="test"), "score_threshold": key(score_threshold=.4),
            "votes": key(votes=1), "image_ids": key(image_ids=["a"]),
            "two checkpoints": key(ck=(DEMO_CHECKPOINT, DEMO_CHECKPOINT)),
            "refine settings": key(cfg=dataclasses.replace(base, min_score=0.2))}
    _fusion(Path(fus), 0.7, refine_kw)
    keys["fusion file content"] = key()
    _all_differ(keys)
    assert key(workers=2, from_stage="refine", progress=False) == key()


# ---------------------------------------------------------------------------- run's skip


def test_run_skip_and_refusal_read_the_identity(data, tmp_path, capsys):
    """A finished stage is skipped only for the identity it was made with; a changed
    calibration file's content is refused with one line naming it, and nothing changes."""
    refine_kw = {**PRESETS["default"], **KW}
    fus = _fusion(tmp_path / "fusion.json", 0.5, refine_kw)
    out = tmp_path / "R"
    args = ["run", "--data", str(data), "--ckpt", str(DEMO_CHECKPOINT), "--out", str(out),
            "--iterations", "2", "--fusion", fus, "--no-progress"]
    assert main(args) == 0
    capsys.readouterr()
    cfg = StageConfig(gsi="off", refine=refine_kw, fusion=fus,
                      mesh_size=PRESET_MESH["default"]["mesh_size"])
    kw = {"data": str(data), "detections": out / "gsi_0", "config": cfg, "image_ids": None,
          "workers": 1, "ray": None, "progress": False}
    assert pipeline._run_stage("refine_0", "refine", out, refine, kw, 2).skipped
    other = {**kw, "config": dataclasses.replace(cfg, min_score=0.3)}
    with pytest.raises(UsageError, match="setting config.min_score"):
        pipeline._run_stage("refine_0", "refine", out, refine, other, 2)
    before = (out / "refine_0" / "detections.json").read_bytes()
    _fusion(Path(fus), 0.9, refine_kw)
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "input fusion" in err[0] and str(out) in err[0]
    assert (out / "refine_0" / "detections.json").read_bytes() == before
    # the refine stage alone, from the same gsi output, into the same folder: refused too
    with pytest.raises(UsageError, match="input fusion"):
        refine(data, out / "gsi_0", out / "refine_0", dataclasses.replace(
            cfg, fusion=_fusion(tmp_path / "f2.json", 0.9, refine_kw)), progress=False)


def test_a_calibration_file_rewritten_in_place_is_read_again(tmp_path):
    """A process (a reused worker, a study script) that read a calibration file reads it again
    once it changed: the new key must come with the new weights."""
    from nmr6d.refine.settings import fusion_calibration, prior_calibration

    refine_kw = {**PRESETS["default"], **KW}
    fus, pri = tmp_path / "f.json", tmp_path / "p.json"
    _fusion(fus, 0.5, refine_kw)
    _prior(pri, 0.02)
    assert fusion_calibration(str(fus)).weight == ((0.5, 0.5, 0.5),)
    assert prior_calibration(str(pri)).sigma == ((0.02, 0.02, 0.02),)
    _fusion(fus, 0.6, refine_kw)
    _prior(pri, 0.03)
    assert fusion_calibration(str(fus)).weight == ((0.6, 0.6, 0.6),)
    assert prior_calibration(str(pri)).sigma == ((0.03, 0.03, 0.03),)


def test_folder_digest_follows_content_not_modification_times(tmp_path):
    """A data folder regenerated with the same bytes, or copied (new modification times),
    is the same input; a changed or truncated image is another (the bug: digests by mtime
    made every rerun of a regenerated work folder refuse 'input data')."""
    full = builtin_corpus()
    root = synth.generate_dataset(tmp_path / "d", 1, 5, 0.1, models={2: full[2]},
                                  model_ids=(2,), progress=False)
    big = root / "train_images" / "big.jpg"
    big.write_bytes(np.random.default_rng(0).integers(0, 256, 100_000, np.uint8).tobytes())
    d0 = outdir.folder_digest(root)
    synth.generate_dataset(root, 1, 5, 0.1, models={2: full[2]}, model_ids=(2,),
                           progress=False)  # rewrites train.csv and the camera file
    assert outdir.folder_digest(root) == d0
    for p in root.rglob("*"):
        if p.is_file():
            os.utime(p, (1, 1))
    assert outdir.folder_digest(root) == d0
    copy = tmp_path / "copy"
    shutil.copytree(root, copy, copy_function=shutil.copyfile)
    assert outdir.folder_digest(copy) == d0
    blob = bytearray(big.read_bytes())
    blob[-3] ^= 1
    (copy / "train_images" / "big.jpg").write_bytes(bytes(blob))
    assert outdir.folder_digest(copy) != d0
    (copy / "train_images" / "big.jpg").write_bytes(bytes(blob[:-1000]))
    assert outdir.folder_digest(copy) != d0
    csv = copy / "train.csv"
    csv.write_text(csv.read_text().replace("2 ", "3 ", 1))
    assert outdir.folder_digest(copy) != outdir.folder_digest(root)


def test_refine_reads_a_detections_file_rewritten_in_the_same_process(data, dets, tmp_path):
    """The refine stage caches its parsed input per process; a file rewritten in place (same
    path) is read again, not served stale from that cache."""
    from nmr6d.detections import read_detections_doc, write_detections

    src = tmp_path / "in.json"
    shutil.copyfile(dets / "detections.json", src)
    first = refine(data, src, tmp_path / "a", StageConfig(refine=KW), progress=False)
    res, meta = read_detections_doc(src)
    iid = next(i for i, r in res.items() if r.detections)
    res[iid] = dataclasses.replace(res[iid], detections=[])
    write_detections(src, res, meta)
    second = refine(data, src, tmp_path / "b", StageConfig(refine=KW), progress=False)
    assert first[iid].detections and not second[iid].detections
    assert [len(r.detections) for i, r in second.items() if i != iid] == \
        [len(r.detections) for i, r in first.items() if i != iid]


def test_run_from_a_stage_folder_reruns_that_stage_and_the_later_ones():
    """``--from refine_0`` reruns refine_0 itself, nothing of another checkpoint but the
    ensemble, nothing before it; a kind reruns every stage of it and the kinds after it."""
    d = pipeline._downstream
    assert d("refine_0", "refine", "refine_0") and d("ensemble", "ensemble", "refine_0")
    assert not d("gsi_0", "gsi", "refine_0") and not d("predict_0", "predict", "refine_0")
    assert not d("refine_1", "refine", "refine_0")
    assert d("gsi_1", "gsi", "gsi_1") and d("refine_1", "refine", "gsi_1")
    assert not d("gsi_0", "gsi", "gsi_1")
    assert d("gsi_0", "gsi", "gsi") and d("refine_1", "refine", "gsi")
    assert not d("predict_0", "predict", "gsi") and not d("refine_0", "refine", None)
