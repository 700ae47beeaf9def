"""A mutation check of the test suite: inject one small, plausible bug at a time into a copy of
the source tree and see whether the tests meant to guard that code fail
(``experiments/mutation_check.py``; the fixed list of bugs: :mod:`nmr6d.study.mutants`).

A :class:`Mutation` names a file, an exact snippet of it (which must occur exactly once) and
its replacement, the area of the code, the real bug it models and the tests to run (pytest
node ids or files, relative to the repository root). :func:`check_mutations` validates a list
against a tree without running anything. :func:`run_check` copies the tree's files (git's
tracked and untracked-but-not-ignored ones) into temporary folders, runs the selected tests
once on the unmutated copy (a failure there makes every result meaningless: it stops), then
per mutation writes the mutated file into a copy, runs its tests in a subprocess whose
``PYTHONPATH`` is the copy (``-x``: the first failure ends it; no bytecode written, so a
restored file is never shadowed by a mutant's ``.pyc``), restores the file and records
caught / survived / timeout. The tree itself is only read; that it is unchanged afterwards is
checked.
"""

from __future__ import annotations

import fnmatch
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

CAUGHT, SURVIVED, TIMEOUT = "caught", "survived", "timeout"


class MutationError(ValueError):
    """A mutation that cannot be applied (its snippet is missing or ambiguous), a malformed
    list, or a tree whose tests fail unmutated: the message names the mutation or the test."""


@dataclass(frozen=True)
class Mutation:
    """One injected bug. ``file``: path relative to the repository root; ``find``: an exact
    snippet that occurs once in it; ``replace``: what it becomes; ``area``: the code it hits;
    ``bug``: one line, the real mistake it models; ``tests``: pytest node ids or files
    (``tests/test_x.py::test_y``; a ``*`` pattern matches files, none matching leaves the
    mutation without tests: survived); ``issue``: named in issue 28's list of bugs no test
    noticed."""

    id: str
    area: str
    file: str
    find: str
    replace: str
    bug: str
    tests: tuple[str, ...]
    issue: bool = False

    def apply(self, text: str) -> str:
        """``text`` (the file's) with the snippet replaced; MutationError naming the mutation
        unless the snippet occurs exactly once."""
        n = text.count(self.find)
        if n != 1:
            where = "not found in" if n == 0 else f"found {n} times in"
            raise MutationError(f"mutation {self.id}: its snippet is {where} {self.file} "
                                f"(must occur exactly once): {self.find.strip()[:80]!r}")
        return text.replace(self.find, self.replace, 1)


@dataclass
class Outcome:
    """What the tests made of one mutation: ``status`` caught / survived / timeout, the first
    failing test (or why none ran), seconds, and the tests it ran."""

    id: str
    area: str
    file: str
    bug: str
    issue: bool
    status: str
    first_failure: str
    seconds: float
    tests: list[str] = field(default_factory=list)


# ------------------------------------------------------------------------------------------
# The list, checked against a tree
# ------------------------------------------------------------------------------------------


def select(mutations: Sequence[Mutation], only: Iterable[str] | None = None,
           areas: Iterable[str] | None = None) -> list[Mutation]:
    """The mutations with the given ids and / or in the given areas (all when neither);
    MutationError naming an unknown id or area."""
    by_id = {m.id: m for m in mutations}
    known_areas = {m.area for m in mutations}
    only, areas = list(only or []), list(areas or [])
    bad = [i for i in only if i not in by_id] + [a for a in areas if a not in known_areas]
    if bad:
        raise MutationError(f"unknown mutation id or area: {', '.join(bad)} (--list shows "
                            f"them)")
    if not only and not areas:
        return list(mutations)
    return [m for m in mutations if m.id in only or m.area in areas]


def test_files(root: Path, m: Mutation) -> list[str]:
    """``m.tests`` with ``*`` patterns expanded to the files of ``root`` they match (sorted)."""
    out: list[str] = []
    for t in m.tests:
        if "*" in t:
            folder, pat = os.path.split(t)
            d = root / folder
            out += sorted(f"{folder}/{p.name}" for p in d.glob("*")
                          if fnmatch.fnmatch(p.name, pat)) if d.is_dir() else []
        else:
            out.append(t)
    return out


