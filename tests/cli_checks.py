"""What the user-mistake tests assert of a refused command, in one place."""

from __future__ import annotations


def one_error(capsys, command: str, *culprits: str) -> str:
    """The single stderr line of a refused ``nmr6d command`` (nothing else on stderr, no
    traceback), naming each of ``culprits``."""
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    line = err[0]
    assert line.startswith(f"nmr6d {command}: error: ") and "Traceback" not in line, line
    for c in culprits:
        assert c in line, (c, line)
    return line
