"""Output folders: the one place that decides where a command may write, and what a stage is.

Every command that writes a folder (``synth``, ``predict``, ``refine``, ``ensemble``, ``run``
and each of its stages, ``train``) *claims* its ``--out`` first, before any work, through
:func:`claim` (or the :func:`stage` decorator, which claims for a stage function):

* ``--out`` must be a folder we can write: a file, a read-only or a full folder is one line
  naming ``--out`` (the marker is written first, so a write that fails, fails here);
* ``--out`` must not be, hold, or lie inside one of the command's inputs (a data folder, a
  detections file or stage folder, a checkpoint, a calibration file): writing there could
  replace the input;
* an existing folder must be empty or hold our own marker, :data:`MARKER`
  (``nmr6d_out.json``): a folder with files nmr6d did not write (a Kaggle download, a home
  folder) is refused;
* the marker names the command, its settings and its inputs' digests, and their hash, the
  stage's *identity* (:class:`Identity`). A rerun with the same identity resumes (the per-image
  results under ``images/`` are kept, :mod:`nmr6d.runner`); a rerun with other settings or
  inputs into a folder that holds results is refused, naming what differs: results are never
  replaced silently. (A folder that holds only the marker, e.g. after a run that stopped at a
  bad input, is free to take.)

The identity is the one key of a stage: :func:`nmr6d.runner.map_images` uses it as the resume
key of every image written under a claimed folder, ``nmr6d run`` skips a stage whose marker is
complete with the identity it would run (:func:`finished`), and the claim refuses a rerun
whose identity differs. A stage function's identity is made by :func:`stage` from *all* its
arguments (bar the ones that do not change a result: ``workers``, ``ray``, ``progress``) with
every input path replaced by the digest of what it names: a file by its content (SHA-256), a
folder (a data folder) by the relative path, size and content of every file in it (an image's
head and tail).
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import functools
import hashlib
import inspect
import json
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from nmr6d import fsutil
from nmr6d.errors import UsageError, user_message

MARKER = "nmr6d_out.json"
FORMAT = "nmr6d-output"
RESULT_DIRS = ("images",)  # per-image results: what makes a folder "hold results"

PathLike = str | os.PathLike

# --------------------------------------------------------------------------------------------
# Digests
# --------------------------------------------------------------------------------------------


_CACHE_FROM = 4 << 20  # bytes: larger files' digests are remembered (see file_digest)


def file_digest(path: PathLike) -> str:
    """A short content hash (SHA-256) of a file. A large one's (a checkpoint, which a stage
    and ``nmr6d run`` ask for several times) is remembered per path, inode, size and
    modification time; a small one is always read (a rewrite within the clock's tick would
    keep its size and time)."""
    st = os.stat(path)
    if st.st_size < _CACHE_FROM:
        return _content_digest.__wrapped__(os.fspath(path), 0, 0, 0)
    return _content_digest(os.path.abspath(path), st.st_ino, st.st_size, st.st_mtime_ns)


@functools.lru_cache(maxsize=64)
def _content_digest(path: str, ino: int, size: int, mtime_ns: int) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]


_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
_IMAGE_ENDS = 16 << 10  # bytes of an image's head and of its tail that its digest reads


def _file_fingerprint(p: Path, size: int) -> bytes:
    """What a folder digest takes of one file: the whole content, or for an image (a data
    folder can hold gigabytes of them) its size, head and tail (the JPEG/PNG header and the
    end of the data), so a rewrite of the same bytes or a copy keeps the digest and a changed
    or truncated image changes it."""
    h = hashlib.sha256()
    with open(p, "rb") as f:
        if p.suffix.lower() in _IMAGE_SUFFIXES and size > 2 * _IMAGE_ENDS:
            h.update(f.read(_IMAGE_ENDS))
            f.seek(-_IMAGE_ENDS, os.SEEK_END)
            h.update(f.read(_IMAGE_ENDS))
        else:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    return h.digest()


def folder_digest(path: PathLike) -> str:
    """A short hash of a folder's files: each one's relative path, size and content (an
    image's head and tail: :func:`_file_fingerprint`), not their modification times, so a
    regenerated or copied folder with the same bytes keeps its digest. Our own marker and
    hidden files are left out."""
    root = Path(path)
    h = hashlib.sha256()
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in sorted(filenames):
            if name.startswith(".") or name == MARKER:
                continue
            p = Path(dirpath) / name
            try:
                size = p.stat().st_size
                fp = _file_fingerprint(p, size)
            except OSError:
                continue
            h.update(f"{p.relative_to(root).as_posix()}\0{size}\0".encode() + fp + b"\n")
    return h.hexdigest()[:16]


def digest(path: PathLike | None) -> str | None:
    """The digest of what ``path`` names (a file's content, a folder's listing), or None when
    it does not exist (the stage itself then says so, naming it)."""
    if path is None:
        return None
    p = Path(path)
    if p.is_file():
        return file_digest(p)
    if p.is_dir():
        return "dir:" + folder_digest(p)
    return None


# --------------------------------------------------------------------------------------------
# Identity
# --------------------------------------------------------------------------------------------


def _jsonable(v: Any) -> Any:
    if hasattr(v, "to_json"):
        return _jsonable(v.to_json())
    if isinstance(v, os.PathLike):
        return os.fspath(v)
    if isinstance(v, Mapping):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return _jsonable(dataclasses.asdict(v))
    return v


@dataclasses.dataclass(frozen=True)
class Identity:
    """What a stage computes: its command, its settings (JSON) and its inputs (name -> digest,
    None for a missing input). Two runs with equal identities give the same results."""

    command: str
    settings: Mapping[str, Any]
    inputs: Mapping[str, str | None]

    @property
    def key(self) -> str:
        blob = json.dumps({"command": self.command, "settings": _jsonable(self.settings),
                           "inputs": dict(self.inputs)}, sort_keys=True, default=str)
        return hashlib.sha256(blob.encode("utf-8")).hexdigest()[:16]

    def differences(self, doc: Mapping[str, Any]) -> list[str]:
        """What differs between this identity and a marker's (its names, settings first)."""
        old_s = doc.get("settings") if isinstance(doc.get("settings"), Mapping) else {}
        old_i = doc.get("inputs") if isinstance(doc.get("inputs"), Mapping) else {}
        diff = [f"setting {k}" for k in _leaf_diff(_jsonable(self.settings), old_s, "")]
        old_d = {k: (v.get("digest") if isinstance(v, Mapping) else v) for k, v in old_i.items()}
        diff += [f"input {k}" for k in sorted(set(self.inputs) | set(old_d))
                 if self.inputs.get(k) != old_d.get(k)]
        if len(diff) > 4:
            diff = [*diff[:4], f"{len(diff) - 4} more"]
        return diff or ["its identity"]


def _leaf_diff(a: Any, b: Any, path: str) -> list[str]:
    """The dotted names of the leaves where two JSON values differ."""
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        return [d for k in sorted(set(a) | set(b), key=str)
                for d in _leaf_diff(a.get(k), b.get(k), f"{path}.{k}" if path else str(k))]
    same = json.dumps(a, sort_keys=True, default=str) == json.dumps(b, sort_keys=True,
                                                                    default=str)
    return [] if same else [path]


# --------------------------------------------------------------------------------------------
# Claims
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Claim:
    """A folder claimed by a command: its path, identity (None: the command keeps its own
    resume rules, as ``train`` does with its checkpoint) and marker document."""

    folder: Path
    identity: Identity | None
    doc: dict[str, Any]

    @property
    def key(self) -> str | None:
        return None if self.identity is None else self.identity.key

    @contextlib.contextmanager
    def active(self) -> Iterator[Claim]:
        """While inside, :func:`active_key` of the folder is this claim's key: the per-image
        results the runner writes there carry the stage's identity."""
        path = self.folder.resolve()
        prev = _ACTIVE.get(path)
        _ACTIVE[path] = self
        try:
            yield self
        finally:
            if prev is None:
                _ACTIVE.pop(path, None)
            else:
                _ACTIVE[path] = prev

    def finish(self, **record: Any) -> None:
        """Mark the folder's output complete (``record``: e.g. the failed images)."""
        self.doc.update(record, complete=True)
        _write_marker(self.folder, self.doc, "--out")


_ACTIVE: dict[Path, Claim] = {}  # folders claimed by a stage in progress in this process


def active_key(folder: PathLike | None) -> str | None:
    """The identity key of the stage in progress that claimed ``folder`` (None: not claimed):
    what :func:`nmr6d.runner.map_images` stores with each image it writes there."""
    if folder is None:
        return None
    c = _ACTIVE.get(Path(folder).resolve())
    return None if c is None else c.key


def read_marker(folder: PathLike) -> dict[str, Any] | None:
    """The marker of ``folder`` (None: none, or unreadable)."""
    p = Path(folder) / MARKER
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) and doc.get("format") == FORMAT else None


