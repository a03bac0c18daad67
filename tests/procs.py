"""Real service processes for integration tests: started with a bounded wait, always stopped."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def merge_report(path: Path, name: str, figures: dict) -> None:
    """Merge one test's measured figures into the JSON report at ``path`` (the closing note quotes them)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        report = json.loads(path.read_text())
    except (OSError, ValueError):
        report = {}
    report[name] = {**figures, "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    path.write_text(json.dumps(report, indent=2, sort_keys=True))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Service:
    """``python -m cli ARGS`` with its output captured (``.output``) for assertions.

    ``prefix`` runs it under another command (``ip netns exec NS``): the process then gets its own
    session so a stop signals the whole group; so does ``new_session`` (a stop is then what a
    terminal's Ctrl-C does: the signal reaches every process of the group). ``log_path`` also
    appends the output to a file.
    """

    wait_timeout = 30.0

    def __init__(self, name: str, args: list[str], env: dict | None = None, cwd: Path | None = None,
                 module: str = "cli", prefix: list[str] | None = None, log_path: Path | None = None,
                 new_session: bool = False):
        self.name = name
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                    **(env or {})}
        self.group = bool(prefix) or new_session
        self.proc = subprocess.Popen([*(prefix or []), sys.executable, "-m", module, *args], cwd=cwd or REPO,
                                     env=full_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     start_new_session=self.group)
        self.lines: list[str] = []
        self.log = open(log_path, "a") if log_path else None
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line)
            if self.log:
                self.log.write(line)
                self.log.flush()

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def wait_for_output(self, text: str, timeout: float | None = None) -> bool:
        deadline = time.monotonic() + (self.wait_timeout if timeout is None else timeout)
        while time.monotonic() < deadline:
            if text in self.output:
                return True
            if self.proc.poll() is not None:
                return text in self.output
            time.sleep(0.05)
        return False

    def alive(self) -> bool:
        return self.proc.poll() is None

    def _signal(self, sig: int) -> None:
        try:
            if self.group:
                os.killpg(self.proc.pid, sig)      # its own session: the prefix command and python both
            else:
                self.proc.send_signal(sig)
        except ProcessLookupError:
            pass

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 15.0) -> int | None:
        if self.proc.poll() is None:
            self._signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self._signal(signal.SIGKILL)
                self.proc.wait(5)
        self._reader.join(2)
        if self.log:
            self.log.close()
            self.log = None
        return self.proc.returncode

    def kill(self) -> int | None:
        return self.stop(signal.SIGKILL)
