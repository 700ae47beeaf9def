"""Atomic file writes: a reader never sees half a file, and an interrupted run loses nothing
already written. Each writer writes a temporary file in the destination folder, then
``os.replace``-s it over the destination (atomic on POSIX), removing the temporary on error."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes, fsync: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically, creating the folder. ``fsync=False`` skips the
    flush to disk: still safe against a killed process, not against a power cut."""
    dst = Path(path)
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd, tmp = tempfile.mkstemp(dir=dst.parent, prefix=f".{dst.name}.", suffix=".tmp")
    except OSError as e:  # name the file meant, not the temporary
        raise type(e)(e.errno, e.strerror, str(dst)) from e
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            if fsync:
                fh.flush()
                os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual mode
        os.replace(tmp, dst)
    except BaseException as e:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(e, OSError) and e.filename is None and e.errno is not None:
            # a failed write (full disk, I/O error) names no file: name the destination
            raise type(e)(e.errno, e.strerror or os.strerror(e.errno), str(dst)) from e
        raise
    return dst


def atomic_write_text(path: str | os.PathLike[str], text: str, fsync: bool = True) -> Path:
    """Write ``text`` (UTF-8, newlines as given) to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"), fsync)


def atomic_write_image(path: str | os.PathLike[str], image: np.ndarray,
                       params: list[int] | None = None, fsync: bool = True) -> Path:
    """Encode ``image`` (OpenCV BGR / grey, any depth cv2 accepts) by the file's extension and
    write it atomically."""
    import cv2

    ext = Path(path).suffix or ".png"
    ok, buf = cv2.imencode(ext, image, params or [])
    if not ok:
        raise OSError(f"{path}: OpenCV could not encode a {image.dtype} {image.shape} image")
    return atomic_write_bytes(path, buf.tobytes(), fsync)


def atomic_save_npy(path: str | os.PathLike[str], array: np.ndarray) -> Path:
    """``np.save`` atomically."""
    import io

    buf = io.BytesIO()
    np.save(buf, np.asarray(array))
    return atomic_write_bytes(path, buf.getvalue())