def finished(folder: PathLike, identity: Identity) -> bool:
    """Whether ``folder`` holds the complete output of ``identity`` (what ``nmr6d run`` skips)."""
    doc = read_marker(folder)
    return bool(doc and doc.get("complete") and doc.get("key") == identity.key)


def reopen(folder: PathLike) -> None:
    """Forget that ``folder``'s output is complete, and its identity, and drop its per-image
    results (``nmr6d run --from``: recompute a stage of ours, whose inputs may now differ,
    e.g. a detections file with new timings). Only a folder with our marker is touched."""
    import shutil

    f = Path(folder)
    doc = read_marker(f)
    if doc is None:
        return
    for d in RESULT_DIRS:
        shutil.rmtree(f / d, ignore_errors=True)
    doc.update(complete=False, key=None)  # asked to recompute: free for the new identity
    _write_marker(f, doc, "--out")


def _contents(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if not p.name.startswith("."))


def _inside(a: Path, b: Path) -> bool:
    """Whether ``a`` is ``b`` or lies inside it."""
    return a == b or b in a.parents


def _check_not_input(out: Path, inputs: Mapping[str, PathLike | None], flag: str) -> None:
    o = out.resolve()
    for name, p in inputs.items():
        if p is None:
            continue
        q = Path(p).resolve()
        if _inside(o, q) or _inside(q, o):
            rel = "is" if o == q else ("holds" if _inside(q, o) else "lies inside")
            raise UsageError(f"{flag} {out} {rel} the input {name} {p}: nmr6d never writes "
                             f"where it reads; give another {flag}")