def _read(path: Path) -> str:
    return path.read_bytes().decode("utf-8")  # newlines as they are


_DEF = re.compile(r"^(?:async )?def (\w+)|^class (\w+)", re.M)


def check_mutations(mutations: Sequence[Mutation], root: str | os.PathLike) -> None:
    """MutationError naming the first problem of the list against the tree at ``root``: ids
    unique; a file that exists; a snippet that occurs exactly once and a replacement that
    differs from it; a Python file that still compiles mutated; tests whose files exist and
    whose named test functions are defined there. Runs nothing."""
    root = Path(root)
    seen: set[str] = set()
    for m in mutations:
        if not re.fullmatch(r"[a-z0-9][a-z0-9-]*", m.id) or m.id in seen:
            raise MutationError(f"mutation {m.id!r}: ids must be unique, lower case, digits "
                                f"and '-'")
        seen.add(m.id)
        if not (m.area and m.bug and m.tests) or "\n" in m.bug:
            raise MutationError(f"mutation {m.id}: needs an area, a one-line bug and tests")
        if m.find == m.replace:
            raise MutationError(f"mutation {m.id}: the replacement equals the snippet")
        path = root / m.file
        if not path.is_file():
            raise MutationError(f"mutation {m.id}: no file {m.file}")
        mutated = m.apply(_read(path))
        if path.suffix == ".py":
            try:
                compile(mutated, m.file, "exec")
            except SyntaxError as e:
                raise MutationError(f"mutation {m.id}: {m.file} does not compile mutated "
                                    f"(line {e.lineno}: {e.msg})") from None
        for t in test_files(root, m):
            fname, _, node = t.partition("::")
            tf = root / fname
            if not tf.is_file():
                raise MutationError(f"mutation {m.id}: no test file {fname}")
            name = node.split("::")[0].split("[")[0]
            if name and name not in {a or b for a, b in _DEF.findall(_read(tf))}:
                raise MutationError(f"mutation {m.id}: {fname} defines no {name}")


# ------------------------------------------------------------------------------------------
# Copies of the tree, pytest in a subprocess
# ------------------------------------------------------------------------------------------


def tree_files(root: Path) -> list[str]:
    """The files of the checkout at ``root``: git's tracked and untracked-but-not-ignored ones
    (what the working tree holds, without build outputs and caches)."""
    try:
        out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=root,
                             capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError) as e:
        raise MutationError(f"{root}: cannot list the tree's files with git ({e})") from None
    return [f for f in out.decode("utf-8").split("\0") if f and (root / f).is_file()]


def tree_state(root: Path) -> str:
    """``git status --porcelain`` of the tree: compared before and after a check."""
    return subprocess.run(["git", "status", "--porcelain"], cwd=root, capture_output=True,
                          text=True).stdout


def describe(root: Path) -> str:
    """The tree's commit (short) and whether it has uncommitted changes."""
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root,
                          capture_output=True, text=True).stdout.strip() or "unknown"
    return head + (" + uncommitted changes" if tree_state(root).strip() else "")


