"""The TUN forwarder between two fresh network namespaces: real TCP through real packet loss (root)."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time

import pytest

from services.link.control import LinkControl, call, serve_control
from services.link.tun import BASE_IP, NetnsPair, TunForwarder, run_ip
from tests.chaos_helpers import write_link_report
from tests.procs import free_port

pytestmark = [
    pytest.mark.chaos,
    pytest.mark.skipif(os.geteuid() != 0, reason="needs root: network namespaces and TUN devices"),
    pytest.mark.skipif(not os.path.exists("/dev/net/tun") or shutil.which("ip") is None,
                       reason="needs /dev/net/tun and iproute2"),
]

SERVER = ("import socket\ns=socket.socket();s.setsockopt(socket.SOL_SOCKET,socket.SO_REUSEADDR,1)\n"
          f"s.bind(('{BASE_IP}',9000));s.listen()\n"
          "while True:\n c,_=s.accept();n=0\n while (d:=c.recv(65536)): n+=len(d)\n c.sendall(str(n).encode());c.close()\n")
CLIENT = ("import socket,sys,time\nt=time.time();s=socket.create_connection(('" + BASE_IP + "',9000),timeout=20)\n"
          "s.sendall(bytes(int(sys.argv[1])));s.shutdown(1);print(s.recv(100).decode(),round(time.time()-t,3))\n")


@pytest.fixture
def tun():
    pair = NetnsPair()
    control = LinkControl(seed=1)
    fwd = server = None
    try:
        fwd = TunForwarder(control, pair.robot, pair.base)
        sink = subprocess.Popen(pair.exec_prefix("base") + [sys.executable, "-c", SERVER])
        time.sleep(0.5)
        yield pair, control
    finally:
        if fwd is not None:
            sink.kill()
            sink.wait(5)
            fwd.close()
        pair.close()
    assert pair.robot not in run_ip("netns", "list").stdout           # cleaned up


def send(pair, nbytes: int, timeout: float = 30) -> tuple[int, float]:
    r = subprocess.run(pair.exec_prefix("robot") + [sys.executable, "-c", CLIENT, str(nbytes)], capture_output=True,
                       text=True, timeout=timeout)
    assert r.returncode == 0, r.stderr
    got, took = r.stdout.split()
    return int(got), float(took)


def test_namespaces_are_joined_only_through_the_forwarder(tun):
    pair, control = tun
    assert send(pair, 200_000)[0] == 200_000
    control.set({"up": False})
    r = subprocess.run(pair.exec_prefix("robot") + [sys.executable, "-c", CLIENT.replace("timeout=20", "timeout=2"),
                                                    "10"], capture_output=True, text=True, timeout=30)
    assert r.returncode != 0                                           # blackhole: the SYN vanishes
    assert control.status()["counters"]["dropped_down"] > 0
    control.set({"up": True})
    assert send(pair, 1000)[0] == 1000


def test_real_packet_loss_delay_and_rate(tun):
    pair, control = tun
    control.set({"loss_pct": 30, "delay_ms": 50})
    got, lossy = send(pair, 100_000, 60)
    dropped = control.status()["counters"]["dropped_loss"]
    control.set({"loss_pct": 0, "delay_ms": 0, "rate_kbit": 1000})
    got2, rated = send(pair, 250_000, 60)
    write_link_report("tun_tcp_transfers", {"100kB_loss30_delay50_s": lossy, "packets_dropped": dropped,
                                            "250kB_at_1000kbit_s": rated})
    assert got == 100_000 and dropped > 10                             # TCP retransmitted through real loss
    assert got2 == 250_000 and 1.6 <= rated <= 4.0, rated              # 2 Mbit at 1 Mbit/s


def test_control_api_drives_the_forwarder(tun):
    pair, control = tun
    port = free_port()
    server = serve_control(control, "127.0.0.1", port)
    try:
        st = call(f"127.0.0.1:{port}", "POST", "/set", {"delay_ms": 100})
        assert st["kind"] == "tun" and st["settings"]["delay_ms"] == 100
        _, took = send(pair, 1000)
        assert took >= 0.3                                             # SYN, data, FIN each cross 2 x 100 ms
    finally:
        server.shutdown()