def _os_error(out: Path, e: OSError, flag: str) -> UsageError:
    """One line naming ``flag`` and the folder, with the file system's words and hint
    (:func:`nmr6d.errors.user_message`, e.g. "Read-only file system (...: choose another
    --out)")."""
    why = user_message(OSError(e.errno, e.strerror)) if e.strerror else type(e).__name__
    return UsageError(f"{flag} {out}: cannot write there: {why}")


def _check_no_file_above(out: Path, flag: str) -> None:
    """A path through a file (``file.txt/sub``) is named as such before anything else."""
    for p in out.absolute().parents:
        if p.exists():
            if not p.is_dir():
                raise _os_error(out, NotADirectoryError(errno.ENOTDIR,
                                                        os.strerror(errno.ENOTDIR)), flag)
            return


def _write_marker(folder: Path, doc: Mapping[str, Any], flag: str) -> None:
    try:
        fsutil.atomic_write_text(folder / MARKER, json.dumps(doc, indent=1, default=str) + "\n",
                                 fsync=False)
    except OSError as e:
        raise _os_error(folder, e, flag) from None


def claim(out: PathLike, identity: Identity | None, inputs: Mapping[str, PathLike | None]
          = (), *, command: str | None = None, flag: str = "--out",
          adopt: Callable[[Path, list[str]], bool] | None = None) -> Claim:
    """Claim the folder ``out`` for ``identity`` (see the module docs); UsageError (one line
    naming ``flag``) when it cannot be. ``inputs``: name -> path of everything the command
    reads (None entries are ignored). ``command``: the command's name when ``identity`` is None.
    ``adopt(folder, names)``: whether a folder without our marker holds this command's own
    earlier output (e.g. a synthetic set written before markers existed)."""
    o = Path(out)
    cmd = identity.command if identity is not None else str(command)
    if o.exists() and not o.is_dir():
        raise UsageError(f"{flag} {o}: is a file, not a folder")
    _check_no_file_above(o, flag)
    paths = dict(inputs)
    _check_not_input(o, paths, flag)
    try:
        o.mkdir(parents=True, exist_ok=True)
        names = _contents(o)
    except OSError as e:
        raise _os_error(o, e, flag) from None
    old = read_marker(o)
    if old is None and names:
        if adopt is None or not adopt(o, names):
            shown = ", ".join(names[:4]) + (" ..." if len(names) > 4 else "")
            raise UsageError(f"{flag} {o} already holds files nmr6d {cmd} did not write "
                             f"({shown}); give a new or empty folder")
    if old is not None and any(n != MARKER for n in names):
        if old.get("command") != cmd:
            raise UsageError(f"{flag} {o} holds the output of nmr6d {old.get('command')}, not "
                             f"of nmr6d {cmd}; give another {flag}")
        if identity is not None and old.get("key") not in (None, identity.key):
            diff = ", ".join(identity.differences(old))
            raise UsageError(f"{flag} {o} holds nmr6d {cmd} output made with other settings "
                             f"or inputs (what differs: {diff}); give another {flag} (results "
                             "are never replaced), or rerun with the same ones to resume")
    doc: dict[str, Any] = {"format": FORMAT, "command": cmd, "complete": False}
    if identity is not None:
        doc.update(key=identity.key, settings=_jsonable(identity.settings),
                   inputs={k: {"path": None if paths.get(k) is None else
                               os.path.abspath(paths[k]), "digest": v}
                           for k, v in identity.inputs.items()})
    if old is not None and old.get("key") == doc.get("key") and old.get("command") == cmd:
        doc["complete"] = bool(old.get("complete"))  # a rerun of a finished stage stays so
    _write_marker(o, doc, flag)  # the writability check: before any work
    return Claim(o, identity, doc)


