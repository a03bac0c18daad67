"""The two-router topology over the relay, with real Zenoh: priority links, outage detection and
recovery, reset, TLS. Everything on loopback, in this process (routers are sessions)."""
from __future__ import annotations

import shutil
import subprocess
import threading
import time

import pytest

from shared.wire.bus import open_session, qos_kwargs, wait_until
from shared.config import load_config
from services.link.emulator import LinkSettings
from services.link.topology import base_router_config, check_bands, link_endpoints, robot_router_config
from tests.chaos_helpers import TwoRouters, control_latency, link_cfg, write_link_report

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]


def test_endpoints_and_router_configs():
    assert link_endpoints("127.0.0.1:7448", ["0-3", "4-7"]) == ["tcp/127.0.0.1:7448?prio=0-3",
                                                                "tcp/127.0.0.1:7448?prio=4-7"]
    assert link_endpoints("tcp/10.0.0.2:7450", [], tls=True) == ["tls/10.0.0.2:7450"]
    with pytest.raises(ValueError, match="cover"):
        check_bands(["0-3", "5-7"])
    with pytest.raises(ValueError, match="0-7"):
        check_bands(["0-9"])
    cfg = link_cfg()
    robot = robot_router_config(cfg, ["tcp/127.0.0.1:7447"])
    assert robot.get_json("connect/endpoints") == '["tcp/127.0.0.1:7448?prio=0-3","tcp/127.0.0.1:7448?prio=4-7"]'
    assert robot.get_json("transport/link/tx/lease") == "3000"
    assert robot.get_json("transport/unicast/max_links") == "3"
    base = base_router_config(cfg)
    assert base.get_json("listen/endpoints") == '["tcp/127.0.0.1:7449","tcp/127.0.0.1:7450"]'
    with pytest.raises(ValueError, match="tls_ca"):
        robot_router_config(link_cfg(tls=True))


class Counter:
    """Robot-side publisher of a counter every 50 ms (control QoS); base-side receiver with times."""

    def __init__(self, t: TwoRouters):
        zcfg = load_config(env={}).zenoh
        self.t = t
        self.robot = open_session(zcfg, connect=[t.robot_endpoint])
        self.base = open_session(zcfg, connect=[t.base_endpoint])
        self.got: list[float] = []
        self.sub = self.base.declare_subscriber("probe/count", lambda s: self.got.append(time.time()))
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        i = 0
        while not self.stop.is_set():
            self.robot.put("probe/count", str(i).encode(), **qos_kwargs("control"))
            i += 1
            time.sleep(0.05)

    def wait_flowing(self, timeout: float = 6.0) -> None:
        """Messages cross before the test starts; if none does, restart the robot router once, as the
        product's watchdog does (``never-answered``), and fail if still none crosses.

        zenoh 1.10.2 sometimes links two fresh routers without routing (bench/link_recovery: 1
        start in 120 idle, 5 in 60 of the product's configs on a loaded machine; a CI run on
        2026-12-15); the product repairs that by restarting, and the report records when this
        test needed it.
        """
        if wait_until(lambda: len(self.got) > 5, timeout):
            return
        self.t.restart_robot()
        n = len(self.got)
        from services.link.router import link_view
        assert wait_until(lambda: len(self.got) > n + 5, timeout), (
            f"two fresh routers linked but routed nothing in {timeout:.0f} s, nor after a restart of the robot "
            f"router (links: {sorted(b for _, b, _, _ in link_view(self.t.robot)[1])})")

    def flowing_since(self, t: float) -> bool:
        return any(g > t for g in self.got)

    def close(self):
        self.stop.set()
        self.thread.join(2)
        self.sub.undeclare()
        self.base.close()
        self.robot.close()


@pytest.fixture
def routers():
    t = TwoRouters()
    yield t
    t.close()


