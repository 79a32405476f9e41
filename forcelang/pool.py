"""Where an evaluation's splits run (``eval.backend``): worker processes on this machine, or a Dask cluster.

:meth:`Pool.start` opens the pool a stage asked for; the :class:`Workers` it yields run ``fn(task, shared)`` for
each task and hand the results back in the order they finish. Workers only compute: the stage's own process writes
every file and logs (``forcelang.evaluate``), so a result is the same whichever backend computed it.

- ``fork``: ``eval.workers`` processes (``auto``: one per core) forked from the stage's process, so that each starts
  with the modules and inputs the stage has already loaded (copy-on-write) instead of importing torch anew: a
  process in milliseconds rather than seconds, which is most of a stage when its fits are short. The stage's process
  must not have run parallel torch work before the fork (it does not: it only reads and files). POSIX only.
- ``loky``: ``eval.workers`` fresh interpreters of joblib's loky, which import everything again (the portable
  choice, e.g. on Windows). ``shared`` is passed as it is (the evaluation passes None: loky workers read their
  inputs from disk, once per process).
- With one worker (or one task), ``fork`` and ``loky`` run the tasks in the stage's process.
- ``dask``, ``eval.dask.scheduler`` empty: a ``LocalCluster`` of ``eval.workers`` processes bound to 127.0.0.1,
  started with the stage and stopped with it. ``tcp://HOST:PORT``: the workers of that running ``dask scheduler``
  (``eval.workers`` does not apply). ``shared`` is sent once to every worker (``Client.scatter``), so a worker
  needs forcelang installed, not the repository's files.

Every worker process runs one task at a time with ``train.threads`` torch / BLAS / OpenMP threads: torch's random
generator and thread count are process-wide, so two fits in one process would draw from each other's generator.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import os
import re
import sys
import threading
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Mapping, Sequence

BACKENDS = ("fork", "loky", "dask")
DASK_KEYS = ("scheduler", "connect_timeout")
_ADDRESS = re.compile(r"tcp://(\[[0-9A-Fa-f:.]+\]|[^\s:/\[\]]+):\d{1,5}")  # tcp://host:8786, tcp://[::1]:8786


def resolve_workers(workers: int | str, n_tasks: int) -> int:
    """``eval.workers`` as a process count for ``n_tasks`` tasks (``auto``: the CPU cores; never more than tasks)."""
    n = (os.cpu_count() or 1) if workers == "auto" else int(workers)
    if n < 1:
        raise ValueError(f"eval.workers must be 'auto' or >= 1, got {workers!r}")
    return max(1, min(n, n_tasks))


@dataclass(frozen=True)
class Pool:
    """The pool a stage asked for: ``eval.backend``, ``eval.workers``, ``train.threads`` and ``eval.dask``."""

    backend: str
    workers: int | str
    threads: int
    scheduler: str  # "": a LocalCluster on this machine
    connect_timeout: float  # seconds

    @classmethod
    def from_params(cls, params: Mapping[str, Any], *, workers: int | str) -> "Pool":
        """Checked params (``workers``: ``eval.workers`` or the caller's choice); a ValueError names the bad key."""
        section = params["eval"]
        backend = section.get("backend")
        if backend not in BACKENDS:
            raise ValueError(f"eval.backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
        dask = section.get("dask")
        if not isinstance(dask, Mapping) or set(dask) != set(DASK_KEYS):
            raise ValueError(f"eval.dask: expected the keys {', '.join(DASK_KEYS)}, got {dask!r}")
        scheduler = dask["scheduler"] or ""  # `scheduler:` with no value is YAML's null
        if scheduler and not (isinstance(scheduler, str) and _ADDRESS.fullmatch(scheduler)):
            raise ValueError("eval.dask.scheduler must be empty (a LocalCluster on this machine) or a scheduler "
                             f"address tcp://HOST:PORT, got {scheduler!r}")
        timeout = dask["connect_timeout"]
        if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or not timeout > 0:
            raise ValueError(f"eval.dask.connect_timeout must be a positive number of seconds, got {timeout!r}")
        return cls(backend=backend, workers=workers, threads=int(params["train"]["threads"]), scheduler=scheduler,
                   connect_timeout=float(timeout))

    @contextlib.contextmanager
    def start(self, n_tasks: int) -> Iterator["Workers"]:
        """The started pool for ``n_tasks`` tasks; stopped (a LocalCluster) or left (a scheduler) on exit."""
        if self.backend in ("fork", "loky"):
            slots = resolve_workers(self.workers, n_tasks)
            yield (ForkWorkers if self.backend == "fork" else LokyWorkers)(slots=slots, threads=self.threads)
            return
        from dask.distributed import Client, LocalCluster  # imported only by a dask run

        if self.scheduler:
            with self._connect(Client) as client:
                yield DaskWorkers(client, threads=self.threads)
            return
        n = resolve_workers(self.workers, n_tasks)
        # the scheduler's HTTP server (no dashboard) on a free port: a second stage's cluster then finds no 8787 taken
        with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                          dashboard_address=None, scheduler_kwargs={"dashboard_address": "127.0.0.1:0"}) as cluster, \
                Client(cluster, set_as_default=False) as client:
            yield DaskWorkers(client, threads=self.threads)

    @contextlib.contextmanager
    def _connect(self, client_class: type) -> Iterator[Any]:
        address, timeout = self.scheduler, self.connect_timeout
        try:
            client = client_class(address, timeout=timeout, set_as_default=False)
        except (OSError, TimeoutError):
            raise ConnectionError(
                f"eval.dask.scheduler: no Dask scheduler answered at {address} within {timeout:g} s "
                f"(eval.dask.connect_timeout); start one there with `dask scheduler`, or set eval.dask.scheduler "
                f"to '' for a LocalCluster on this machine") from None
        except Exception as err:  # something answered, not in Dask's protocol (a proxy, a web server)
            raise ConnectionError(f"eval.dask.scheduler: {address} did not answer as a Dask scheduler "
                                  f"({type(err).__name__} reading its reply)") from None
        with client:
            try:
                client.wait_for_workers(1, timeout=timeout)
            except TimeoutError:
                raise ConnectionError(
                    f"eval.dask.scheduler: the scheduler at {address} has no workers after {timeout:g} s "
                    f"(eval.dask.connect_timeout); start some with `dask worker {address} --nthreads 1`") from None
            yield client


class Workers:
    """A started pool: ``slots`` tasks run at once."""

    slots: int

    def imap_unordered(self, fn: Callable[[Any, Any], Any], tasks: Sequence[Any], shared: Any = None) -> Iterator[Any]:
        """``fn(task, shared)`` of every task, each as soon as it is done (any order); the first error is raised."""
        raise NotImplementedError


@dataclass
class LocalWorkers(Workers):
    """``slots`` processes on this machine, each capped at ``threads`` BLAS / OpenMP threads; with one slot, the
    tasks run in the stage's process."""

    slots: int
    threads: int

    def imap_unordered(self, fn, tasks, shared=None):
        if self.slots == 1:
            yield from (fn(task, shared) for task in tasks)
        else:
            yield from self._in_processes(fn, tasks, shared)

    def _in_processes(self, fn, tasks, shared):
        raise NotImplementedError


class LokyWorkers(LocalWorkers):
    def _in_processes(self, fn, tasks, shared):
        from joblib import Parallel, delayed, parallel_config

        # inner_max_num_threads caps OpenMP/MKL/BLAS threads in each loky worker (env vars set before import).
        with parallel_config(backend="loky", inner_max_num_threads=self.threads):
            yield from Parallel(n_jobs=self.slots, return_as="generator_unordered")(
                delayed(fn)(task, shared) for task in tasks)


class ForkWorkers(LocalWorkers):
    def _in_processes(self, fn, tasks, shared):
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(self.slots, mp_context=multiprocessing.get_context("fork"),
                                 initializer=_cap_threads, initargs=(self.threads,)) as executor:
            futures = [executor.submit(fn, task, shared) for task in tasks]
            try:
                for future in as_completed(futures):
                    yield future.result()
            finally:
                for future in futures:  # a failed or abandoned stage leaves no task queued
                    future.cancel()


_THREAD_LIMITS: list[Any] = []  # kept alive for the worker's life


def _cap_threads(threads: int) -> None:
    """In a forked worker: BLAS / OpenMP capped at ``threads`` (the fork inherits the stage's pools, sized for every
    core), as loky's ``inner_max_num_threads`` does for its fresh interpreters."""
    from threadpoolctl import threadpool_limits

    _THREAD_LIMITS.append(threadpool_limits(limits=threads))


class DaskWorkers(Workers):
    def __init__(self, client: Any, *, threads: int) -> None:
        self.client, self.threads = client, threads
        nthreads = client.nthreads()  # {worker address: threads}
        self.slots = len(nthreads)
        crowded = sorted(w for w, n in nthreads.items() if n > 1)
        if crowded:
            print(f"warning: Dask workers {', '.join(crowded)} have more than one thread; each runs one split at a "
                  "time (torch's random state is per process): start workers with --nthreads 1", file=sys.stderr)

    def imap_unordered(self, fn, tasks, shared=None):
        from dask.distributed import as_completed

        # a list of one, so that a dict is sent as one object rather than a future per value
        [ref] = self.client.scatter([shared], broadcast=True, hash=False)
        futures = self.client.map(_one_at_a_time, tasks, fn=fn, shared=ref, threads=self.threads, pure=False)
        try:
            for _, result in as_completed(futures, with_results=True, loop=self.client.loop):
                yield result
        finally:
            self.client.cancel([*futures, ref])  # an aborted stage leaves no work queued on a shared cluster


_ONE_AT_A_TIME = threading.Lock()
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's <malloc.h>


def _one_at_a_time(task: Any, *, fn: Callable[[Any, Any], Any], shared: Any, threads: int) -> Any:
    """Run inside a Dask worker: one task per process at a time, BLAS / OpenMP capped at ``threads`` (what loky's
    ``inner_max_num_threads`` does for its workers)."""
    from threadpoolctl import threadpool_limits

    with _ONE_AT_A_TIME, threadpool_limits(limits=threads):
        _malloc_as_a_plain_process()
        return fn(task, shared)


@functools.cache
def _malloc_as_a_plain_process() -> None:
    """Dask's nanny starts every worker with MALLOC_TRIM_THRESHOLD_=65536, and setting it turns glibc's adaptive mmap
    threshold off: each buffer over 128 kB (a 378 x 512 activation is 774 kB) is then mapped and unmapped anew. On a
    DMLP_B fit (360 rows, 64 epochs) that measured 280,000 page faults and 1.6x the time of a plain process (2-3x
    with two workers). Both thresholds go where glibc's adaptive ones settle (32 MB, 64 MB); off glibc, nothing."""
    if "MALLOC_TRIM_THRESHOLD_" not in os.environ:
        return
    with contextlib.suppress(OSError, AttributeError, TypeError):
        libc = ctypes.CDLL(None)
        libc.mallopt(M_MMAP_THRESHOLD, 32 << 20)
        libc.mallopt(M_TRIM_THRESHOLD, 64 << 20)
