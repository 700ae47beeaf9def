"""The mutation check (nmr6d.study.mutation, experiments/mutation_check.py): the fixed list
fits the tree (every snippet applies exactly once, the mutated file compiles, the named tests
exist; nothing is run), and the machinery, on a toy repository: a caught mutant, a survivor,
a timeout, a baseline that fails, and the tree left as it was."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from nmr6d.study.mutants import MUTATIONS
from nmr6d.study.mutation import (
    CAUGHT,
    SURVIVED,
    TIMEOUT,
    Mutation,
    MutationError,
    check_mutations,
    run_check,
    select,
)

ROOT = Path(__file__).resolve().parents[1]


def test_the_list_fits_the_tree() -> None:
    assert len(MUTATIONS) >= 40
    check_mutations(MUTATIONS, ROOT)  # ids, snippets once, compiles, tests exist
    areas = {m.area for m in MUTATIONS}
    for area in ("kernels-adjoint", "soft-iou", "gsi", "nmr-final-check", "gwme", "fusion",
                 "resume-keys", "detections-format", "metrics"):
        assert area in areas
    # every mutation changes its file, and only where its snippet was
    for m in MUTATIONS:
        text = (ROOT / m.file).read_text()
        mutated = m.apply(text)
        assert mutated != text and len(mutated) - len(text) == len(m.replace) - len(m.find)


def test_apply_and_select_name_the_mutation() -> None:
    m = Mutation("toy", "a", "f.py", "x = 1", "x = 2", "one", ("tests",))
    assert m.apply("y = 0\nx = 1\n") == "y = 0\nx = 2\n"
    with pytest.raises(MutationError, match="mutation toy: its snippet is not found in f.py"):
        m.apply("y = 0\n")
    with pytest.raises(MutationError, match="mutation toy: its snippet is found 2 times"):
        m.apply("x = 1\nx = 1\n")
    assert [x.id for x in select(MUTATIONS, only=["gsi-fx-fy"])] == ["gsi-fx-fy"]
    assert {x.area for x in select(MUTATIONS, areas=["gwme"])} == {"gwme"}
    with pytest.raises(MutationError, match="unknown mutation id or area: nope"):
        select(MUTATIONS, only=["nope"])


_MOD = "def add(a, b):\n    return a + b\n\n\ndef sign(x):\n    return 1 if x >= 0 else -1\n"
_TEST = ("from toy import add, sign\n\n\ndef test_add():\n    assert add(2, 3) == 5\n\n\n"
         "def test_sign():\n    assert sign(2) == 1\n")


def _toy_repo(root: Path) -> Path:
    (root / "toy").mkdir(parents=True)
    (root / "toy" / "__init__.py").write_text(_MOD)
    (root / "tests").mkdir()
    (root / "tests" / "test_toy.py").write_text(_TEST)
    subprocess.run(["git", "init", "-q"], cwd=root, check=True)
    return root


def test_a_toy_run(tmp_path: Path) -> None:
    root = _toy_repo(tmp_path / "repo")
    f = "toy/__init__.py"
    muts = [
        Mutation("add-minus", "toy", f, "return a + b", "return a - b", "sign flip",
                 ("tests/test_toy.py",)),
        Mutation("sign-zero", "toy", f, "x >= 0", "x > 0", "< for <=",
                 ("tests/test_toy.py::test_sign",)),  # sign(0) is never tested: survives
    ]
    hang = Mutation("add-hangs", "toy", f, "return a + b", "while True:\n        pass",
                    "an endless loop", ("tests/test_toy.py",))
    logs: list[str] = []
    rep = run_check(muts, root, timeout=120, log=logs.append, packages=("toy",))
    rep.outcomes += run_check([hang], root, timeout=3, log=logs.append,
                              packages=("toy",)).outcomes
    got = {o.id: (o.status, o.first_failure) for o in rep.outcomes}
    assert got["add-minus"] == (CAUGHT, "tests/test_toy.py::test_add")
    assert got["sign-zero"] == (SURVIVED, "")
    assert got["add-hangs"][0] == TIMEOUT
    assert (root / f).read_text() == _MOD  # the tree is only read
    s = rep.summary()
    assert s["all"] == {"mutations": 3, CAUGHT: 1, TIMEOUT: 1, SURVIVED: 1,
                        "caught_fraction": 2 / 3}
    table = rep.table()
    assert "| toy | 3 | 1 | 1 | 1 | 67 % |" in table and "- `sign-zero`" in table
    # a baseline that fails stops the check before any mutation, naming the test
    (root / "tests" / "test_toy.py").write_text(_TEST.replace("== 5", "== 6"))
    with pytest.raises(MutationError, match="do not pass on the unmutated tree.*test_add"):
        run_check(muts[:1], root, timeout=10, log=logs.append, packages=("toy",))


def test_the_command_line_lists_and_refuses_unknown_ids(capsys) -> None:
    run = [sys.executable, str(ROOT / "experiments" / "mutation_check.py")]
    out = subprocess.run(run + ["--list"], capture_output=True, text=True, cwd=ROOT,
                         env={"PYTHONPATH": str(ROOT), "PATH": ""}, timeout=120)
    assert out.returncode == 0 and f"{len(MUTATIONS)} mutations" in out.stdout
    bad = subprocess.run(run + ["--only", "nope"], capture_output=True, text=True, cwd=ROOT,
                         env={"PYTHONPATH": str(ROOT), "PATH": ""}, timeout=120)
    assert bad.returncode == 2
    assert bad.stderr.strip() == ("mutation_check: error: unknown mutation id or area: nope "
                                  "(--list shows them)")