def test_blackhole_is_noticed_within_the_lease_and_recovered_within_a_second_or_two(routers):
    assert wait_until(routers.linked, 10)
    c = Counter(routers)
    try:
        c.wait_flowing()
        routers.relay.control.set({"up": False})
        t_down = time.time()
        assert wait_until(lambda: not routers.linked(), 8)            # lease 3 s (+ polling)
        noticed = time.time() - t_down
        time.sleep(max(0.0, 6.0 - noticed))
        routers.relay.control.set({"up": True})
        t_up = time.time()
        assert wait_until(lambda: c.flowing_since(t_up), 10), "no message within 10 s of the link's return"
        recovered = min(g for g in c.got if g > t_up) - t_up
        write_link_report("relay_blackhole_6s", {"noticed_after_s": round(noticed, 2),
                                                 "messages_again_after_s": round(recovered, 2),
                                                 "restarts_at_start": routers.restarts})
        assert 2.0 <= noticed <= 5.0, noticed
        assert recovered <= 2.0, recovered                           # connect retry 0.5 s
    finally:
        c.close()


def test_reset_cuts_and_the_link_comes_straight_back(routers):
    assert wait_until(routers.linked, 10)
    c = Counter(routers)
    try:
        c.wait_flowing()
        # A reset within the first second of routing leaves base -> robot (or both) silent for good
        # (the reproduction below); after 3 s of traffic bare routers came back in 20 runs of 20
        # (bench/link_recovery). This test guards the config's reconnection in that regime.
        time.sleep(3.0)
        before = routers.relay.control.status()["accepted"]
        routers.relay.control.reset()
        t = time.time()
        assert wait_until(lambda: routers.relay.control.status()["accepted"] >= before + 2, 5)
        assert wait_until(lambda: c.flowing_since(t + 0.2), 10), "no message within 10 s of the reset"
        again = min(g for g in c.got if g > t + 0.2) - t
        write_link_report("relay_reset", {"messages_again_after_s": round(again, 2),
                                          "restarts_at_start": routers.restarts})
        assert again <= 2.0, again                                    # reconnect retry 0.5 s (measured: 0.2 s)
    finally:
        c.close()


@pytest.mark.xfail(reason="zenoh 1.10.2 upstream: two routers reset within their first second of routing "
                          "no longer route towards the one that dialled, or not at all (stuck in 20 of 20 runs idle, "
                          "14 of 20 loaded; bench/link_recovery; the product's watchdog restarts on the base "
                          "router's beat)", strict=False)
def test_upstream_reproduction_reset_right_after_first_routing():
    """Reproduction of the stuck state behind the watchdog's beat rule: the product's two router
    configs, no watchdog, every connection reset as soon as one message crossed each way."""
    from research.link_recovery import one_run

    run = one_run("bands", "reset", give_up_s=10.0, warmup_s=0.0)
    write_link_report("upstream_reset_after_first_routing", run)
    assert run["result"] == "recovered", run


def test_priority_links_keep_control_messages_ahead_of_scenes():
    """Saturated 1 Mbit relay: small INTERACTIVE messages vs ~30 kB scenes, one TCP link vs one per band."""
    figures = {}
    for name, bands in (("one_link", ()), ("link_per_priority_band", ("0-3", "4-7"))):
        for attempt in (1, 2):
            t = TwoRouters(LinkSettings(rate_kbit=1000), bands=bands)
            try:
                assert wait_until(t.linked, 10)
                conns = len(t.relay.control.status()["connections"])
                figures[name] = {**control_latency(t.robot_endpoint, t.base_endpoint, seconds=10.0),
                                 "tcp_connections": conns, "attempt": attempt}
            finally:
                t.close()
            # Nothing at all crossed (no control message either way): two fresh zenoh 1.10.2 routers
            # sometimes link without routing (see Counter.wait_flowing). The product's watchdog
            # restarts the robot router; these get one fresh start, as that restart would give them.
            if figures[name]["up"]["n"] or figures[name]["down"]["n"]:
                break
    write_link_report("priority_links_1mbit_saturated", figures)
    for name in figures:
        assert figures[name]["up"]["n"] or figures[name]["down"]["n"], (
            f"{name}: two fresh starts linked but routed nothing either way: {figures}")
    one, split = figures["one_link"], figures["link_per_priority_band"]
    assert one["tcp_connections"] == 1 and split["tcp_connections"] == 2, figures
    assert split["up"]["lost"] == 0 and split["up"]["p99"] <= 0.5, figures      # behind bulk, same direction
    assert one["up"]["p50"] >= 4 * max(split["up"]["p50"], 0.05), figures        # one link: queued behind scenes


def openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=60)


def make_ca(d, name: str) -> dict:
    """A CA and one certificate for 127.0.0.1/localhost signed by it (openssl CLI)."""
    d.mkdir(parents=True, exist_ok=True)
    ca_key, ca, key, csr, cert = (d / f"{name}-{x}" for x in ("ca.key", "ca.pem", "key.pem", "csr.pem", "cert.pem"))
    ext = d / f"{name}-ext.cnf"
    ext.write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\nbasicConstraints=CA:FALSE\n"
                   "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth,clientAuth\n")
    openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(ca_key), "-out", str(ca), "-days", "2",
            "-subj", f"/CN={name} test CA", "-addext", "basicConstraints=critical,CA:TRUE",
            "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(csr), "-subj", f"/CN={name} router")
    openssl("x509", "-req", "-in", str(csr), "-CA", str(ca), "-CAkey", str(ca_key), "-CAcreateserial", "-out", str(cert),
            "-days", "2", "-extfile", str(ext))
    assert "BEGIN PRIVATE KEY" in key.read_text()                     # PKCS#8, what rustls reads
    return {"tls": True, "tls_ca": str(ca), "tls_cert": str(cert), "tls_key": str(key)}


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command to make test certificates")
def test_tls_link_and_a_robot_without_the_right_certificate_cannot_join(tmp_path):
    good = make_ca(tmp_path / "good", "good")
    t = TwoRouters(tls_files=good)
    try:
        assert wait_until(t.linked, 15), "TLS link with the right certificates did not come up"
        c = Counter(t)
        try:
            assert wait_until(lambda: len(c.got) > 3, 10)
        finally:
            c.close()
    finally:
        t.close()
    rogue = make_ca(tmp_path / "rogue", "rogue")                      # a certificate our CA never signed
    intruder = {**good, "tls_cert": rogue["tls_cert"], "tls_key": rogue["tls_key"]}
    t = TwoRouters(tls_files=good, robot_tls_files=intruder)
    try:
        assert not wait_until(t.linked, 6), "a robot router with a foreign certificate joined"
        assert len(list(t.base.info.routers_zid())) == 0
    finally:
        t.close()
    plain = TwoRouters(tls_files=good, robot_tls_files={"tls": False})  # and one without TLS at all
    try:
        assert not wait_until(plain.linked, 4)
    finally:
        plain.close()


def test_base_router_ping_answers_odd_queries_and_survives_them():
    """The base router process's ping queryable: odd payloads, parameters and wildcard selectors."""
    from tests.procs import Service, free_port

    listen = f"tcp/127.0.0.1:{free_port()}"
    router = Service("base-router", ["link", "router", "--side", "base", "--listen", listen,
                                     "--link", f"127.0.0.1:{free_port()}"])
    ping = "airint/base/router/ping"
    session = None
    try:
        assert router.wait_for_output("base router", 30), router.output
        session = open_session(load_config(env={}).zenoh, connect=[listen])
        odd = [(ping, b""), (ping, b"\xc1"), (ping, b"\x92" + b"\xff" * (9 * 1024 * 1024)),
               (ping + "?;;&&=x=;", None), (ping + "?_time=[garbage]", b"\x00"), ("airint/base/**", None),
               ("airint/*/router/ping", b"ping")]

        def answers(sel, payload) -> list[bytes]:
            return [r.ok.payload.to_bytes() for r in session.get(sel, payload=payload, timeout=5) if r.ok is not None]

        assert wait_until(lambda: answers(ping, None) == [b"pong"], 10), router.output
        for sel, payload in odd:
            assert answers(sel, payload) == [b"pong"], (sel, router.output)
        assert router.alive()
        assert answers(ping, None) == [b"pong"]
    finally:
        if session is not None:
            session.close()
        router.stop()
    assert router.proc.returncode == 0, router.output
