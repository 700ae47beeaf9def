"""User mistakes with inputs that claim to be what they are not (issue 27, "nothing silently
wrong"): each case asserts the exact outcome -- exit code 2 and one stderr line naming the
culprit, or the warning and the defined result -- and that no input byte changed.

Data: two tiny synthetic folders (3 and 2 images at scale 0.2, two car models) and
detections made from their ground truth (no detector, no rendering) except for the
``predict`` and ``run`` cases, which use the shipped detector.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from cli_checks import one_error

from nmr6d import synth
from nmr6d.cli import main
from nmr6d.corpus import builtin_corpus
from nmr6d.data import load_kaggle
from nmr6d.detections import (
    RefineInfo,
    read_detections,
    read_detections_doc,
    write_stage_outputs,
)
from nmr6d.ensemble import gwme
from nmr6d.formats import CarPose, write_apollo_dir, write_submission_csv
from nmr6d.gt_detections import gt_image_detections
from nmr6d.metrics import evaluate_abs
from nmr6d.provenance import data_record

IDS = [2, 20]
SHIPPED = Path(__file__).resolve().parents[1] / "nmr6d" / "assets" / "detector_demo.pt"


def _folder(root: Path, n: int, seed: int) -> Path:
    full = builtin_corpus()
    return synth.generate_dataset(root, n, seed, 0.2, models={i: full[i] for i in IDS},
                                  model_ids=IDS, progress=False)


@pytest.fixture(scope="module")
def a(tmp_path_factory) -> Path:
    return _folder(tmp_path_factory.mktemp("a") / "data", 3, 11)


@pytest.fixture(scope="module")
def b(tmp_path_factory) -> Path:
    return _folder(tmp_path_factory.mktemp("b") / "data", 2, 12)


def _gt_dets(data: Path, out: Path, iou: float = 0.8) -> Path:
    """A stage folder of ``data``'s ground-truth cars as detections (IoUs given)."""
    ds = load_kaggle(data)
    res = {}
    for i in ds.image_ids:
        r = gt_image_detections(ds, i, min_pixels=40)
        res[i] = r.replace_detections([replace(d, score=0.9, refine=RefineInfo(iou, iou))
                                       for d in r.detections])
    write_stage_outputs(out, res, {"stage": "gt", "data": data_record(data, "train")})
    return out


@pytest.fixture(scope="module")
def a_dets(a, tmp_path_factory) -> Path:
    return _gt_dets(a, tmp_path_factory.mktemp("adets"))


@pytest.fixture(scope="module")
def b_dets(b, tmp_path_factory) -> Path:
    return _gt_dets(b, tmp_path_factory.mktemp("bdets"))


@pytest.fixture(scope="module")
def files(a, tmp_path_factory) -> Path:
    """Predictions of folder a in every format: the ground truth with scores 0.9 and the
    other model id (2 <-> 20), so the shape criterion decides every match."""
    root = tmp_path_factory.mktemp("files")
    ds = load_kaggle(a)
    other = {2: 20, 20: 2}
    pred = {i: [CarPose(other[c.model_id], c.pose, 0.9, 1000.0) for c in ds.labels[i]]
            for i in ds.image_ids}
    write_apollo_dir(root / "res", pred)
    write_submission_csv(root / "sub.csv", pred)
    ds.write_apollo(root / "gt_dir")  # ApolloScape ground truth (visible_rate)
    return root


def _bytes(*paths: Path) -> dict[str, bytes]:
    """Every file under ``paths`` -> its bytes (to assert inputs are left as they were)."""
    out = {}
    for p in paths:
        for f in [p] if p.is_file() else sorted(x for x in p.rglob("*") if x.is_file()):
            out[str(f)] = f.read_bytes()
    return out


# --------------------------------------------------------------------------- eval: which is which


