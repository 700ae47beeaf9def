"""The command line: lazy stage imports and the one error path (one line, exit code 2)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from nmr6d.cli import COMMANDS, build_parser, main
from nmr6d.errors import UsageError, user_message


def test_help_imports_no_stage():
    code = ("import sys; from nmr6d.cli import build_parser\n"
            "try:\n    build_parser(['--help']).parse_args(['--help'])\n"
            "except SystemExit:\n    pass\n"
            "heavy = [m for m in ('torch', 'warp', 'cv2', 'nmr6d.demo', 'nmr6d.train') "
            "if m in sys.modules]\nprint('HEAVY', heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert "HEAVY []" in out
    assert all(name in out for name in COMMANDS)


def test_parser_without_argv_registers_every_command():
    p = build_parser()
    sub = next(a for a in p._actions if a.dest == "command")
    assert set(sub.choices) == set(COMMANDS)
    for name, parser in sub.choices.items():
        assert parser.get_default("func") is not None, name


def test_missing_file_is_one_line_and_exit_2(tmp_path, capsys):
    missing = tmp_path / "nope.csv"
    assert main(["eval", "--gt", str(missing), "--pred", str(missing), "--metric", "rel"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope.csv" in err[0] and err[0].startswith("nmr6d eval: error:")


def test_user_message_names_the_file():
    e = FileNotFoundError(2, "No such file or directory", "/x/y.json")
    assert user_message(e) == "/x/y.json: No such file or directory"
    assert user_message(UsageError("a\nb")) == "a b"
    assert "nested" in user_message(RecursionError())


def test_unknown_command_is_argparse_usage_error(capsys):
    with pytest.raises(SystemExit) as e:
        main(["frobnicate"])
    assert e.value.code == 2


def test_lazy_package_exports_load_on_first_use():
    """nmr6d.refine / .synth / .train export their names lazily (nmr6d.lazy): a name loads its
    module on first use and is cached, a submodule is an attribute, an unknown name is an
    AttributeError naming the package; importing the packages loads neither torch nor Warp."""
    import subprocess
    import sys

    code = ("import sys\nimport nmr6d.refine as r, nmr6d.synth as s, nmr6d.train as t\n"
            "print('HEAVY', sorted(m for m in ('torch', 'warp') if m in sys.modules))\n"
            "from nmr6d.refine.types import RefineConfig\n"
            "from nmr6d.checkpoint import load_checkpoint\n"
            "assert r.RefineConfig is RefineConfig and 'RefineConfig' in vars(r)\n"
            "assert t.load_checkpoint is load_checkpoint\n"
            "assert t.loop.__name__ == 'nmr6d.train.loop'\n"
            "assert s.render.__name__ == 'nmr6d.synth.render' and 'render' in dir(s)\n"
            "try:\n    s.nope\nexcept AttributeError as e:\n    print('ERR', e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120).stdout
    assert "HEAVY []" in out
    assert "ERR module 'nmr6d.synth' has no attribute 'nope'" in out
