"""The robot peers' link guard (services/link/guard.py): its states and cut rules on a given clock,
and, with real Zenoh over the relay, that a cut gives a fresh session that routes both ways."""
from __future__ import annotations

import logging
import threading
import time

import pytest

from services.link.guard import LinkGuard, Reopen, SessionGuard, State, Thresholds, _addr, shutdown_sockets
from services.link import topology

T = Thresholds(token_unseen_s=6.0, orphan_s=0.5, partial_s=3.0)
A, B = ("tcp/127.0.0.1:5001", "tcp/127.0.0.1:7448?prio=0-3"), ("tcp/127.0.0.1:5002", "tcp/127.0.0.1:7448?prio=4-7")
A2, B2 = ("tcp/127.0.0.1:5003", A[1]), ("tcp/127.0.0.1:5004", B[1])


def test_thresholds_follow_the_lease():
    assert Thresholds.from_lease(3.0) == Thresholds(token_unseen_s=6.0, orphan_s=0.5, partial_s=3.0)
    assert Thresholds.from_lease(0.2).orphan_s == 0.2


def test_no_transport_is_down_and_never_asks():
    g = LinkGuard(T)
    for t in range(0, 100, 5):
        assert g.observe(float(t), [], token=False) is None
    assert g.state is State.DOWN and g.verdict is None


def test_links_with_the_token_are_up_and_never_asked_to_reopen():
    g = LinkGuard(T)
    assert g.observe(0.0, [A], False, True) is None and g.state is State.UNVERIFIED
    assert g.observe(0.5, [A, B], True, True) is None and g.state is State.UP
    for t in range(1, 60):
        assert g.observe(float(t), [A, B], True, True) is None
    assert g.verdict is None


def test_links_without_the_token_ask_for_a_reopen_after_token_unseen():
    g = LinkGuard(T)
    assert g.observe(0.0, [A, B], False, True) is None
    assert g.observe(5.9, [A, B], False, True) is None
    verdict = g.observe(6.0, [A, B], False, True)
    assert isinstance(verdict, Reopen) and verdict.reason == "token-unseen"


def test_a_token_that_vanishes_while_the_links_stay_is_a_reopen_too():
    g = LinkGuard(T)
    g.observe(0.0, [A, B], True, True)
    assert g.observe(10.0, [A, B], False, True) is None and g.state is State.UNVERIFIED   # its clock starts here
    assert g.observe(15.9, [A, B], False, True) is None
    assert g.observe(16.0, [A, B], False, True).reason == "token-unseen"


def test_a_band_link_lost_while_the_other_stays_is_a_reopen_after_partial_s():
    g = LinkGuard(T)
    g.observe(0.0, [A, B], True, True)
    assert g.observe(1.0, [A], True, True) is None                    # B closed, A lived on
    assert g.observe(3.9, [A], True, True) is None
    assert g.observe(4.0, [A], True, True).reason == "partial-loss"
    g2 = LinkGuard(T)
    g2.observe(0.0, [A, B], True, True)
    assert g2.observe(1.0, [A, B2], True, True) is None                # B replaced within one look ...
    assert g2.observe(4.0, [A, B2], True, True).reason == "partial-loss"   # ... into the same transport


def test_a_partial_loss_as_the_whole_link_goes_down_is_no_reopen():
    """A blackout: the band links' leases run out one after the other and zenoh closes the transport."""
    g = LinkGuard(T)
    g.observe(0.0, [A, B], True, True)
    assert g.observe(1.0, [A], True, True) is None
    assert g.observe(1.5, [], False, False) is None and g.state is State.DOWN
    assert g.observe(9.0, [A2, B2], True, True) is None
    assert g.observe(20.0, [A2, B2], True, True) is None and g.verdict is None


def test_a_whole_new_transport_is_not_a_partial_loss():
    g = LinkGuard(T)
    g.observe(0.0, [A, B], True, True)
    assert g.observe(1.0, [A2, B2], True, True) is None              # every old link gone: a fresh transport
    assert g.observe(1.1, [], False, False) is None and g.state is State.DOWN
    assert g.observe(5.0, [A, B], True, True) is None and g.verdict is None


