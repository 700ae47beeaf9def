"""Per-image work of a data-set stage, on one process, N processes or an existing Ray cluster.

A stage's work is a task ``task(context, image_id) -> dict`` (a module-level function, so it
pickles): ``context`` is a small JSON-able dict of paths and settings, from which the task
loads what it needs (cached per process). :func:`map_images` runs it over the images:

* serially (``workers=1``), in ``workers`` processes (``spawn``ed: Warp's CPU launches run on
  one thread, so images in processes is what scales), or as Ray tasks (``ray=ADDRESS``:
  ``"auto"`` for a running cluster, ``"local"`` or ``""`` to start a local instance; ``ray``
  is an optional extra). The results do not depend on how they are run: each image is
  computed alone, with one torch thread, in the same order of operations.
* resumably: each finished image is written atomically to ``<stage_dir>/images/<id>.json``
  together with a key; a rerun with the same key skips it. In a folder claimed by a stage
  (:func:`nmr6d.outdir.stage`) the key is the stage's identity (every setting and every
  input's digest, :class:`nmr6d.outdir.Identity`); elsewhere it is a hash of the context.
* robustly: an exception in one image becomes that image's ``{"error": message}`` result
  (reported, never fatal); nothing already finished is lost.

Worker processes are spawned, so a script that calls a stage with ``workers > 1`` needs the
usual ``if __name__ == "__main__":`` guard (the workers import the main module).
"""

from __future__ import annotations

import atexit
import hashlib
import json
import multiprocessing
import os
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

from nmr6d import fsutil, outdir
from nmr6d.errors import UsageError

Task = Callable[[Mapping[str, Any], str], dict]

IMAGES_DIR = "images"
LOCAL_RAY_CPUS = 2  # a local Ray instance's CPUs (None: all cores); --workers is the local knob


def context_key(context: Mapping[str, Any]) -> str:
    """A short hash of a task's context (what a finished image was computed with)."""
    blob = json.dumps(context, sort_keys=True, default=str).encode("utf-8")
    return hashlib.sha256(blob).hexdigest()[:16]


def file_digest(path: str | os.PathLike) -> str:
    """A short content hash of a file: what a task's context names besides the path, so that
    per-process caches change when the file does (:func:`nmr6d.outdir.file_digest`)."""
    return outdir.file_digest(path)


def _safe_file_name(image_id: str) -> str:
    if not image_id or "/" in image_id or "\\" in image_id or image_id in (".", ".."):
        raise ValueError(f"image id {image_id!r} cannot be a file name")
    return f"{image_id}.json"


def run_task(task: Task, context: Mapping[str, Any], image_id: str) -> dict:
    """``task(context, image_id)`` with one torch thread and flushed denormals, timed; an
    exception becomes ``{"error": ...}`` (one image never kills a run)."""
    t0 = time.perf_counter()
    try:
        _one_thread()
        out = dict(task(context, image_id))
    except Exception as e:  # noqa: BLE001 -- reported per image, the run goes on
        out = {"error": f"{type(e).__name__}: {e}"}
    out["seconds"] = time.perf_counter() - t0
    return out


def _one_thread() -> None:
    # Same arithmetic whether an image runs alone or beside others (torch's reductions split
    # by thread count), and no oversubscription of the cores by worker processes.
    if "torch" in sys.modules:
        import torch

        if torch.get_num_threads() != 1:
            torch.set_num_threads(1)


def _load_done(stage_dir: Path | None, key: str, ids: Sequence[str]) -> dict[str, dict]:
    done: dict[str, dict] = {}
    if stage_dir is None:
        return done
    folder = stage_dir / IMAGES_DIR
    if not folder.is_dir():
        return done
    for iid in ids:
        p = folder / _safe_file_name(iid)
        if not p.is_file():
            continue
        try:
            doc = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue  # unreadable leftover: recompute it
        if isinstance(doc, dict) and doc.get("key") == key and "result" in doc:
            done[iid] = doc["result"]
    return done


def _save(stage_dir: Path | None, key: str, iid: str, result: dict) -> None:
    if stage_dir is None or "error" in result:  # failed images are retried on a rerun
        return
    fsutil.atomic_write_text(stage_dir / IMAGES_DIR / _safe_file_name(iid),
                             json.dumps({"key": key, "result": result},
                                        separators=(",", ":")) + "\n", fsync=False)


def _serial(task: Task, context: Mapping[str, Any], ids: Sequence[str]
            ) -> Iterator[tuple[str, dict]]:
    for iid in ids:
        yield iid, run_task(task, context, iid)


_POOLS: dict[int, ProcessPoolExecutor] = {}


def _pool(workers: int) -> ProcessPoolExecutor:
    """One pool of ``workers`` spawned processes for the whole session (no fork of an
    initialised Warp / torch): stages that follow each other reuse the processes, their
    imports and their caches (models, meshes, compiled kernels)."""
    pool = _POOLS.get(workers)
    if pool is None:
        pool = ProcessPoolExecutor(max_workers=workers,
                                   mp_context=multiprocessing.get_context("spawn"))
        _POOLS[workers] = pool
    return pool


def shutdown_pools() -> None:
    """Stop the worker processes (also at exit)."""
    for pool in _POOLS.values():
        pool.shutdown(wait=True, cancel_futures=True)
    _POOLS.clear()


