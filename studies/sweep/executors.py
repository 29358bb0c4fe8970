"""Where a sweep's jobs run: in this process, a local ``concurrent.futures`` process pool, or
a ``dask.distributed`` cluster.

The executor only changes which process computes a job, never its numbers.  Pool workers are
started with the ``spawn`` method and BLAS/OpenMP limited to one thread each by the
environment they start with (:data:`WORKER_ENV`: numpy reads it when it loads its BLAS, which a
worker's initializer would be too late for).  On Dask, thread limits are the cluster's business;
every job carries its configuration and policy bytes (:func:`studies.sweep.jobs.attach`), so a
worker needs the packages and nothing else: no shared filesystem, any working directory.
"""

from __future__ import annotations

import math
import os
import threading
import time

from workbench.errors import ConfigError

from .jobs import execute

#: Environment given to pool workers so that BLAS/OpenMP use one thread each.
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "VECLIB_MAXIMUM_THREADS": "1", "NUMEXPR_NUM_THREADS": "1"}
#: Default time [s] allowed for connecting to a Dask scheduler before ``--scheduler`` is an error.
SCHEDULER_TIMEOUT = 5.0


def _init_worker() -> None:
    """Pool initializer: one BLAS thread (threadpoolctl if present; the env is already set)."""
    os.environ.update(WORKER_ENV)
    _watch_parent()
    try:  # optional: limits a BLAS that was loaded despite the environment
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except ImportError:
        pass


def _watch_parent() -> None:
    """Exit when the sweep process dies (a SIGKILL'd parent would otherwise leave idle
    pool workers behind, blocked on their call queue)."""
    import threading

    parent = os.getppid()

    def watch():
        while True:
            time.sleep(1.0)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="watch-parent", daemon=True).start()


class EnvPatch:
    """Temporarily set environment variables (restored on exit)."""

    def __init__(self, env: dict):
        self.env, self.saved = env, {}

    def __enter__(self):
        self.saved = {k: os.environ.get(k) for k in self.env}
        os.environ.update(self.env)

    def __exit__(self, *exc):
        for k, v in self.saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def connect(scheduler: str, timeout: float = SCHEDULER_TIMEOUT):
    """A ``dask.distributed.Client`` of ``scheduler``, or a ConfigError naming ``--scheduler``
    (missing dask, malformed address, or no answer within ``timeout`` seconds)."""
    if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or not (0 < timeout < math.inf):
        raise ConfigError("--scheduler-timeout", f"must be a finite number of seconds > 0, got {timeout!r}")
    try:
        from dask.distributed import Client
    except ImportError:
        raise ConfigError("--scheduler", "needs dask.distributed (pip install 'dslc-workbench[cluster]')") from None
    try:
        return Client(scheduler, timeout=f"{float(timeout)}s")
    except (OSError, TimeoutError, ValueError, TypeError) as exc:
        reason = str(exc).replace("\n", " ") or type(exc).__name__
        raise ConfigError("--scheduler", f"cannot connect to {scheduler} within {timeout:g} s: {reason}") from None


def _dask(jobs: list[dict], client):
    from dask.distributed import as_completed

    futures = client.map(execute, jobs, key=[f"{j['kind']}-{j['key']}" for j in jobs], pure=False)
    for fut in as_completed(futures):
        yield fut.result()


def _pool(jobs: list[dict], workers: int):
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with EnvPatch(WORKER_ENV):
        pool = ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_init_worker)
        try:
            futures = [pool.submit(execute, job) for job in jobs]
            for fut in as_completed(futures):
                yield fut.result()
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=True)


class Evaluator:
    """Runs batches of jobs and returns their results in job order: on the Dask ``client`` if
    given, else in a pool of ``workers`` processes kept open between batches (``workers = 1``:
    in this process). A search that sends one batch per generation thus pays for starting the
    pool once. ``map`` may be called from several threads at once (the pool and the client
    take concurrent submissions); use it as a context manager, which shuts the pool down."""

    def __init__(self, workers: int = 1, client=None):
        self.workers, self.client = max(1, int(workers)), client
        self._pool = None
        self._lock = threading.Lock()

    @property
    def parallel(self) -> bool:
        """Whether batches run outside this process (then several may be in flight at once)."""
        return self.client is not None or self.workers > 1

    def _executor(self):
        with self._lock:
            if self._pool is None:
                import multiprocessing
                from concurrent.futures import ProcessPoolExecutor

                with EnvPatch(WORKER_ENV):
                    self._pool = ProcessPoolExecutor(max_workers=self.workers,
                                                     mp_context=multiprocessing.get_context("spawn"),
                                                     initializer=_init_worker)
            return self._pool

    def map(self, jobs: list[dict]) -> list[dict]:
        """``[execute(job) for job in jobs]``, computed where this evaluator runs jobs."""
        jobs = list(jobs)
        if not jobs:
            return []
        if self.client is not None:
            futures = self.client.map(execute, jobs, key=[f"{j['kind']}-{j['key']}" for j in jobs], pure=False)
            return self.client.gather(futures)
        if self.workers <= 1:
            return [execute(job) for job in jobs]
        return list(self._executor().map(execute, jobs))

    def close(self) -> None:
        with self._lock:
            if self._pool is not None:
                self._pool.shutdown(wait=True, cancel_futures=True)
                self._pool = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def results(jobs: list[dict], workers: int, client=None):
    """Yield ``execute(job)`` for every job, in completion order: on the Dask ``client`` if
    given, else in a pool of ``workers`` processes (``workers = 1``: in this process)."""
    if not jobs:
        return
    if client is not None:
        yield from _dask(jobs, client)
    elif workers <= 1:
        for job in jobs:
            yield execute(job)
    else:
        yield from _pool(jobs, workers)
