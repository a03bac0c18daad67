"""``services.launcher.Supervisor``, the one supervisor of child processes (``airint run``, ``airint
eval mission``): logs, dead children, the SIGINT -> SIGTERM -> SIGKILL stop, process groups, and
children that die with it. Small ``python -c`` children, so it runs in seconds."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from services.launcher import Supervisor
from shared.wire.bus import wait_until

REPO = Path(__file__).resolve().parent.parent


def py(code: str) -> list[str]:
    return [sys.executable, "-c", code]


def gone(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return True
    return state == "Z"


@pytest.mark.slow  # the SIGTERM step's grace alone is 3 s
def test_logs_dead_children_and_the_stop_in_three_steps(tmp_path):
    sup = Supervisor(tmp_path / "logs", env={"GREETING": "hello"})
    sup.start("done", py("import os; print(os.environ['GREETING'])"))
    assert wait_until(lambda: sup.dead() == [("done", 0)], 10)
    assert sup.tail("done") == "hello\n"
    polite = "import signal, sys, time; signal.signal(signal.SIGINT, lambda *a: sys.exit(0)); print('up', flush=True); time.sleep(60)"
    deaf = "import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); print('up', flush=True); time.sleep(60)"
    deafer = ("import signal, time; [signal.signal(s, signal.SIG_IGN) for s in (signal.SIGINT, signal.SIGTERM)]; "
              "print('up', flush=True); time.sleep(60)")
    # a grandchild in the child's process group: a stop reaches it too
    parent = ("import signal, subprocess, sys, time; signal.signal(signal.SIGINT, lambda *a: sys.exit(0)); "
              "p = subprocess.Popen(['sleep', '60']); print(p.pid, flush=True); time.sleep(60)")
    procs = {name: sup.start(name, py(code)) for name, code in
             (("polite", polite), ("deaf", deaf), ("deafer", deafer), ("parent", parent))}
    assert wait_until(lambda: all(sup.tail(n).strip() for n in procs), 20), {n: sup.tail(n) for n in procs}
    grandchild = int(sup.tail("parent"))
    assert sup.dead() == [("done", 0)]
    t0 = time.monotonic()
    sup.stop_all(grace=1.0)
    assert time.monotonic() - t0 < 10
    assert {n: p.returncode for n, p in procs.items()} == {"polite": 0, "deaf": -signal.SIGTERM,
                                                           "deafer": -signal.SIGKILL, "parent": 0}
    assert wait_until(lambda: gone(grandchild), 5)
    assert sup.dead() == []  # stopped on purpose: not failures


def test_echo_prefixes_each_line_with_the_childs_name(tmp_path):
    code = ("import sys; sys.path.insert(0, sys.argv[1]); from services.launcher import Supervisor; "
            "sup = Supervisor(sys.argv[2], echo=True); "
            "sup.start('svc', [sys.executable, '-c', 'print(\"plain\"); print(\"2024-01-01 [svc] a log line\")']); "
            "import time; time.sleep(2); sup.stop_all()")
    out = subprocess.run(py(code) + [str(REPO), str(tmp_path / "logs")], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines() == ["[svc] plain", "2024-01-01 [svc] a log line"]
    assert (tmp_path / "logs" / "svc.log").read_text() == "plain\n2024-01-01 [svc] a log line\n"


def test_children_die_with_a_killed_supervisor(tmp_path):
    code = ("import os, signal, sys, time; sys.path.insert(0, sys.argv[1]); from services.launcher import Supervisor; "
            "sup = Supervisor(sys.argv[2]); p = sup.start('sleeper', [sys.executable, '-c', 'import time; time.sleep(60)']); "
            "print(p.pid, flush=True); time.sleep(0.5); os.kill(os.getpid(), signal.SIGKILL)")
    out = subprocess.run(py(code) + [str(REPO), str(tmp_path / "logs")], capture_output=True, text=True, timeout=30)
    assert out.returncode == -signal.SIGKILL, out.stderr
    child = int(out.stdout)
    try:
        assert wait_until(lambda: gone(child), 10), f"orphan {child} survived its supervisor"
    finally:
        if not gone(child):
            os.kill(child, signal.SIGKILL)