def copy_tree(root: Path, files: Sequence[str], dest: Path) -> Path:
    """Copy ``files`` (relative to ``root``) into the new folder ``dest``."""
    for f in files:
        (dest / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(root / f, dest / f)
    return dest


def _env(copy: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(copy)  # the copy only: never the tree the check was started in
    env["PYTHONDONTWRITEBYTECODE"] = "1"  # a restored file is never shadowed by a mutant .pyc
    return env


PACKAGES = ("nmr6d", "kernels")


def check_imports(copy: Path, packages: Sequence[str] = PACKAGES) -> None:
    """MutationError unless ``packages`` import from the copy (not from an installed or
    another checkout)."""
    code = "; ".join(f"import {p}; print({p}.__file__)" for p in packages)
    r = subprocess.run([sys.executable, "-c", code], cwd=copy, env=_env(copy),
                       capture_output=True, text=True, timeout=300)
    paths = r.stdout.split()
    if r.returncode != 0 or len(paths) != len(packages) or not all(
            Path(p).resolve().is_relative_to(copy.resolve()) for p in paths):
        raise MutationError(f"the copy's packages do not import from the copy {copy} "
                            f"(got {paths or r.stderr.strip()[-300:]})")


_IN_TEST = re.compile(r'File ".*?/(tests/[\w/]+\.py)", line \d+ in (test_\w+)')
_FAILED = re.compile(r"^(?:FAILED|ERROR) (.+?)(?: - .*)?$", re.M)


def run_pytest(copy: Path, tests: Sequence[str], timeout: float) -> tuple[str, str, float]:
    """The tests on the copy (``-x``) -> (status, first failure or reason, seconds): caught
    when a test fails or errors, or the process dies of a signal; survived when all pass;
    timeout past ``timeout`` seconds (the process group is killed). MutationError when
    pytest finds no such tests (a broken selection)."""
    cmd = [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-x", "-rfE",
           "--no-header", *tests]
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, cwd=copy, env=_env(copy), stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        out, _ = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        p.communicate()
        return TIMEOUT, f"no result within {timeout:g} s", time.perf_counter() - t0
    except BaseException:  # interrupted: the tests' own session goes too
        os.killpg(p.pid, signal.SIGKILL)
        p.wait()
        raise
    secs = time.perf_counter() - t0
    rc = p.returncode
    if rc == 0:
        return SURVIVED, "", secs
    if rc in (4, 5):  # usage error, no tests collected
        tail = out.strip().splitlines()[-3:]
        raise MutationError(f"pytest {' '.join(tests)}: no such tests ({' | '.join(tail)})")
    hit = _FAILED.search(out)
    if hit:
        return CAUGHT, hit.group(1), secs
    if rc < 0:  # faulthandler's traceback names the test that was running
        where = _IN_TEST.findall(out)
        at = f" in {where[-1][0]}::{where[-1][1]}" if where else ""
        return CAUGHT, f"crashed ({signal.Signals(-rc).name}){at}", secs
    last = out.strip().splitlines()[-1:] or [f"exit {rc}"]
    return CAUGHT, f"exit {rc}: {last[0][:120]}", secs


# ------------------------------------------------------------------------------------------
# The check
# ------------------------------------------------------------------------------------------


@dataclass
class Report:
    """A check's result: the tree it ran on, the baseline's seconds, one outcome per mutation,
    the wall time."""

    tree: str
    baseline_seconds: float
    outcomes: list[Outcome]
    seconds: float
    jobs: int
    command: str = ""
    note: str = ""

    def summary(self) -> dict[str, dict[str, Any]]:
        """Per area and ``"all"``: counts of each status and the caught fraction (a timeout
        counts as caught)."""
        groups: dict[str, list[Outcome]] = {}
        for o in self.outcomes:
            groups.setdefault(o.area, []).append(o)
        groups["all"] = list(self.outcomes)
        out = {}
        for area, os_ in groups.items():
            n = len(os_)
            c = {s: sum(o.status == s for o in os_) for s in (CAUGHT, TIMEOUT, SURVIVED)}
            out[area] = {"mutations": n, **c,
                         "caught_fraction": (c[CAUGHT] + c[TIMEOUT]) / n if n else None}
        return out

    def to_json(self) -> dict[str, Any]:
        return {"tree": self.tree, "command": self.command, "jobs": self.jobs, "note": self.note,
                "baseline_seconds": round(self.baseline_seconds, 1),
                "seconds": round(self.seconds, 1), "summary": self.summary(),
                "outcomes": [asdict(o) | {"seconds": round(o.seconds, 1)}
                             for o in self.outcomes]}

    def table(self) -> str:
        """Markdown: the summary per area, then one row per mutation, then the survivors."""
        s = self.summary()
        lines = [f"Tree: {self.tree}. {len(self.outcomes)} mutations, {self.jobs} job(s), "
                 f"{self.seconds / 60:.1f} min (the unmutated baseline "
                 f"{self.baseline_seconds:.0f} s)." + (f" Note: {self.note}." if self.note else ""),
                 "",
                 "| area | mutations | caught | timeout | survived | caught % |",
                 "|---|---|---|---|---|---|"]
        for area, r in s.items():
            name = "**all**" if area == "all" else area
            lines.append(f"| {name} | {r['mutations']} | {r[CAUGHT]} | {r[TIMEOUT]} | "
                         f"{r[SURVIVED]} | {100 * r['caught_fraction']:.0f} % |")
        lines += ["", "| id | area | bug it models | result | first failing test | s |",
                  "|---|---|---|---|---|---|"]
        for o in self.outcomes:
            star = " (issue 28)" if o.issue else ""
            f = o.first_failure if len(o.first_failure) <= 90 else o.first_failure[:87] + "..."
            ff = f"`{f}`" if f else "-"
            lines.append(f"| {o.id} | {o.area} | {o.bug}{star} | {o.status} | {ff} | "
                         f"{o.seconds:.1f} |")
        surv = [o for o in self.outcomes if o.status == SURVIVED]
        if surv:
            lines += ["", "Survivors (no selected test noticed the bug):", ""]
            lines += [f"- `{o.id}` ({o.file}): {o.bug}" for o in surv]
        return "\n".join(lines)


def run_check(mutations: Sequence[Mutation], root: str | os.PathLike, *, jobs: int = 1,
              timeout: float = 300.0, log: Callable[[str], None] = print,
              packages: Sequence[str] = PACKAGES) -> Report:
    """Run every mutation of ``mutations`` against the tree at ``root`` (see the module docs)
    in ``jobs`` parallel copies. MutationError when the list does not fit the tree, when the
    copy does not import its ``packages`` from itself, or when the selected tests fail
    unmutated (naming the first failing test)."""
    root = Path(root).resolve()
    check_mutations(mutations, root)
    before = tree_state(root)
    files = tree_files(root)
    tic = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="nmr6d_mutation_") as tmp:
        copies = [copy_tree(root, files, Path(tmp) / f"copy{k}") for k in range(max(1, jobs))]
        check_imports(copies[0], packages)
        selected = list(dict.fromkeys(t for m in mutations for t in test_files(root, m)))
        log(f"baseline: the {len(selected)} selected test entries on the unmutated tree ...")
        status, first, base_s = run_pytest(copies[0], selected, max(120.0, 3 * timeout))
        if status != SURVIVED:
            raise MutationError(f"the selected tests do not pass on the unmutated tree "
                                f"({status}: {first or 'see pytest'}); a mutation check of "
                                f"them would mean nothing")
        log(f"baseline passed in {base_s:.0f} s")
        free: queue.Queue[Path] = queue.Queue()
        for c in copies:
            free.put(c)

        def one(m: Mutation) -> Outcome:
            copy = free.get()
            target = copy / m.file
            original = _read(target)
            tests = test_files(root, m)
            try:
                target.write_bytes(m.apply(original).encode("utf-8"))
                if tests:
                    status, first, secs = run_pytest(copy, tests, timeout)
                else:
                    status, first, secs = SURVIVED, "no test selected", 0.0
            finally:
                target.write_bytes(original.encode("utf-8"))
                free.put(copy)
            o = Outcome(m.id, m.area, m.file, m.bug, m.issue, status, first, secs, tests)
            log(f"{m.id:<28} {status:<8} {secs:6.1f} s  {first}")
            return o

        with ThreadPoolExecutor(max_workers=max(1, jobs)) as ex:
            outcomes = list(ex.map(one, mutations))
    rep = Report(describe(root), base_s, outcomes, time.perf_counter() - tic, max(1, jobs))
    if tree_state(root) != before:  # the check only reads the tree: someone else changed it
        rep.note = "the tree's git status changed during the check (not by the check)"
        log(f"warning: {rep.note}")
    return rep
