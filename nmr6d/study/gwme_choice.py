"""GWME chosen on the validation split: the ensemble's members, its variants, the rule that picks
one, and the time a merged row costs.

The members are the shipped detector ``"DHBM"`` and the partners given as ``NAME=PATH``
(:func:`parse_partners`); each member's folders are tagged by :func:`member_tag`. The variants
(:func:`variants`) are every member alone and, over all members, N_v = 1..N_m votes with GWME's
IoU weights or the plain mean; :func:`choose_gwme` picks one from validation rows only, and
:func:`merged_seconds` is what a merged row costs per image (every member's predict, GSI and
NMR, and the ensemble's own work). The runs: :mod:`nmr6d.study.ablation`.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from nmr6d.checkpoint import checkpoint_file
from nmr6d.errors import UsageError

MAIN = "DHBM"  # the shipped detector: always a member
RESERVED = (MAIN, "DHBM w/o BWL")  # names of the ablation's own detectors
KINDS = ("single", "gwme", "mean")

RULE = ("the best validation A3DP-Rel over every member alone and every ensemble variant "
        "(N_v = 1..N_m, GWME's IoU weights or the mean); ties go to the higher A3DP-Abs, then "
        "to fewer models merged (a single model before an ensemble), then to fewer votes, then "
        "to GWME before the mean")


def member_tag(name: str) -> str:
    """The folder-name form of a member's name: ``dhbm`` for :data:`MAIN`, else ``p_`` and the
    name lower-cased with every run of other characters than a-z, 0-9 made one ``_`` (so no
    separator, dot or space reaches a path, and a partner never takes a folder of the
    ablation's own detectors). UsageError when nothing is left."""
    if name == MAIN:
        return "dhbm"
    slug = re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_")
    if not slug:
        raise UsageError(f"--partner {name!r}: the name needs a letter or digit")
    return f"p_{slug}"


def parse_partners(specs: Iterable[str] | None, default: Mapping[str, Path]) -> dict[str, Path]:
    """The partners of ``--partner NAME=PATH`` (repeatable; the order kept), or, when none is
    given, those of ``default`` whose checkpoint exists; paths made absolute. UsageError (one
    line naming the argument) for a spec without ``=``, an empty name, a reserved or repeated
    name, two names with the same folder tag, or a path whose checkpoint (the file, or a folder's
    ``last.pt``) does not exist."""
    specs = list(specs or [])
    if not specs:
        return {n: Path(p).resolve() for n, p in default.items()
                if checkpoint_file(p).is_file()}
    out: dict[str, Path] = {}
    tags: dict[str, str] = {}
    for s in specs:
        name, eq, path = s.partition("=")
        name = name.strip()
        if not eq or not path:
            raise UsageError(f"--partner {s!r}: expected NAME=PATH (a name, '=', a checkpoint)")
        if not name:
            raise UsageError(f"--partner {s!r}: the name before '=' is empty")
        if name in RESERVED:
            raise UsageError(f"--partner {s!r}: {name!r} is the ablation's own detector; "
                             f"give the partner another name")
        if name in out:
            raise UsageError(f"--partner {s!r}: the name {name!r} is given twice")
        tag = member_tag(name)
        if tag in tags:
            raise UsageError(f"--partner {s!r}: {name!r} and {tags[tag]!r} share the folder "
                             f"tag {tag!r}; rename one")
        f = checkpoint_file(path)
        if not f.is_file():
            raise UsageError(f"--partner {s!r}: checkpoint not found: {f}")
        out[name], tags[tag] = Path(path).resolve(), name
    return out


def check_choice(sec2b: Mapping[str, Any] | None, members: Mapping[str, Path]) -> dict[str, Any]:
    """Section 2b's choice (``sec2b``, as the report holds it), when it was made over exactly
    these ``members`` (names, order and checkpoint paths); UsageError otherwise (section 3
    never chooses: run section 2b with the same partners first)."""
    if not sec2b or "chosen" not in sec2b:
        raise UsageError("section 3 uses the GWME variant section 2b chose on the validation "
                         "set: run --sections 2b (with the same --partner arguments) first")
    have = {n: m.get("checkpoint") for n, m in sec2b.get("members", {}).items()}
    want = {n: str(p) for n, p in members.items()}
    if list(have) != list(want) or have != want:
        raise UsageError(f"section 2b chose among {have}, this run's members are {want}: run "
                         f"--sections 2b with these --partner arguments first")
    return dict(sec2b["chosen"])


def variant_name(kind: str, votes: int, members: list[str]) -> str:
    """The row name of a variant: ``"DHBM alone"``, ``"GWME, N_v = 2 of 3"``, ``"mean
    ensemble, N_v = 2 of 3"``."""
    if kind == "single":
        return f"{members[0]} alone"
    what = "GWME" if kind == "gwme" else "mean ensemble"
    return f"{what}, N_v = {votes} of {len(members)}"


def variants(members: list[str]) -> list[dict[str, Any]]:
    """Every candidate: each member alone, then over all members (when there are at least
    two) N_v = 1..N_m with GWME's weights and with the mean. Each is ``{"name", "kind",
    "votes", "members"}``."""
    out = [{"name": variant_name("single", 1, [m]), "kind": "single", "votes": 1,
            "members": [m]} for m in members]
    if len(members) >= 2:
        for n in range(1, len(members) + 1):
            for kind in ("gwme", "mean"):
                out.append({"name": variant_name(kind, n, members), "kind": kind, "votes": n,
                            "members": list(members)})
    return out


def choose_gwme(rows: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """The variant :data:`RULE` picks from the VALIDATION rows ``rows`` (name -> a variant of
    :func:`variants` with its ``summary`` keys ``rel`` and ``abs.AP``); -> the variant's
    ``{"name", "kind", "votes", "members", "rel", "abs", "rule"}``. ValueError when empty."""
    if not rows:
        raise ValueError("no GWME variant to choose from")

    def key(n: str) -> tuple:
        r = rows[n]
        return (r["rel"], r["abs"]["AP"], -len(r["members"]), -r["votes"], r["kind"] == "gwme")

    best = max(rows, key=key)  # max keeps the first of equal keys: the variants' order
    r = rows[best]
    return {"name": best, "kind": r["kind"], "votes": r["votes"], "members": list(r["members"]),
            "rel": r["rel"], "abs": r["abs"]["AP"], "rule": RULE}


def merged_seconds(stages: Mapping[str, Mapping[str, float | None]],
                   ensemble: float | None) -> dict[str, Any]:
    """Seconds per image of a merged row: ``stages[member]`` the member's ``predict``, ``gsi``
    and ``nmr`` stage seconds per image, ``ensemble`` the ensemble's own (None: a single
    model). -> ``{"members": {m: their sum}, "ensemble", "total"}`` (a missing time counts
    0)."""
    per = {m: float(sum(v or 0.0 for v in s.values())) for m, s in stages.items()}
    return {"members": per, "ensemble": ensemble,
            "total": sum(per.values()) + float(ensemble or 0.0)}


__all__ = ["KINDS", "MAIN", "RULE", "check_choice", "choose_gwme", "member_tag", "merged_seconds",
           "parse_partners", "variant_name", "variants"]
