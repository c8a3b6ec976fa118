"""Where a sweep's runs execute: in this process, on a local process pool, or on a Dask cluster.

Every backend is an iterator of rows in completion order (:meth:`Backend.rows`) with :meth:`close`,
which ends what is still running: the pool's workers are terminated by PID, the Dask futures cancelled.
Results do not depend on the backend: each run carries its own seed.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Protocol

from hil.errors import HilError
from hil.sweep.spec import RunSpec

RowFn = Callable[[RunSpec], dict[str, Any]]


class Backend(Protocol):
    """Runs ``fn`` on every spec; yields the rows as they finish."""

    name: str

    def rows(self, fn: RowFn, specs: Sequence[RunSpec]) -> Iterator[dict[str, Any]]: ...

    def close(self) -> None: ...


def available_cpus() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


class Serial:
    """Every run in this process, one after the other."""

    name = "serial"

    def rows(self, fn: RowFn, specs: Sequence[RunSpec]) -> Iterator[dict[str, Any]]:
        for spec in specs:
            yield fn(spec)

    def close(self) -> None:
        pass


def _worker_init() -> None:
    """A pool worker leaves SIGINT to its parent (Ctrl-C in a terminal reaches the whole group)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


class Pool:
    """A local pool of ``workers`` processes (forked: the parent's imports are shared)."""

    name = "pool"

    def __init__(self, workers: int) -> None:
        if workers < 1:
            raise HilError(f"--workers must be >= 1, got {workers}")
        self.workers = workers
        ctx = multiprocessing.get_context("fork")
        self._pool = ctx.Pool(workers, initializer=_worker_init)

    def rows(self, fn: RowFn, specs: Sequence[RunSpec]) -> Iterator[dict[str, Any]]:
        yield from self._pool.imap_unordered(fn, specs, chunksize=1)

    def pids(self) -> list[int]:
        """The worker processes' PIDs."""
        return [p.pid for p in getattr(self._pool, "_pool", []) if p.pid is not None]

    def close(self) -> None:
        self._pool.terminate()  # SIGTERM to each worker by PID, then joins them
        self._pool.join()


class Dask:
    """A Dask distributed cluster at ``address`` (``tcp://HOST:PORT``), started by the user."""

    name = "dask"

    def __init__(self, address: str, *, in_flight: int | None = None, timeout: float = 10.0) -> None:
        try:
            from distributed import Client
        except ImportError as err:
            raise HilError("--scheduler needs Dask: pip install 'pendulum-hil[dask]'") from err
        try:
            self._client = Client(address, timeout=timeout, set_as_default=False)
        except (OSError, TimeoutError) as err:
            raise HilError(f"cannot reach the Dask scheduler at {address}: {err}") from None
        workers = self._client.scheduler_info().get("workers", {})
        threads = sum(w.get("nthreads", 1) for w in workers.values()) or 1
        self.workers = threads
        self._in_flight = in_flight or 2 * threads
        self._futures: list[Any] = []
        self._specs: dict[str, RunSpec] = {}

    def rows(self, fn: RowFn, specs: Sequence[RunSpec]) -> Iterator[dict[str, Any]]:
        from distributed import as_completed

        pending = iter(specs)
        queue = as_completed(loop=self._client.loop)
        for spec in pending:
            queue.add(self._submit(fn, spec))
            if queue.count() >= self._in_flight:
                break
        for fut in queue:
            yield self._row(fut)
            nxt = next(pending, None)
            if nxt is not None:
                queue.add(self._submit(fn, nxt))

    def _submit(self, fn: RowFn, spec: RunSpec) -> Any:
        fut = self._client.submit(fn, spec, pure=False, key=f"hil-run-{spec.run_id}-{os.getpid()}-{id(spec):x}")
        self._futures.append(fut)
        self._specs[fut.key] = spec
        return fut

    def _row(self, fut: Any) -> dict[str, Any]:
        """The future's row; a run the cluster could not run (a worker lost, a different environment on
        the scheduler or a worker) is a failed row with the cluster's error."""
        spec = self._specs.pop(fut.key)
        try:
            return fut.result()
        except Exception as err:  # the cluster failed, not the run: still a row
            first = str(err).strip().splitlines()[0] if str(err).strip() else ""
            return {"run": spec.run_id, "seed": spec.seed, **dict(spec.point),
                    "error": f"dask: {type(err).__name__}: {first}", "wall_s": None}

    def close(self) -> None:
        try:
            self._client.cancel(self._futures, force=True)
        finally:
            self._client.close()


def make_backend(workers: int | None, scheduler: str | None) -> Backend:
    """Dask when ``scheduler`` is given; serial for one worker; a local pool otherwise."""
    if scheduler:
        return Dask(scheduler)
    n = available_cpus() if workers is None else workers
    return Serial() if n == 1 else Pool(n)
