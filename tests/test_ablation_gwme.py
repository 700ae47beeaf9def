"""GWME chosen on the validation split (nmr6d.study.gwme_choice, the ablation's sections 2b and
3, experiments/ablation.py --partner): the rule picks the best validation variant, section 3
never chooses and runs only that variant, a merged row's time sums every stage it needs, and a
bad --partner is one line before any work. The heavy runs are replaced by fakes."""

from __future__ import annotations

import importlib.util
import json
import types
from pathlib import Path

import pytest

from nmr6d.errors import UsageError
from nmr6d.study import ablation as ab
from nmr6d.study.ablation_report import ablation_markdown, gwme_held_out_lines
from nmr6d.study.gwme_choice import (
    check_choice,
    choose_gwme,
    member_tag,
    merged_seconds,
    parse_partners,
    variants,
)

_EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


def _script(name: str = "ablation"):
    """``experiments/<name>.py``, imported as a module of its own."""
    spec = importlib.util.spec_from_file_location(f"{name}_script", _EXPERIMENTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _rows(rel: dict[str, float], ap: dict[str, float] | None = None) -> dict:
    out = {}
    for v in variants(["DHBM", "P1", "P2"]):
        r = rel.get(v["name"], 0.1)
        out[v["name"]] = {**v, "rel": r, "abs": {"AP": (ap or {}).get(v["name"], 0.05)}}
    return out


# --- the rule -----------------------------------------------------------------------------------


def test_variants_cover_every_member_alone_and_every_vote_count_both_weightings() -> None:
    names = [v["name"] for v in variants(["DHBM", "P1", "P2"])]
    assert names[:3] == ["DHBM alone", "P1 alone", "P2 alone"]
    assert {f"{w}, N_v = {n} of 3" for w in ("GWME", "mean ensemble") for n in (1, 2, 3)} == set(
        names[3:])
    assert [v["name"] for v in variants(["DHBM"])] == ["DHBM alone"]  # no ensemble of one


def test_choice_is_the_best_validation_a3dp_rel() -> None:
    c = choose_gwme(_rows({"GWME, N_v = 2 of 3": 0.20, "mean ensemble, N_v = 3 of 3": 0.19,
                           "P1 alone": 0.18}))
    assert c["name"] == "GWME, N_v = 2 of 3" and c["kind"] == "gwme" and c["votes"] == 2
    assert c["members"] == ["DHBM", "P1", "P2"] and c["rel"] == 0.20 and "A3DP-Rel" in c["rule"]
    # a single member that beats every ensemble is chosen (no ensemble then)
    c = choose_gwme(_rows({"P2 alone": 0.30, "GWME, N_v = 3 of 3": 0.29}))
    assert c["name"] == "P2 alone" and c["kind"] == "single" and c["members"] == ["P2"]
    # the mean can win
    assert choose_gwme(_rows({"mean ensemble, N_v = 1 of 3": 0.3}))["kind"] == "mean"


def test_ties_go_to_abs_then_fewer_models_then_fewer_votes_then_gwme() -> None:
    tie = {"GWME, N_v = 2 of 3": 0.2, "GWME, N_v = 3 of 3": 0.2}
    assert choose_gwme(_rows(tie, {"GWME, N_v = 3 of 3": 0.06}))["name"] == "GWME, N_v = 3 of 3"
    assert choose_gwme(_rows(tie))["name"] == "GWME, N_v = 2 of 3"
    tie = {"DHBM alone": 0.2, "GWME, N_v = 1 of 3": 0.2}
    assert choose_gwme(_rows(tie))["name"] == "DHBM alone"
    tie = {"mean ensemble, N_v = 2 of 3": 0.2, "GWME, N_v = 2 of 3": 0.2}
    assert choose_gwme(_rows(tie))["name"] == "GWME, N_v = 2 of 3"


def test_merged_seconds_sum_every_members_stages_and_the_ensembles_own() -> None:
    t = merged_seconds({"DHBM": {"predict": 0.1, "gsi": 0.02, "nmr": 1.0},
                        "P1": {"predict": 0.3, "gsi": 0.04, "nmr": 2.0}}, 0.005)
    assert t["members"] == pytest.approx({"DHBM": 1.12, "P1": 2.34})
    assert t["ensemble"] == 0.005 and t["total"] == pytest.approx(3.465)
    assert merged_seconds({"P1": {"predict": 0.3, "gsi": None, "nmr": 2.0}}, None)[
        "total"] == pytest.approx(2.3)


# --- the partners ------------------------------------------------------------------------------


def test_member_tags_are_safe_folder_names() -> None:
    assert member_tag("DHBM") == "dhbm"
    assert member_tag("Recipe B / seed 3") == "p_recipe_b_seed_3"
    assert member_tag("../x") == "p_x" and member_tag("fixed") == "p_fixed"
    with pytest.raises(UsageError, match="letter or digit"):
        member_tag("...")


def test_parse_partners(tmp_path: Path) -> None:
    a, b = tmp_path / "a.pt", tmp_path / "b"
    a.write_bytes(b"x")
    b.mkdir()
    (b / "last.pt").write_bytes(b"x")
    got = parse_partners([f"recipe B={a}", f"recipe C={b}"], {})
    assert got == {"recipe B": a.resolve(), "recipe C": b.resolve()}
    # no --partner: the defaults that exist
    assert parse_partners(None, {"DHBM seed 1": a, "DHBM seed 2": tmp_path / "no"}) == {
        "DHBM seed 1": a.resolve()}
    for spec, msg in ((str(a), "expected NAME=PATH"), (f"={a}", "name before '=' is empty"),
                      ("x=", "expected NAME=PATH"), (f"DHBM={a}", "own detector"),
                      (f"x={tmp_path / 'none.pt'}", "checkpoint not found")):
        with pytest.raises(UsageError, match=msg):
            parse_partners([spec], {})
    with pytest.raises(UsageError, match="given twice"):
        parse_partners([f"x={a}", f"x={b}"], {})
    with pytest.raises(UsageError, match="share the folder tag"):
        parse_partners([f"r b={a}", f"r-b={b}"], {})


@pytest.mark.parametrize("spec", ["recipeB", "B=/nonexistent/ckpt.pt"])
def test_a_bad_partner_is_one_line_before_any_work(spec, tmp_path, monkeypatch, capsys) -> None:
    mod = _script()

    def no_work(*a, **k):
        raise AssertionError("the validation set was started")

    monkeypatch.setattr(mod, "validation_start", no_work)
    rc = mod.main(["--partner", spec, "--work", str(tmp_path), "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("ablation.py: error: --partner")
    assert ("NAME=PATH" in err[0]) if "=" not in spec else ("/nonexistent/ckpt.pt" in err[0])


def test_section_3_refuses_without_section_2bs_choice_over_the_same_members(
        tmp_path, monkeypatch, capsys) -> None:
    a = tmp_path / "a.pt"
    a.write_bytes(b"x")
    members = {"DHBM": Path("/d.pt"), "B": a}
    with pytest.raises(UsageError, match="run --sections 2b"):
        check_choice(None, members)
    sec2b = {"members": {"DHBM": {"checkpoint": "/d.pt"}, "B": {"checkpoint": str(a)}},
             "chosen": {"name": "GWME, N_v = 2 of 2"}}
    assert check_choice(sec2b, members)["name"] == "GWME, N_v = 2 of 2"
    with pytest.raises(UsageError, match="this run's members"):
        check_choice(sec2b, {"DHBM": Path("/d.pt"), "C": a})
    with pytest.raises(UsageError, match="this run's members"):
        check_choice(sec2b, {"DHBM": Path("/d.pt"), "B": tmp_path / "other.pt"})
    mod = _script()
    monkeypatch.setattr(mod, "validation_start", lambda *a, **k: 1 / 0)
    rc = mod.main(["--sections", "3", "--partner", f"B={a}", "--work", str(tmp_path),
                   "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "section 2b" in err[0]


def test_section_3_on_a_fresh_work_folder_calibrates_the_fusion_it_reads(tmp_path,
                                                                         monkeypatch) -> None:
    runs, saved = [], []

    def run_refine(data, src, out, st, *a, **k):
        runs.append((Path(src).name, Path(out).name))
        return {"f": Path(out).name}, 0

    class Cal:
        def __init__(self, st):
            self.st = st

        def save(self, path):
            saved.append((self.st, Path(path)))
            Path(path).write_text("{}")

    monkeypatch.setattr(ab, "run_refine", run_refine)
    monkeypatch.setattr(ab, "calibrate", lambda vds, vgsi, r, st: Cal(st))
    (tmp_path / "val").mkdir()
    rot, fixed = ab.held_out_settings()
    paths = [ab.ensure_fusion(tmp_path / "d", None, {}, tmp_path, st, 1) for st in (rot, fixed)]
    # the files section 3 reads, made from section 1's validation runs of those settings
    assert paths == [ab.fusion_file(tmp_path, rot), ab.fusion_file(tmp_path, fixed)]
    assert runs == [("gsi", "nmr_p_depth_search_w_R"), ("gsi", "nmr_p_depth_search")]
    assert saved == [(ab.SETTINGS["+ depth search, w. R"], paths[0]),
                     (ab.SETTINGS["+ depth search"], paths[1])]
    runs.clear()
    saved.clear()
    assert ab.ensure_fusion(tmp_path / "d", None, {}, tmp_path, rot, 1) == paths[0]
    assert runs == [] and saved == []  # a calibration already there is neither rerun nor rewritten
    # the script makes them before section 3 runs
    mod = _script()
    order = []
    monkeypatch.setattr(mod, "validation_start", lambda *a, **k: ("vd", "vds", "vsc", "vgsi"))
    monkeypatch.setattr(mod, "ensure_fusion",
                        lambda vd, vds, vgsi, work, st, W: order.append(("fusion", vd, st)))
    monkeypatch.setattr(mod, "held_out", lambda *a, **k: order.append(("held out",)) or {})
    monkeypatch.setattr(mod, "ablation_markdown", lambda report: "")
    out = tmp_path / "r"
    out.with_suffix(".json").write_text(json.dumps({"sections": {"2b": {
        "members": {"DHBM": {"checkpoint": str(mod.DEMO_CHECKPOINT.resolve())}},
        "chosen": {"name": "DHBM alone", "kind": "single", "members": ["DHBM"]}}}}))
    assert mod.main(["--sections", "3", "--work", str(tmp_path / "w"), "--out", str(out),
                     "--ckpts", str(tmp_path / "none")]) == 0
    assert order == [("fusion", "vd", rot), ("fusion", "vd", fixed), ("held out",)]


# --- sections 2b and 3 with fake stages ---------------------------------------------------------

# seconds per image of each (fake) stage folder
SECS = {"predict_dhbm": 0.1, "gsi": 0.01, "gsi_dhbm": 0.01, "nmr_dhbm": 1.0, "nmr_r_dhbm": 1.0,
        "predict_p_b": 0.2, "gsi_p_b": 0.02, "nmr_p_b": 2.0, "nmr_r_p_b": 2.0,
        "ens_gwme_v1": 0.004, "ens_gwme_v2": 0.005, "ens_mean_v1": 0.006, "ens_mean_v2": 0.007}


def _fake_stages(monkeypatch, rel_of: dict[str, float]) -> list[dict]:
    """Every heavy run replaced: a stage's 'detections' are its folder name, a summary's
    A3DP-Rel is ``rel_of[folder]``; -> the ensemble calls made."""
    calls: list[dict] = []
    monkeypatch.setattr(ab, "predict", lambda data, ck, out, **k: None)
    monkeypatch.setattr(ab, "run_refine", lambda data, src, out, *a, **k: ({"f": out.name}, 0))
    monkeypatch.setattr(ab, "stage_seconds", lambda out: SECS[Path(out).name])
    monkeypatch.setattr(ab, "read_detections", lambda p: {"f": Path(p).name})

    def ensemble(files, data, out, votes, mean, **k):
        calls.append({"files": [Path(f).name for f in files], "votes": votes, "mean": mean,
                      "out": Path(out)})
        return {"f": Path(out).name}

    monkeypatch.setattr(ab, "ensemble", ensemble)

    def summary(sc, ds, res, seconds=None):
        r = rel_of.get(res["f"], 0.1)
        return {"rel": r, "abs": {"AP": r / 2}, "errors": [0.1], "seconds": seconds,
                "median_rel_t_error": 0.1, "iou": {}}

    monkeypatch.setattr(ab, "summary", summary)
    return calls


def test_section_2b_scores_every_variant_on_validation_and_chooses_the_best(
        tmp_path, monkeypatch) -> None:
    calls = _fake_stages(monkeypatch, {"ens_mean_v1": 0.25, "ens_gwme_v2": 0.24,
                                       "nmr_p_b": 0.2})
    vds = types.SimpleNamespace(image_ids=["a", "b"])
    sec = ab.gwme_section(tmp_path / "d", vds, None, tmp_path, {"DHBM": Path("/d.pt"),
                                                                "B": Path("/b.pt")}, 1)
    assert [c["out"].parent for c in calls] == [tmp_path / "val" / "gwme"] * 4  # validation
    assert {(c["votes"], c["mean"]) for c in calls} == {(1, False), (1, True), (2, False),
                                                        (2, True)}
    assert all(c["files"] == ["nmr_dhbm", "nmr_p_b"] for c in calls)
    v = sec["variants"]
    assert set(v) == {"DHBM alone", "B alone", "GWME, N_v = 1 of 2", "GWME, N_v = 2 of 2",
                      "mean ensemble, N_v = 1 of 2", "mean ensemble, N_v = 2 of 2"}
    assert v["B alone"]["rel"] == 0.2 and v["B alone"]["seconds"] == pytest.approx(2.22)
    assert v["mean ensemble, N_v = 1 of 2"]["seconds"] == pytest.approx(1.11 + 2.22 + 0.006)
    assert sec["chosen"]["name"] == "mean ensemble, N_v = 1 of 2"
    assert sec["paper"] == "GWME, N_v = 2 of 2" and sec["stage default"] == "GWME, N_v = 2 of 2"
    m = sec["members"]["B"]
    assert m["checkpoint"] == "/b.pt" and m["tag"] == "p_b"
    assert m["rows"]["+ GSI + NMR"]["rel"] == 0.2 and "errors" not in m["rows"]["predict"]
    md = ablation_markdown({"commands": "x", "sections": {"2b": sec}})
    assert "**Chosen: mean ensemble, N_v = 1 of 2**" in md
    assert "This differs from the paper, which merges with GWME and N_v = N_m" in md
    assert "B (`/b.pt`)" in md and "ckpt_s1" not in md


def _fake_held_out(tmp_path, monkeypatch, chosen: dict, rel_of: dict[str, float]):
    calls = _fake_stages(monkeypatch, rel_of)
    ds = types.SimpleNamespace(image_ids=["a"], load_image=lambda i: None, cars=lambda i: [])
    monkeypatch.setattr(ab.synth, "generate_dataset", lambda *a, **k: tmp_path / "h")
    monkeypatch.setattr(ab, "load_kaggle", lambda d: ds)
    monkeypatch.setattr(ab, "Scorer", lambda d: None)
    monkeypatch.setattr(ab, "score_thresholds", lambda sc, src: {"src": Path(src).name})
    monkeypatch.setattr(ab, "cdf_plot", lambda *a: None)
    monkeypatch.setattr(ab, "cv2", types.SimpleNamespace(imwrite=lambda *a: True))
    monkeypatch.setattr(ab, "write_overlays", lambda *a: None)
    monkeypatch.setattr(ab, "load_models", lambda d: {})

    def single(*a, **k):
        return {n: {"rel": 0.1, "abs": {"AP": 0.05}, "errors": [], "seconds": None}
                for n in ("DHBM", "+ GSI", "+ GSI + NMR (w. R)")}

    monkeypatch.setattr(ab, "_single_model_rows", single)

    def no_choosing(*a, **k):
        raise AssertionError("section 3 chose a variant")

    monkeypatch.setattr(ab, "choose_gwme", no_choosing)
    d = tmp_path / "d.pt"
    d.write_bytes(b"x")
    s3 = ab.held_out(5, tmp_path / "figs", tmp_path, {"DHBM": d}, 1, {"B": Path("/b.pt")},
                     chosen)
    return s3, calls


def test_section_3_runs_only_the_chosen_variant_with_every_members_rows(
        tmp_path, monkeypatch) -> None:
    chosen = {"name": "GWME, N_v = 1 of 2", "kind": "gwme", "votes": 1,
              "members": ["DHBM", "B"]}
    # on held-out the paper's N_v = 2 would score higher: it must not be run or chosen
    s3, calls = _fake_held_out(tmp_path, monkeypatch, chosen, {"ens_gwme_v2": 0.9,
                                                               "ens_gwme_v1": 0.3})
    assert [(c["votes"], c["mean"], c["out"].parent) for c in calls] == [
        (1, False, tmp_path / "held")]
    rows = s3["rows"]
    for n in ("DHBM", "+ GSI + NMR (w. R)", "B", "B + GSI", "B + GSI + NMR (w. R)"):
        assert n in rows  # a single-model row of every model it merges
    assert rows["B + GSI + NMR (w. R)"]["seconds"] == 2.0
    assert rows["+ GSI + NMR + GWME"]["rel"] == 0.3 and "mean ensemble" not in rows
    # its time: DHBM 0.1 + 0.01 + 1.0, B 0.2 + 0.02 + 2.0, the ensemble 0.004
    assert rows["+ GSI + NMR + GWME"]["seconds"] == pytest.approx(3.334)
    assert s3["gwme"]["seconds"]["ensemble"] == 0.004
    assert s3["score_thresholds"] == {"rows_of": "+ GSI + NMR + GWME",
                                      "by_threshold": {"src": "ens_gwme_v1"}}
    assert s3["detectors"] == ["DHBM", "B"] and s3["seconds_predict"]["predict B"] == 0.2
    md = "\n".join(gwme_held_out_lines(s3["gwme"]))
    assert "sum over the models it merges of their predict + GSI + NMR" in md
    assert "(3.334)" in md and "DHBM 1.110, B 2.220" in md
    assert "the variant used here is GWME, N_v = 1 of 2" in md


def test_section_3_with_a_single_member_chosen_adds_no_ensemble(tmp_path, monkeypatch) -> None:
    chosen = {"name": "B alone", "kind": "single", "votes": 1, "members": ["B"]}
    s3, calls = _fake_held_out(tmp_path, monkeypatch, chosen, {})
    assert calls == [] and "+ GSI + NMR + GWME" not in s3["rows"]
    assert s3["score_thresholds"]["rows_of"] == "B + GSI + NMR (w. R)"
    assert s3["score_thresholds"]["by_threshold"] == {"src": "nmr_r_p_b"}
    assert s3["gwme"]["seconds"]["total"] == pytest.approx(2.22)


# --- the partners' remake command (experiments/make_demo_detector.py --seed N --export PATH) ----

def test_a_partner_seed_changes_only_the_bases_seed_and_never_the_shipped_asset(
        tmp_path, monkeypatch, capsys) -> None:
    mod = _script("make_demo_detector")
    assert mod.train_args(0) == mod.TRAIN_ARGS
    one = mod.train_args(1)
    i = one.index("--seed")
    base = mod.TRAIN_ARGS
    assert one[i + 1] == "1" and one[:i] + one[i + 2:] == base[:i] + base[i + 2:]
    # the shipped asset's side files keep their names; a partner's sit beside its export
    assert {p.name for p in mod.side_files(mod.DEMO_CHECKPOINT).values()} == {
        "detector_demo_log.csv", "detector_demo_log.png", "detector_demo_quality.md",
        "detector_demo_identity.md"}
    side = mod.side_files(tmp_path / "detector_s1.pt")
    assert all(p.parent == tmp_path and p.name.startswith("detector_s1_") for p in side.values())

    def no_work(*a, **k):
        raise AssertionError("work started")

    monkeypatch.setattr(mod, "generate_dataset", no_work)
    monkeypatch.setattr(mod.subprocess, "run", no_work)
    for argv in (["--seed", "1"], ["--seed", "1", "--export", str(mod.DEMO_CHECKPOINT)],
                 ["--seed", "-1", "--export", str(tmp_path / "d.pt")]):
        with pytest.raises(SystemExit) as e:
            mod.main(["--work", str(tmp_path), *argv])
        err = capsys.readouterr().err.strip().splitlines()
        assert e.value.code == 2 and "error: --seed" in err[-1]


def test_a_partner_trains_in_its_own_folders_and_exports_where_asked(tmp_path,
                                                                      monkeypatch) -> None:
    mod = _script("make_demo_detector")
    runs, exports = [], []
    monkeypatch.setattr(mod, "generate_dataset", lambda out, *a, **k: out)
    monkeypatch.setattr(mod.subprocess, "run", lambda cmd, check: runs.append(cmd))

    def export(src, dst, half):
        exports.append((Path(src), Path(dst)))
        Path(dst).write_bytes(b"x")

    monkeypatch.setattr(mod, "export_checkpoint", export)
    out = tmp_path / "p" / "detector_s1.pt"
    assert mod.main(["--work", str(tmp_path), "--seed", "1", "--export", str(out)]) == 0
    train, ident = runs
    assert train[train.index("--out") + 1] == str(tmp_path / "ckpt_demo_s1")
    assert train[train.index("--seed") + 1] == "1"
    assert ident[ident.index("--out") + 1] == str(tmp_path / "ckpt_identity_s1")
    assert exports == [(tmp_path / "ckpt_demo_s1", tmp_path / "detector_base_s1.pt"),
                       (tmp_path / "ckpt_identity_s1", out)]
    assert mod.DEMO_CHECKPOINT.resolve() not in {d.resolve() for _, d in exports}