def test_a_transport_without_links_asks_for_a_reopen_after_orphan_s():
    """Gap 3 (docs/link.md): the session keeps the base router's transport with no link in it;
    zenoh neither closes nor redials it."""
    g = LinkGuard(T)
    g.observe(0.0, [A, B], True, True)
    assert g.observe(1.0, [], True, transport=True) is None and g.state is State.ORPHANED
    assert g.observe(1.4, [], True, transport=True) is None
    verdict = g.observe(1.5, [], True, transport=True)
    assert verdict is not None and verdict.reason == "orphaned"


def test_a_transport_that_closes_or_gets_links_again_is_no_orphan():
    g = LinkGuard(T)
    g.observe(0.0, [A, B], True, True)
    assert g.observe(1.0, [], True, transport=True) is None          # the last link closing: a moment
    assert g.observe(1.1, [], False, transport=False) is None and g.state is State.DOWN
    assert g.observe(9.0, [], False, transport=False) is None        # a long outage is not an orphan
    assert g.observe(9.3, [], False, transport=True) is None         # a transport opening: a moment
    assert g.observe(9.4, [A2, B2], True, transport=True) is None and g.state is State.UP
    assert g.observe(21.0, [], True, transport=True) is None         # orphaned again: a fresh clock
    assert g.observe(21.4, [], True, transport=True) is None
    assert g.verdict is None


def test_after_a_verdict_the_guard_says_nothing_more():
    g = LinkGuard(T)
    g.observe(0.0, [A, B], True, True)
    g.observe(1.0, [A], True, True)
    assert g.observe(4.0, [A], True, True).reason == "partial-loss"
    assert g.observe(2.0, [], True, True) is None and g.observe(9.0, [], True, True) is None
    assert g.verdict.reason == "partial-loss"


class _Shown:
    """What a session's ``info`` shows: a router transport, and links in it or not."""

    class _T:
        def __init__(self, whatami):
            self.zid, self.whatami = "b0", whatami

    def __init__(self, links):
        import zenoh

        self._links = links
        self.info = self
        self.transports = lambda: [self._T(zenoh.WhatAmI.ROUTER)]

    def links(self):
        return self._links

    def liveliness(self):
        return self

    def declare_subscriber(self, *a, **k):
        return self

    def undeclare(self):
        pass


def test_the_session_guard_sets_lost_for_an_orphaned_transport():
    """The wiring from what a session shows to ``lost``, which ends the service's loop
    (:func:`services.link.topology.service_sessions`); the rules themselves are tested above."""
    guard = SessionGuard(_Shown(links=[]), "airint/alive/base/router", T, logging.getLogger("test-guard"))
    try:
        assert guard.lost.wait(3.0)
        assert guard.guard.state is State.ORPHANED and guard.guard.verdict.reason == "orphaned"
    finally:
        guard.close()


def test_service_sessions_reopen_only_when_lost(monkeypatch):
    """A lost session is closed before the next one opens; stop or a healthy end opens none."""
    events = []

    class Opened:
        def __init__(self, cfg, name, log):
            self.n = sum(1 for e in events if e[0] == "open")
            events.append(("open", self.n))
            self.lost = self.n < 2          # the first two sessions are found lost

        def close(self):
            events.append(("close", self.n))

    monkeypatch.setattr(topology, "ServiceSession", Opened)
    stop = threading.Event()
    seen = [o.n for o in topology.service_sessions(None, "filter", logging.getLogger("t"), stop)]
    assert seen == [0, 1, 2]
    assert events == [("open", 0), ("close", 0), ("open", 1), ("close", 1), ("open", 2), ("close", 2)]
    events.clear()
    stop.set()   # stopping: the lost session is closed and none opened after it
    assert [o.n for o in topology.service_sessions(None, "filter", logging.getLogger("t"), stop)] == [0]
    assert events == [("open", 0), ("close", 0)]


