"""One background solver thread where the latest request wins.

`submit()` never blocks: it replaces any request not yet started and marks the running one
stale. The running job polls `is_stale(generation)` (the dashboard does so from the iLQR
iteration callback) and stops early, so a burst of slider events costs one or two solves.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Generic, TypeVar

Request = TypeVar("Request")
log = logging.getLogger(__name__)


class LatestWinsWorker(Generic[Request]):
    """Runs `job(request, generation)` on one thread for the newest submitted request."""

    def __init__(self, job: Callable[[Request, int], None], name: str = "tracktune-solver"):
        self._job = job
        self._cond = threading.Condition()
        self._pending: tuple[Request, int] | None = None
        self._generation = 0
        self._closed = False
        self._busy = False
        self.started = 0  # jobs started (for tests and benchmarks)
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def submit(self, request: Request) -> int:
        """Queue `request`, superseding anything older; returns its generation."""
        with self._cond:
            self._generation += 1
            self._pending = (request, self._generation)
            self._cond.notify()
            return self._generation

    def is_stale(self, generation: int) -> bool:
        """True once a newer request has been submitted (or the worker is closing)."""
        return self._closed or generation != self._generation

    def idle(self) -> bool:
        with self._cond:
            return self._pending is None and not self._busy

    def wait_idle(self, timeout: float) -> bool:
        """Block until nothing is queued or running; False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: self._pending is None and not self._busy, timeout)

    def close(self, timeout: float = 5.0) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join(timeout)

    def _loop(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._pending is not None or self._closed)
                if self._closed:
                    return
                request, generation = self._pending
                self._pending = None
                self._busy = True
                self.started += 1
            try:
                self._job(request, generation)
            except Exception:  # the job reports its own errors; never let the thread die
                log.exception("solver job failed")
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()