def check_file_out(path: PathLike, inputs: Mapping[str, PathLike | None] = (), *,
                   flag: str = "--out") -> Path:
    """Check, before any work, that the single file ``path`` (e.g. ``eval --json``) can be
    written: not a folder, not an input nor inside an input folder, its folder writable."""
    import tempfile

    p = Path(path)
    if p.is_dir():
        raise UsageError(f"{flag} {p}: is a folder, not a file")
    _check_no_file_above(p, flag)
    _check_not_input(p, dict(inputs), flag)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".tmp")
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        raise _os_error(p, e, flag) from None
    return p


def check_writable(folder: PathLike, flag: str = "--out") -> Path:
    """Check, before any work, that files can be written into the existing ``folder`` (a
    command that writes in place, e.g. ``prepare --data``): one line naming ``flag`` if not."""
    import tempfile

    f = Path(folder)
    try:
        fd, tmp = tempfile.mkstemp(dir=f, prefix=".nmr6d-probe.", suffix=".tmp")
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        raise _os_error(f, e, flag) from None
    return f


# --------------------------------------------------------------------------------------------
# The stage decorator
# --------------------------------------------------------------------------------------------

Resolver = Callable[[Any], Mapping[str, PathLike | None]]
NOT_SETTINGS = ("out", "workers", "ray", "progress")


def stage(command: str, inputs: Mapping[str, Resolver | None],
          not_settings: Sequence[str] = NOT_SETTINGS, settings_too: Sequence[str] = ()
          ) -> Callable[[Callable], Callable]:
    """Make a stage function ``fn(..., out, ...)`` claim ``out`` before it runs and mark it
    complete when it returns.

    ``inputs``: argument name -> how to find the files it names (``resolver(value) -> {name:
    path}``; None: the value is the path). Those arguments are digested, not taken as
    settings (unless named in ``settings_too``: a configuration that also names files).
    Every other argument (with its default) is a setting, except ``not_settings``.
    ``fn.identity(*args, **kwargs)`` gives the :class:`Identity` of a call without running it.
    """

    def deco(fn: Callable) -> Callable:
        sig = inspect.signature(fn)

        def resolve(*args: Any, **kwargs: Any) -> tuple[Identity, dict[str, Any], Path]:
            b = sig.bind(*args, **kwargs)
            b.apply_defaults()
            paths: dict[str, Any] = {}
            for name, how in inputs.items():
                v = b.arguments.get(name)
                if how is not None:
                    paths.update(how(v))
                elif v is not None:
                    paths[name] = v
            settings = {k: v for k, v in b.arguments.items()
                        if (k not in inputs or k in settings_too) and k not in not_settings}
            ident = Identity(command, settings, {k: digest(p) for k, p in paths.items()})
            return ident, paths, Path(b.arguments["out"])

        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            ident, paths, out = resolve(*args, **kwargs)
            c = claim(out, ident, paths)
            with c.active():
                result = fn(*args, **kwargs)
            c.finish()
            return result

        wrapper.identity = lambda *a, **k: resolve(*a, **k)[0]  # type: ignore[attr-defined]
        return wrapper

    return deco


def each(prefix: str, resolve: Callable[[Any], PathLike | None] | None = None) -> Resolver:
    """A resolver for a list of paths: inputs ``prefix.0``, ``prefix.1``, ... (each path
    through ``resolve`` when given, e.g. a stage folder to its detections file)."""

    def r(values: Any) -> dict[str, PathLike | None]:
        return {f"{prefix}.{k}": v if resolve is None else resolve(v)
                for k, v in enumerate(values or [])}

    return r


__all__ = ["MARKER", "Claim", "Identity", "active_key", "check_file_out", "check_writable",
           "claim", "digest", "each",
           "file_digest", "finished", "folder_digest", "read_marker", "reopen", "stage"]
