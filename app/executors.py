"""Where Monte Carlo runs and tuning trials are evaluated: a `concurrent.futures` executor.

`--jobs J`: a local process pool of J workers (1: in this process); `--scheduler
tcp://HOST:PORT`: an existing Dask cluster (the optional extra `pip install -e
'.[distributed]'`), through `Client(address).get_executor()`. The work is the same pure
functions either way, so the results are identical.
"""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator
from concurrent.futures import Executor, ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass

from .config import ConfigError

CONNECT_TIMEOUT_S = 10.0  # an unreachable scheduler is refused after this long, never a hang
MAX_JOBS = 256


@dataclass(frozen=True)
class Pool:
    """An open executor (None: run in this process) and how many workers it has."""

    executor: Executor | None
    workers: int
    where: str


def check_jobs(jobs: int | None, argument: str = "--jobs") -> int:
    """`jobs` or the machine's cores; `ConfigError` naming `argument` outside [1, MAX_JOBS]."""
    if jobs is None:
        return os.cpu_count() or 1
    if not 1 <= jobs <= MAX_JOBS:
        raise ConfigError([(argument, f"{jobs} is out of range; allowed: [1, {MAX_JOBS}]")])
    return jobs


def _ignore_interrupts() -> None:
    """In a pool worker: Ctrl-C is for the parent (which stops after the running tasks), not the tasks."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@contextmanager
def open_pool(
    jobs: int | None = None, scheduler: str | None = None, timeout_s: float = CONNECT_TIMEOUT_S
) -> Iterator[Pool]:
    """A process pool of `jobs` workers (default: the cores; 1: no pool), or the Dask cluster at
    `scheduler` (`tcp://HOST:PORT`). `ConfigError` naming `--scheduler` when the extra is
    missing or the scheduler cannot be reached within `timeout_s`."""
    if scheduler is None:
        jobs = check_jobs(jobs)
        if jobs == 1:
            yield Pool(None, 1, "this process")
            return
        with ProcessPoolExecutor(jobs, initializer=_ignore_interrupts) as pool:
            yield Pool(pool, jobs, f"{jobs} local processes")
        return
    try:
        from distributed import Client
    except ImportError:
        raise ConfigError(
            [("--scheduler", "needs the optional extra: pip install -e '.[distributed]' (package distributed)")]
        ) from None
    if not scheduler.startswith(("tcp://", "tls://")) or ":" not in scheduler.split("://", 1)[1]:
        raise ConfigError([("--scheduler", f"{scheduler!r} is not an address like tcp://HOST:PORT")])
    try:
        client = Client(scheduler, timeout=timeout_s, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise ConfigError(
            [("--scheduler", f"cannot reach the Dask scheduler at {scheduler} in {timeout_s:g} s ({exc})")]
        ) from None
    try:
        workers = len(client.scheduler_info()["workers"])
        if workers == 0:
            raise ConfigError([("--scheduler", f"the Dask scheduler at {scheduler} has no workers")])
        yield Pool(client.get_executor(), workers, f"{workers} Dask workers at {scheduler}")
    finally:
        client.close()