def test_eval_swapped_gt_and_pred_is_refused_saying_which_is_which(a, files, capsys):
    before = _bytes(files / "res", a / "train.csv")
    assert main(["eval", "--gt", str(files / "res"), "--pred", str(a / "train.csv"),
                 "--metric", "rel"]) == 2
    line = one_error(capsys, "eval", "swapped", f"--gt {files / 'res'} is predictions",
                     f"--pred {a / 'train.csv'} is ground truth",
                     f"pass --gt {a / 'train.csv'} --pred {files / 'res'}")
    assert "ApolloScape results folder" in line and "Kaggle train.csv" in line
    assert _bytes(files / "res", a / "train.csv") == before


def test_eval_submission_as_ground_truth_is_refused(files, capsys):
    assert main(["eval", "--gt", str(files / "sub.csv"), "--pred", str(files / "res"),
                 "--metric", "rel"]) == 2
    one_error(capsys, "eval", f"--gt {files / 'sub.csv'} is predictions",
              "Kaggle submission")


def test_eval_train_csv_as_predictions_is_refused(a, capsys):
    assert main(["eval", "--gt", str(a / "train.csv"), "--pred", str(a / "train.csv"),
                 "--metric", "rel"]) == 2
    one_error(capsys, "eval", f"--pred {a / 'train.csv'} is ground truth", "train.csv")


def test_eval_apollo_ground_truth_as_predictions_is_refused(a, files, capsys):
    assert main(["eval", "--gt", str(a / "train.csv"), "--pred", str(files / "gt_dir"),
                 "--metric", "rel"]) == 2
    one_error(capsys, "eval", f"--pred {files / 'gt_dir'} is ground truth", "visible_rate")


def test_eval_takes_official_style_results_with_visible_rate(a, files, tmp_path, capsys):
    # ApolloScape's own results files carry score and visible_rate: predictions, not refused
    res = tmp_path / "res"
    res.mkdir()
    for p in (files / "res").iterdir():
        cars = json.loads(p.read_text())
        (res / p.name).write_text(json.dumps([{**c, "visible_rate": 1.0} for c in cars]))
    assert main(["eval", "--gt", str(a / "train.csv"), "--pred", str(res), "--metric", "rel",
                 "--json", str(tmp_path / "o.json")]) == 0
    assert json.loads((tmp_path / "o.json").read_text())["rel"]["mAP"] > 0.9
    capsys.readouterr()


def test_eval_right_way_round_still_scores(a, files, capsys):
    # the same files the right way round: exit 0 and a real score (A3DP-Rel ignores shape)
    assert main(["eval", "--gt", str(a / "train.csv"), "--pred", str(files / "sub.csv"),
                 "--metric", "rel", "--json", str(files / "ok.json")]) == 0
    assert json.loads((files / "ok.json").read_text())["rel"]["mAP"] > 0.9
    capsys.readouterr()


# --------------------------------------------------------------------------- detections and folders


def test_refine_detections_of_another_folder_is_refused(a, b_dets, tmp_path, capsys):
    before = _bytes(b_dets)
    first = next(iter(read_detections(b_dets)))
    assert main(["refine", "--data", str(a), "--detections", str(b_dets), "--out",
                 str(tmp_path / "o"), "--iterations", "1", "--no-progress"]) == 2
    one_error(capsys, "refine", str(b_dets / "detections.json"), f"image {first}",
              "another data folder")
    assert _bytes(b_dets) == before and not (tmp_path / "o" / "detections.json").exists()


def test_refine_detections_at_another_image_size_is_refused(a, a_dets, tmp_path, capsys):
    doc = json.loads((a_dets / "detections.json").read_text())
    iid = next(iter(doc["images"]))
    w, h = doc["images"][iid]["width"], doc["images"][iid]["height"]
    doc["images"][iid]["width"] = 2 * w
    bad = tmp_path / "big.json"
    bad.write_text(json.dumps(doc))
    assert main(["refine", "--data", str(a), "--detections", str(bad), "--out",
                 str(tmp_path / "o"), "--iterations", "1", "--no-progress"]) == 2
    one_error(capsys, "refine", str(bad), f"image {iid} is {2 * w} x {h} px there but "
              f"{w} x {h} px in {a / 'train_images' / (iid + '.jpg')}")


