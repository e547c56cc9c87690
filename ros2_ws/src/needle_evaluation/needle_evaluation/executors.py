"""
Where evaluation jobs run: local processes (the default) or a Dask distributed cluster.

An executor maps a picklable, importable job function over a list of jobs and yields
``(index, result)`` as the results arrive (local processes: in job order; Dask: as they finish),
so the caller can report progress and save partial results.  Every job is deterministic for its
arguments (seeded), so where it ran does not change its result.

- ``LocalExecutor(workers)``: in this process (1 worker) or a ``fork`` process pool (each
  worker process restarted after 8 jobs, as the evaluation always did);
- ``DaskExecutor(address)``: a ``distributed.Client`` on a running scheduler, e.g.
  ``tcp://HOST:8786`` (``dask scheduler`` on one machine, ``dask worker tcp://HOST:8786`` on
  each machine that runs jobs; every worker needs this package's environment installed), or
  on a given ``Client`` (tests: a ``LocalCluster``).
"""

from __future__ import annotations

from multiprocessing import get_context
from typing import Callable, Iterator, Optional, Protocol, Sequence


class Executor(Protocol):
    """Runs jobs: ``map(fn, jobs)`` yields (index into jobs, fn(job)) for every job."""

    def map(self, fn: Callable[[object], object], jobs: Sequence[object]
            ) -> Iterator[tuple[int, object]]:
        ...

    def describe(self) -> str:
        ...


class LocalExecutor:
    """Jobs in this process (``workers`` = 1) or in a pool of ``workers`` forked processes."""

    def __init__(self, workers: int = 1, tasks_per_child: int = 8) -> None:
        if workers < 1:
            raise ValueError(f'workers must be >= 1, got {workers}')
        self.workers = int(workers)
        self.tasks_per_child = int(tasks_per_child)

    def map(self, fn: Callable[[object], object], jobs: Sequence[object]
            ) -> Iterator[tuple[int, object]]:
        if self.workers == 1:
            for i, job in enumerate(jobs):
                yield i, fn(job)
            return
        with get_context('fork').Pool(self.workers, maxtasksperchild=self.tasks_per_child) as pool:
            yield from enumerate(pool.imap(fn, jobs))

    def describe(self) -> str:
        return f'{self.workers} local worker{"s" if self.workers > 1 else ""}'


class DaskExecutor:
    """
    Jobs on a Dask distributed cluster.

    Parameters
    ----------
    address : the scheduler's address (``tcp://HOST:8786``); a client is opened for each
        ``map`` and closed after it.
    client : an existing ``distributed.Client`` to use instead (left open).

    """

    def __init__(self, address: Optional[str] = None, client: Optional[object] = None) -> None:
        if (address is None) == (client is None):
            raise ValueError('give a scheduler address or a client, not both or neither')
        self.address = address
        self.client = client

    def map(self, fn: Callable[[object], object], jobs: Sequence[object]
            ) -> Iterator[tuple[int, object]]:
        from distributed import as_completed, Client

        client = self.client if self.client is not None else Client(self.address)
        futures: list = []
        try:
            # pure=False: every job runs (no result sharing between equal-looking jobs)
            futures = client.map(fn, list(jobs), pure=False)
            index = {f.key: i for i, f in enumerate(futures)}
            for fut in as_completed(futures):
                yield index[fut.key], fut.result()
        finally:
            left = [f for f in futures if not f.done()]
            if left:  # interrupted: do not leave the cluster running abandoned jobs
                client.cancel(left)
            if self.client is None:
                client.close()

    def describe(self) -> str:
        where = self.address if self.address is not None else 'a given client'
        return f'Dask cluster at {where}'


def make_executor(workers: int = 1, scheduler: Optional[str] = None) -> Executor:
    """A DaskExecutor on ``scheduler`` when given, else a LocalExecutor of ``workers``."""
    if scheduler:
        return DaskExecutor(scheduler)
    return LocalExecutor(max(1, workers))


__all__ = ['DaskExecutor', 'Executor', 'LocalExecutor', 'make_executor']