def test_a_reopen_that_fails_is_retried_and_a_failed_close_is_survived(monkeypatch, caplog):
    """Chaos scenario 1 [tun], clean-clone run on 98501c0: zenoh gave a lost session's close up
    ("close operation timed out") and the exception ended the filter. Now the close's error is
    logged, and a new session that cannot open yet (the old one may hold the listening port) is
    retried until it opens or the service stops."""
    opens = []

    class Session:
        def close(self):
            raise RuntimeError("close operation timed out!")

    def fake_open(conf):
        opens.append(conf)
        if len(opens) in (2, 3):
            raise RuntimeError("Address already in use")
        return Session()

    monkeypatch.setattr(topology.zenoh, "open", fake_open)
    monkeypatch.setattr(topology, "service_config", lambda cfg, name: name)
    cfg = type("Cfg", (), {"zenoh": type("Z", (), {"mode": "client"})()})()
    stop = threading.Event()
    log = logging.getLogger("t-reopen")
    gen = topology.service_sessions(cfg, "filter", log, stop)
    first = next(gen)
    first.guard = type("G", (), {"lost": threading.Event(), "close": lambda self: None})()
    first.guard.lost.set()                       # the guard asks for a new session
    monkeypatch.setattr(topology, "REOPEN_RETRY_S", 0.01)
    with caplog.at_level(logging.INFO, "t-reopen"):
        second = next(gen)                       # the close raised; two opens failed; the fourth opened
    assert len(opens) == 4 and isinstance(second.session, Session) and not second.lost
    text = caplog.text
    assert "closing the zenoh session failed" in text and "retrying every" in text and "after 2 failed tries" in text
    stop.set()
    assert list(gen) == []


def test_addresses_of_locators():
    assert _addr("tcp/127.0.0.1:7448?prio=0-3") == ("127.0.0.1", 7448)
    assert _addr("tls/[::1]:7450") == ("::1", 7450)
    assert shutdown_sockets([("tcp/127.0.0.1:1", "tcp/127.0.0.1:2"), ("garbage", "x")]) == 0


@pytest.mark.zenoh
def test_a_band_link_lost_alone_gives_a_new_session_that_routes_both_ways():
    """The mechanism, with real Zenoh over the relay: one band link's socket shut down (a band link
    dying alone, as under heavy loss) makes the guard ask for a reopen; ``service_sessions`` closes
    the session and opens a new one (a new zenoh id), which routes both ways again."""
    from shared.config import load_config
    from shared.wire.bus import open_session, qos_kwargs, wait_until
    from tests.chaos_helpers import PeerLink

    t = PeerLink()
    cfg = t.robot_cfg.override({("zenoh", "mode"): "peer"})
    base = open_session(load_config(env={}).zenoh, connect=[t.base_endpoint])
    got = {"up": [], "down": []}
    base_sub = base.declare_subscriber("p/up", lambda s: got["up"].append(time.time()))
    stop, zids, t_cut = threading.Event(), [], [0.0]

    def base_pings():
        while not stop.is_set():
            try:
                base.put("p/down", b"1", **qos_kwargs("control"))
            except Exception:   # closed at the end
                return
            time.sleep(0.05)

    threading.Thread(target=base_pings, daemon=True).start()
    try:
        for opened in topology.service_sessions(cfg, "filter", logging.getLogger("test-guard"), stop):
            robot = opened.session
            zids.append(str(robot.info.zid()))
            robot.declare_subscriber("p/down", lambda s: got["down"].append(time.time()))
            guard = opened.guard
            assert wait_until(lambda: guard.guard.state is State.UP and len(guard.router_links()) == 2, 10), guard.guard.state
            if len(zids) == 1:
                links = sorted(guard.router_links())
                assert shutdown_sockets(links[:1]) == 1
                t_cut[0] = time.time()
                assert opened.guard.lost.wait(5 + T.partial_s), guard.guard.state
                assert guard.guard.verdict.reason == "partial-loss"
                continue
            while not stop.is_set():   # the second session: puts must cross both ways again
                robot.put("p/up", b"1", **qos_kwargs("control"))
                if all(any(x > t_cut[0] for x in g) for g in got.values()):
                    stop.set()
                time.sleep(0.05)
                assert time.time() - t_cut[0] < 10, got
        assert len(zids) == 2 and zids[0] != zids[1]
        assert all(any(x > t_cut[0] for x in g) for g in got.values())
    finally:
        stop.set()
        base_sub.undeclare()
        base.close()
        t.close()