def test_ensemble_with_an_input_of_another_folder_is_refused(a, a_dets, b_dets, tmp_path,
                                                              capsys):
    before = _bytes(a_dets, b_dets)
    assert main(["ensemble", "--detections", str(a_dets), str(b_dets), "--data", str(a),
                 "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    one_error(capsys, "ensemble", str(b_dets / "detections.json"), "not in the data folder")
    assert _bytes(a_dets, b_dets) == before


def test_eval_pred_detections_of_another_folder_is_refused(a, b_dets, capsys):
    assert main(["eval", "--data", str(a), "--pred", str(b_dets), "--metric", "rel"]) == 2
    one_error(capsys, "eval", str(b_dets / "detections.json"), "not in the data folder")


def test_eval_reads_a_stage_folder_as_its_results(a, a_dets, tmp_path, capsys):
    # a stage folder is predictions of its own folder: the same scores as its results/
    assert main(["eval", "--data", str(a), "--pred", str(a_dets), "--metric", "rel",
                 "--json", str(tmp_path / "s.json")]) == 0
    assert main(["eval", "--data", str(a), "--pred", str(a_dets / "results"), "--metric",
                 "rel", "--json", str(tmp_path / "r.json")]) == 0
    s, r = (json.loads((tmp_path / f).read_text())["rel"] for f in ("s.json", "r.json"))
    assert s == r and s["n_pred"] > 0
    capsys.readouterr()


# --------------------------------------------------------------------------- ensemble votes


def _empty_model(src: Path, out: Path) -> Path:
    res = read_detections(src)
    write_stage_outputs(out, {i: r.replace_detections([]) for i, r in res.items()},
                        {"stage": "refine"})
    return out


def test_ensemble_with_an_empty_model_warns_and_says_the_vote_left_none(a_dets, tmp_path,
                                                                        capsys):
    empty = _empty_model(a_dets, tmp_path / "empty")
    before = _bytes(a_dets, empty)
    assert main(["ensemble", "--detections", str(a_dets), str(empty), "--out",
                 str(tmp_path / "o"), "--no-progress"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    n_in = sum(len(r.detections) for r in read_detections(a_dets).values())
    assert err == [
        f"nmr6d ensemble: warning: model {empty / 'detections.json'} has no detections in any "
        "of its 3 image(s): it votes for no car (a car needs 2 of 2 models)",
        f"nmr6d ensemble: warning: the vote left no detection: none of the {n_in} input "
        "detections was seen by 2 of the 2 models (no detections at all: "
        f"{empty / 'detections.json'}); --votes 1 keeps every car"]
    out, meta = read_detections_doc(tmp_path / "o")
    assert meta["votes"] == 2 and sum(len(r.detections) for r in out.values()) == 0
    assert _bytes(a_dets, empty) == before


def test_ensemble_default_votes_is_a_majority(a_dets, tmp_path, capsys):
    # three models, one of which found nothing: 2 of 3 still keep every car
    empty = _empty_model(a_dets, tmp_path / "empty")
    assert main(["ensemble", "--detections", str(a_dets), str(a_dets / "detections.json"),
                 str(empty), "--out", str(tmp_path / "o"), "--no-progress"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"nmr6d ensemble: warning: model {empty / 'detections.json'} has no "
                   "detections in any of its 3 image(s): it votes for no car (a car needs 2 "
                   "of 3 models)"]
    got, meta = read_detections_doc(tmp_path / "o")
    src = read_detections(a_dets)
    assert meta["votes"] == 2
    for iid, r in src.items():
        want = gwme([r, r, r.replace_detections([])], votes=2)
        assert [d.t.tolist() for d in got[iid].detections] == [d.t.tolist()
                                                               for d in want.detections]
        assert len(got[iid].detections) == len(r.detections)


# --------------------------------------------------------------------------- predict --split


def test_predict_split_val_with_the_shipped_checkpoint_on_another_folder(a, tmp_path, capsys):
    ds = load_kaggle(a)
    n_val = len(ds.split(0.1, 0)[1].image_ids)  # the shipped run: val_fraction 0.1, seed 0
    before = _bytes(a)
    assert main(["predict", "--data", str(a), "--ckpt", str(SHIPPED), "--out",
                 str(tmp_path / "o"), "--split", "val", "--no-progress"]) == 2
    one_error(capsys, "predict", "--split val", str(SHIPPED), "another folder",
              f"would pick {n_val} of the 3 images", "drop --split to predict on all 3")
    assert _bytes(a) == before and not (tmp_path / "o" / "detections.json").exists()


def test_predict_split_follows_the_recorded_image_ids(a, b, tmp_path):
    import torch

    from nmr6d.checkpoint import image_ids_record
    from nmr6d.errors import UsageError
    from nmr6d.predict import split_ids

    ck = torch.load(SHIPPED, map_location="cpu", weights_only=True)
    ck["train_config"]["val_fraction"] = 0.34
    ck["train_config"]["data"] = str(tmp_path / "moved-away")  # the path no longer matters
    ck["data_ids"] = image_ids_record(load_kaggle(a).image_ids)
    torch.save(ck, tmp_path / "ck.pt")
    ds = load_kaggle(a)
    assert split_ids(ds, tmp_path / "ck.pt", "val") == ds.split(0.34, 0)[1].image_ids
    with pytest.raises(UsageError, match=r"another folder \(3 images of .*moved-away\) than "
                       r".*\(2 images\).*pick 1 of the 2"):
        split_ids(load_kaggle(b), tmp_path / "ck.pt", "val")


# --------------------------------------------------------------------------- sim_mat.txt


def _sim_text(value: float) -> str:
    """A valid 79 x 79 matrix: 0.7 everywhere, 1 on the diagonal, ``value`` for models 2, 20."""
    m = np.full((79, 79), 0.7)
    m[2, 20] = m[20, 2] = value
    np.fill_diagonal(m, 1.0)
    return "\n".join(" ".join(f"{x:.6f}" for x in row) for row in m) + "\n"


@pytest.fixture()
def with_sim(a, tmp_path):
    """A copy of folder a (train.csv, instances, meshes: what eval reads) for a sim_mat.txt."""
    d = tmp_path / "data"
    for part in ("car_models_json", "train_instances", "train_meta", "camera", "train_images"):
        if (a / part).exists():
            shutil.copytree(a / part, d / part)
    shutil.copy(a / "train.csv", d / "train.csv")
    return d


@pytest.mark.parametrize("value, last_matched", [(0.93, 8), (0.6, 2)])
def test_eval_scores_with_the_folders_sim_mat_txt(with_sim, files, tmp_path, capsys, value,
                                                  last_matched):
    (with_sim / "sim_mat.txt").write_text(_sim_text(value))
    before = _bytes(with_sim / "sim_mat.txt")
    out = tmp_path / "e.json"
    assert main(["eval", "--data", str(with_sim), "--pred", str(files / "res"), "--metric",
                 "abs", "--json", str(out)]) == 0
    err = capsys.readouterr().err
    assert (f"nmr6d eval: similarity matrix: {with_sim / 'sim_mat.txt'} (the data folder's "
            "own (ApolloScape's) file)") in err
    rep = json.loads(out.read_text())
    assert rep["sim_mat"] == rep["abs"]["sim_mat"] == {
        "source": "file", "path": str(with_sim / "sim_mat.txt")}
    ap = rep["abs"]["AP_per_criterion"]
    # every prediction has the other model: the file's similarity decides the shape criterion
    # (c_i needs >= 0.50 + 0.05 i): matched up to c_last, never after
    assert all(x > 0.99 for x in ap[:last_matched + 1]) and all(
        x == 0.0 for x in ap[last_matched + 1:])
    assert _bytes(with_sim / "sim_mat.txt") == before


def _corrupt(text: str, how: str) -> str:
    rows = [r.split() for r in text.splitlines()]
    if how == "asymmetric":
        rows[3][7] = "0.500000"
    elif how == "diagonal":
        rows[5][5] = "0.900000"
    elif how == "range":
        rows[1][2] = rows[2][1] = "1.200000"
    elif how == "short":
        rows[9] = rows[9][:78]
    elif how == "word":
        rows[2][3] = "abc"
    return "\n".join(" ".join(r) for r in rows) + "\n"


@pytest.mark.parametrize("how, where", [
    ("asymmetric", "line 4, column 8: 0.5 but line 8, column 4: 0.7"),
    ("diagonal", "line 6, column 6: the diagonal must be 1"),
    ("range", "line 2, column 3: 1.2 is outside [0, 1]"),
    ("short", "line 10: 78 numbers, line 1 has 79"),
    ("word", "line 3, column 4: 'abc' is not a number"),
])
def test_a_bad_sim_mat_txt_names_the_file_and_line(with_sim, files, capsys, how, where):
    (with_sim / "sim_mat.txt").write_text(_corrupt(_sim_text(0.8), how))
    before = _bytes(with_sim)
    assert main(["eval", "--data", str(with_sim), "--pred", str(files / "res"), "--metric",
                 "abs"]) == 2
    one_error(capsys, "eval", f"{with_sim / 'sim_mat.txt'} {where}")
    assert _bytes(with_sim) == before
    # the same file given as --sim-mat is checked the same way
    assert main(["eval", "--data", str(with_sim), "--pred", str(files / "res"), "--metric",
                 "abs", "--sim-mat", str(with_sim / "sim_mat.txt")]) == 2
    one_error(capsys, "eval", f"{with_sim / 'sim_mat.txt'} {where}")


def test_eval_says_when_the_matrix_comes_from_sim_mat_option(a, files, tmp_path, capsys):
    f = tmp_path / "m.txt"
    f.write_text(_sim_text(0.93))
    out = tmp_path / "e.json"
    assert main(["eval", "--data", str(a), "--pred", str(files / "res"), "--metric", "abs",
                 "--sim-mat", str(f), "--json", str(out)]) == 0
    assert f"nmr6d eval: similarity matrix: {f} (--sim-mat)" in capsys.readouterr().err
    rep = json.loads(out.read_text())
    assert rep["sim_mat"] == {"source": "option", "path": str(f)}
    # the library gives the same numbers with that matrix
    from nmr6d.data import gt_areas_from_instances
    from nmr6d.formats import read_apollo_dir, read_train_csv
    from nmr6d.metrics.simmat import read_sim_mat

    gt = read_train_csv(a / "train.csv")
    gt_areas_from_instances(a, gt)
    want = evaluate_abs(gt, read_apollo_dir(files / "res"), read_sim_mat(f)).to_dict()
    assert rep["abs"]["AP_per_criterion"] == want["AP_per_criterion"]


# --------------------------------------------------------------------------- run: an empty model


def test_run_with_a_checkpoint_that_finds_nothing_says_so(a, tmp_path, capsys):
    import torch

    ck = torch.load(SHIPPED, map_location="cpu", weights_only=True)
    ck["config"]["score_threshold"] = 1.0  # sigmoid scores are < 1: it finds nothing
    blind = tmp_path / "blind.pt"
    torch.save(ck, blind)
    out = tmp_path / "run"
    assert main(["run", "--data", str(a), "--ckpt", str(SHIPPED), str(blind), "--out",
                 str(out), "--iterations", "1", "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert (f"nmr6d ensemble: warning: model {out / 'refine_1' / 'detections.json'} has no "
            "detections in any of its 3 image(s)") in err
    n0 = sum(len(r.detections) for r in read_detections(out / "refine_0").values())
    ens = read_detections(out / "ensemble")
    assert sum(len(r.detections) for r in ens.values()) == 0  # 2 of 2 votes needed
    assert n0 > 0  # the shipped model finds cars here: the vote that dropped them is named
    assert (f"nmr6d ensemble: warning: the vote left no detection: none of the {n0} input "
            "detections was seen by 2 of the 2 models (no detections at all: "
            f"{out / 'refine_1' / 'detections.json'}); --votes 1 keeps every car") in err
