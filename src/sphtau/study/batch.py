"""Many dumps: tau for a list of files in a process pool (or a Dask cluster), and the time series of a wind.

* :func:`map_files` runs a picklable ``func(path, **kw)`` over files with ``jobs`` worker processes
  (``concurrent.futures``; each worker gets ``threads`` numba threads, default cores // jobs) or, given a
  ``scheduler`` address, on a ``dask.distributed`` cluster (imported only then; an optional dependency,
  ``pip install "sphtau[dask]"``). Results come back in the order of the files whatever the number of jobs, and
  do not depend on it (each file is computed alone). ``keep_going``: a failing file gives its exception in place
  of its result instead of stopping the batch.
* :func:`tau_many`: tau per particle for each file (PHANTOM dumps or ``sphtau sim`` snapshots).
* the time series of a wind over many files: ``sphtau.study.series``.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..validate import integer


# ------------------------------------------------------------------------------------------ reading
def read_snapshot_file(path, *, kappa=None, companion_radius=None):
    """A PHANTOM dump or a ``sphtau sim`` snapshot (told by content) as an ``io.Snapshot``."""
    from ..io import read_phantom
    from ..sim.snapshot import is_sim_snapshot, read_sim_snapshot

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"not found: {path}")
    if is_sim_snapshot(path):
        return read_sim_snapshot(path, kappa=kappa, companion_radius=companion_radius)
    return read_phantom(path, kappa=kappa, companion_radius=companion_radius)


# ------------------------------------------------------------------------------------------ the pool
def _init_worker(threads):
    from ..threads import set_threads

    set_threads(threads)


def default_threads(jobs: int) -> int:
    """numba threads per worker: the cores shared among ``jobs`` workers (at least 1)."""
    return max(1, (os.cpu_count() or 1) // max(jobs, 1))


def map_files(func, paths, *, jobs: int = 1, threads=None, scheduler: str | None = None, keep_going: bool = False,
              on_done=None, **kw) -> list:
    """``[func(path, **kw) for path in paths]`` in ``jobs`` processes (1: in this process) or on the Dask cluster
    at ``scheduler``; results in the order of ``paths``. ``keep_going``: a failure gives its exception in its
    place (else the first failure is raised once the running files are done). ``on_done(i, result)`` is called
    as each file finishes (progress)."""
    paths = list(paths)
    jobs = integer("jobs", jobs, lo=1)
    results = [None] * len(paths)

    def done(i, value):
        results[i] = value
        if on_done is not None:
            on_done(i, value)

    if scheduler is not None:
        return _map_dask(func, paths, scheduler, keep_going, done, results, kw)
    if jobs == 1 or len(paths) <= 1:
        for i, p in enumerate(paths):
            try:
                done(i, func(p, **kw))
            except Exception as exc:
                if not keep_going:
                    raise
                done(i, exc)
        return results
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    threads = default_threads(jobs) if threads is None else threads
    ctx = multiprocessing.get_context("spawn")   # no fork of a process whose numba threads are running
    first_error = None
    with ProcessPoolExecutor(max_workers=min(jobs, len(paths)), mp_context=ctx, initializer=_init_worker,
                             initargs=(threads,)) as pool:
        futures = {pool.submit(func, p, **kw): i for i, p in enumerate(paths)}
        for fut in as_completed(futures):
            i = futures[fut]
            try:
                done(i, fut.result())
            except Exception as exc:
                if not keep_going:
                    if first_error is None:
                        first_error = exc
                        for f in futures:
                            f.cancel()
                    continue
                done(i, exc)
    if first_error is not None:
        raise first_error
    return results


def _map_dask(func, paths, scheduler, keep_going, done, results, kw):
    try:
        from dask.distributed import Client, as_completed
    except ImportError:
        raise InputError(f"scheduler: a Dask cluster ({scheduler}) needs dask.distributed, which is not installed "
                         f"(pip install \"sphtau[dask]\")") from None
    try:
        client = Client(scheduler)
    except Exception as exc:
        raise InputError(f"scheduler: cannot connect to the Dask scheduler at {scheduler!r} ({exc})") from None
    with client:
        futures = [client.submit(func, p, pure=False, **kw) for p in paths]
        index = {f.key: i for i, f in enumerate(futures)}
        for fut in as_completed(futures):
            i = index[fut.key]
            try:
                done(i, fut.result())
            except Exception as exc:
                if not keep_going:
                    raise
                done(i, exc)
    return results


# ------------------------------------------------------------------------------------------ tau for many files
def tau_of_file(path, *, method: str = "exact", order: int = 5, rays: int = 4, weight_power: int = 2,
                shadow_value: float = math.inf, like_phantom: bool = False, kappa=None, companion: bool = True,
                companion_radius=None) -> np.ndarray:
    """tau (N,) of one file (PHANTOM dump or sim snapshot), source sink 1, companion sink 2 (unless
    ``companion`` False); ``like_phantom``: PHANTOM's own scheme (``api.phantom_optical_depth``)."""
    from .. import api

    snap = read_snapshot_file(path, kappa=kappa, companion_radius=companion_radius)
    if snap.source is None:
        raise InputError(f"{Path(path).name}: no sinks, so no source for the rays")
    comp = snap.companion if companion else None
    if like_phantom:
        return api.phantom_optical_depth(snap.particles, snap.source, companion=comp, order=order)
    return api.optical_depth(snap.particles, snap.source, companion=comp, method=method, order=order, rays=rays,
                             weight_power=weight_power, shadow_value=shadow_value)


def tau_many(paths, *, jobs: int = 1, threads=None, scheduler: str | None = None, keep_going: bool = False,
             **options) -> list:
    """tau for each file of ``paths`` (a list of (N_i,) arrays, in order; with ``keep_going`` an exception in
    place of a file that failed): ``options`` of :func:`tau_of_file`; ``jobs`` worker processes or a Dask
    ``scheduler`` address (:func:`map_files`). The result does not depend on ``jobs``."""
    return map_files(tau_of_file, paths, jobs=jobs, threads=threads, scheduler=scheduler, keep_going=keep_going,
                     **options)
