"""What every service does at start: threads, logging, stop signals, liveliness, status."""
from __future__ import annotations

import logging
import os
import signal
import threading
import time

from shared.wire.bus import declare_publisher
from shared.logs import setup_logging
from shared.wire.protocol import Keys, Status


def limit_threads(n: int, uses_torch: bool = True) -> None:
    """Pin BLAS/OpenMP (and torch, for services that use it) to ``n`` threads.

    Services without a model pass ``uses_torch=False`` so they do not pay torch's import.
    """
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(n)
    if uses_torch:
        import torch

        torch.set_num_threads(max(1, int(n)))
    try:
        import cv2

        cv2.setNumThreads(max(1, int(n)))
    except ImportError:
        pass


def start_service(name: str, cfg, uses_torch: bool = True) -> logging.Logger:
    limit_threads(cfg.runtime.torch_threads, uses_torch)
    return setup_logging(name, cfg.runtime.log_level)


def stop_event() -> threading.Event:
    """Set on SIGINT/SIGTERM, so ``while not stop.is_set()`` loops end and sessions get closed."""
    stop = threading.Event()

    def handler(signum, _frame):
        stop.set()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)
    return stop


class Rejections:
    """Counts a service's rejected messages per kind and logs them without flooding the console.

    A peer's bad message must never stop a service: it is logged (the first five of a kind, then
    every 100th), counted (status ``bad_messages``) and dropped.
    """

    def __init__(self, log: logging.Logger):
        self.log = log
        self.counts: dict[str, int] = {}

    def reject(self, kind: str, key: str, error: Exception) -> None:
        n = self.counts[kind] = self.counts.get(kind, 0) + 1
        if n <= 5 or n % 100 == 0:
            self.log.warning("rejected %s #%d on %s: %s", kind, n, key, error)

    @property
    def total(self) -> int:
        return sum(self.counts.values())


class StatusReporter:
    """Publishes a service's :class:`Status` every ``period`` seconds (call ``maybe_publish``)."""

    def __init__(self, session, keys: Keys, robot: str, service: str, period: float):
        self.pub = declare_publisher(session, keys.status(robot), "status")
        self.robot, self.service, self.period = robot, service, period
        self._last = 0.0

    def maybe_publish(self, fps: float, counters: dict, force: bool = False) -> bool:
        now = time.monotonic()
        if not force and now - self._last < self.period:
            return False
        self._last = now
        self.pub.put(Status(self.robot, self.service, time.time(), float(fps), dict(counters)).encode())
        return True
