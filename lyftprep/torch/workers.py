"""Loader worker processes: how they start (:func:`worker_context`) and their thread pools (OpenCV's, torch's
intra-op pool, BLAS/OpenMP through ``threadpoolctl``, zarr's). Shared by ``ShardLoader`` and the DataLoader that
``train`` builds, so neither imports the other.

Each library starts one thread per core by default. A loader worker already is one of several processes sharing
the cores, so its pools would oversubscribe them (the issue measured 12.2 ms of CPU for 8.1 ms of wall time per
track-free sample with OpenCV's default threads, against 8.3 ms at one thread). Loader workers therefore run every
pool at one thread (:func:`worker_init`, also the ``worker_init_fn`` for a ``DataLoader``); the training process
keeps whatever its caller sets (:func:`set_threads`, ``lyftprep train --threads``).
"""

from __future__ import annotations


def set_threads(n: int) -> None:
    """Every thread pool a sample's decode, warp, gathers and the model's CPU ops use, at ``n`` threads."""
    import cv2
    import torch
    import zarr
    from threadpoolctl import threadpool_limits

    if n < 1:
        raise ValueError(f"threads must be >= 1, got {n}")
    cv2.setNumThreads(n)
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    threadpool_limits(n)  # BLAS and OpenMP libraries loaded in this process; stays set after the call
    zarr.config.set({"threading.max_workers": n})


def worker_init(worker_id: int, threads: int = 1) -> None:
    """A ``DataLoader`` ``worker_init_fn`` (and what :class:`~lyftprep.torch.loader.ShardLoader` workers run):
    every pool at ``threads`` (``functools.partial(worker_init, threads=2)`` for another count)."""
    set_threads(threads)


def worker_context():
    """Loader workers start from a forkserver: a clean single-threaded process, not a fork of this one.

    Forking a process that already runs threads (Dask's, zarr's I/O loop, OpenCV's and OpenMP's pools, a previous
    loader's queue feeders) can copy a held lock into the child, which then waits on it forever; it happened here
    at an epoch's second loader after an in-process evaluation. The server preloads torch and lyftprep, so a
    worker starts in ~0.1 s after the first. Where forkserver does not exist, spawn.
    """
    import multiprocessing as mp

    if "forkserver" not in mp.get_all_start_methods():
        return mp.get_context("spawn")
    ctx = mp.get_context("forkserver")
    preload = ["numpy", "cv2", "torch"]
    if _cwd_lyftprep_is_ours():
        preload.append("lyftprep.torch.dataset")
    ctx.set_forkserver_preload(preload)
    return ctx


def _cwd_lyftprep_is_ours() -> bool:
    """Would the forkserver import this lyftprep? Python 3.11's server starts as ``python -c`` in the caller's
    folder and ignores the caller's ``sys.path``, so it imports ``lyftprep`` from that folder first: run from a
    source checkout with a non-editable install, that is the checkout's tree (without the installed
    ``lyftprep.schemas``), and every worker inherited it. Preload lyftprep only where it is the same package."""
    import os

    import lyftprep

    local = os.path.join(os.getcwd(), "lyftprep")
    ours = os.path.dirname(os.path.abspath(lyftprep.__file__))
    return not os.path.exists(local) or os.path.realpath(local) == os.path.realpath(ours)
