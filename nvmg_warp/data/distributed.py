"""Where build items run: in this process, on local worker processes, or on a Dask cluster.

All three expose the same two calls, ``submit(fn, *args) -> future`` and ``as_completed(futures)``,
the :mod:`concurrent.futures` API, so the dataset builder (and batch meshing) has one code path.

Why Dask distributed (the optional ``dask`` extra) rather than Ray:

* it is pure Python (``pip install "dask[distributed]"``, no native daemon or object store), so it
  installs wherever the rest of the project does;
* ``dask.distributed.LocalCluster`` runs a scheduler and workers inside the test process (threads or
  processes), so the "same results as the local run" test needs no external service;
* its ``Client.submit`` / ``distributed.as_completed`` mirror ``concurrent.futures``, so switching
  between a local ``ProcessPoolExecutor`` and a cluster is a constructor choice, and an existing
  cluster (``dask scheduler`` + ``dask worker ADDR`` on any machines, or dask-jobqueue on SLURM/PBS)
  is reached with one address string: ``--scheduler tcp://host:8786``.

Items must be top-level functions with picklable arguments; results are returned to the caller,
which alone writes files (so workers need no shared file system for the output).
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from nvmg_warp.errors import NvmgError


class _InlineFuture:
    """A finished future (serial execution in the calling process)."""

    def __init__(self, fn: Callable, args: tuple):
        self._exc: BaseException | None = None
        self._value: Any = None
        try:
            self._value = fn(*args)
        except Exception as exc:  # reported to the caller through .result()
            self._exc = exc

    def result(self) -> Any:
        if self._exc is not None:
            raise self._exc
        return self._value

    def exception(self) -> BaseException | None:
        return self._exc


class Runner:
    """Run callables serially, on a process pool, or on a Dask cluster.

    Args:
        workers: Local worker processes; ``1`` runs items inline in this process, ``None`` uses
            every core (``os.cpu_count()``). Ignored when ``scheduler`` is given.
        scheduler: Address of a running Dask scheduler (``tcp://host:8786``), or a
            ``dask.distributed.Client`` / ``LocalCluster`` object.

    Use as a context manager; ``kind`` is ``"inline"``, ``"processes"`` or ``"dask"``.
    """

    def __init__(self, workers: int | None = None, scheduler: Any = None):
        self.workers = os.cpu_count() or 1 if workers is None else int(workers)
        if self.workers < 1:
            raise NvmgError(f"workers must be >= 1, got {workers}")
        self.scheduler = scheduler
        self._pool: cf.ProcessPoolExecutor | None = None
        self._client = None
        self._own_client = False
        if scheduler is not None:
            self.kind = "dask"
        elif self.workers == 1:
            self.kind = "inline"
        else:
            self.kind = "processes"

    def __enter__(self) -> Runner:
        if self.kind == "dask":
            try:
                from dask.distributed import Client
            except ImportError as exc:
                raise NvmgError(
                    "--scheduler needs Dask: pip install 'nvmg-warp[dask]' (or 'dask[distributed]')"
                ) from exc
            if isinstance(self.scheduler, Client):
                self._client = self.scheduler
            else:
                address = getattr(self.scheduler, "scheduler_address", self.scheduler)
                try:
                    self._client = Client(address, timeout="20s")
                except OSError as exc:
                    raise NvmgError(f"cannot reach the Dask scheduler at {address!r}: {exc}") from exc
                self._own_client = True
        elif self.kind == "processes":
            # spawn: workers start clean (no inherited threads or Warp/torch state from the parent)
            self._pool = cf.ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"))
        return self

    def __exit__(self, *exc_info) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        if self._client is not None and self._own_client:
            self._client.close()
        self._client = None

    def submit(self, fn: Callable, *args: Any):
        """Start ``fn(*args)``; returns a future with ``.result()``."""
        if self.kind == "dask":
            return self._client.submit(fn, *args, pure=False)
        if self.kind == "processes":
            return self._pool.submit(fn, *args)
        return _InlineFuture(fn, args)

    def as_completed(self, futures: Iterable) -> Iterator:
        """Yield futures as they finish."""
        futures = list(futures)
        if self.kind == "dask":
            from dask.distributed import as_completed

            yield from as_completed(futures)
        elif self.kind == "processes":
            yield from cf.as_completed(futures)
        else:
            yield from futures