atexit.register(shutdown_pools)


def _processes(task: Task, context: Mapping[str, Any], ids: Sequence[str], workers: int
               ) -> Iterator[tuple[str, dict]]:
    todo = list(ids)
    while todo:
        pool = _pool(workers)
        futures = [pool.submit(run_task, task, context, iid) for iid in todo]
        try:
            for k, (iid, f) in enumerate(zip(todo, futures, strict=True)):
                try:
                    res = f.result()
                except BrokenProcessPool:
                    # a worker died (e.g. a crash in native code): this image is reported, the
                    # ones after it go to a fresh pool
                    _POOLS.pop(workers, None)
                    pool.shutdown(wait=False, cancel_futures=True)
                    yield iid, {"error": "the worker process died while on this image"}
                    todo = todo[k + 1:]
                    break
                yield iid, res
            else:
                todo = []
        finally:
            for f in futures:
                f.cancel()


def _crash_task(context: Mapping[str, Any], image_id: str) -> dict:
    """A task whose worker dies on the image named ``context["crash_on"]`` (for tests)."""
    if image_id == context.get("crash_on"):
        os._exit(3)
    return {"v": image_id}


def ray_init(address: str | None) -> Any:
    """Connect to a Ray cluster (``"auto"`` or ``host:port``), or start a local instance
    (``None``, ``""`` or ``"local"``). UsageError when ray is not installed."""
    try:
        import ray
    except ImportError:
        raise UsageError("--ray needs the optional extra: pip install -e '.[ray]'") from None
    if not ray.is_initialized():
        if address in (None, "", "local"):
            ray.init(num_cpus=LOCAL_RAY_CPUS or os.cpu_count(), include_dashboard=False,
                     log_to_driver=False)
        else:
            try:
                ray.init(address=address, log_to_driver=False)
            except (ConnectionError, RuntimeError, ValueError) as e:
                raise UsageError(f"--ray {address}: cannot connect to a Ray cluster there "
                                 f"({type(e).__name__}: {str(e).splitlines()[0][:160]})"
                                 ) from None
    return ray


def _ray(task: Task, context: Mapping[str, Any], ids: Sequence[str], address: str | None
         ) -> Iterator[tuple[str, dict]]:
    ray = ray_init(address)
    remote = ray.remote(num_cpus=1)(run_task)
    refs = [remote.remote(task, dict(context), iid) for iid in ids]
    for iid, ref in zip(ids, refs, strict=True):
        yield iid, ray.get(ref)


def map_images(task: Task, context: Mapping[str, Any], image_ids: Sequence[str], *,
               stage_dir: str | os.PathLike | None = None, workers: int = 1,
               ray: str | None = None, desc: str = "images", progress: bool = True,
               postfix: Callable[[dict[str, dict]], Mapping[str, Any]] | None = None
               ) -> dict[str, dict]:
    """Run ``task`` over ``image_ids`` (see the module docs) -> ImageId -> result, in the
    given order. ``ray`` (None: no Ray) is a cluster address, or ``"local"``; ``postfix``
    maps the results so far to the progress bar's postfix (e.g. the running mean IoU gain)."""
    if workers < 1:
        raise UsageError(f"--workers must be >= 1, got {workers}")
    ids = list(image_ids)
    sd = None if stage_dir is None else Path(stage_dir)
    key = outdir.active_key(sd) or context_key(context)
    results = _load_done(sd, key, ids)
    todo = [i for i in ids if i not in results]
    if ray is not None:
        stream = _ray(task, context, todo, ray)
    elif workers > 1 and len(todo) > 1:
        stream = _processes(task, context, todo, workers)
    else:
        stream = _serial(task, context, todo)
    from nmr6d.progress import progress_bar

    # the bar names the stage (its folder, e.g. refine_0 in a run) and the model
    label = desc if sd is None or sd.name == desc else (
        sd.name if sd.name.startswith(desc) else f"{desc} {sd.name}")
    if context.get("ckpt"):
        label += f" (model {os.path.basename(os.path.normpath(os.fspath(context['ckpt'])))})"
    bar = progress_bar(len(ids), label, initial=len(ids) - len(todo), enabled=progress)
    with bar:
        for iid, res in stream:
            _save(sd, key, iid, res)
            results[iid] = res
            bar.update(1)
            if postfix is not None:
                bar.set_postfix(postfix(results), refresh=False)
    return {i: results[i] for i in ids}


def report_failures(stage: str, failed: Mapping[str, str], shown: int = 3,
                    kept: str = "each gets an empty prediction") -> None:
    """Say on stderr how many images a stage could not process, with the first few reasons
    (all of them are in the stage's detections.json, ``failed``); ``kept``: what the outputs
    hold for them."""
    if not failed:
        return
    first = "; ".join(f"{i}: {m}" for i, m in list(failed.items())[:shown])
    more = f" (and {len(failed) - shown} more)" if len(failed) > shown else ""
    print(f"nmr6d {stage}: warning: {len(failed)} image(s) failed ({kept}; reasons in "
          f"detections.json): {first}{more}", file=sys.stderr)


__all__ = ["IMAGES_DIR", "Task", "context_key", "file_digest",
           "map_images", "ray_init", "report_failures", "run_task", "shutdown_pools"]
