"""The robot peers' link guard (services/link/guard.py): its states and cut rules on a given clock,
and, with real Zenoh over the relay, that a cut gives a fresh session that routes both ways."""
from __future__ import annotations

import logging
import threading
import time

import pytest

from services.link.guard import Cut, LinkGuard, SessionGuard, State, Thresholds, _addr, shutdown_sockets
from services.link import topology

T = Thresholds(token_unseen_s=6.0, holdoff_s=4.0, orphan_s=3.0)
A, B = ("tcp/127.0.0.1:5001", "tcp/127.0.0.1:7448?prio=0-3"), ("tcp/127.0.0.1:5002", "tcp/127.0.0.1:7448?prio=4-7")
A2, B2 = ("tcp/127.0.0.1:5003", A[1]), ("tcp/127.0.0.1:5004", B[1])


def test_thresholds_follow_the_lease():
    assert Thresholds.from_lease(3.0) == Thresholds(token_unseen_s=6.0, holdoff_s=4.0, orphan_s=3.0)


def test_no_links_is_down_and_never_cuts():
    g = LinkGuard(T)
    for t in range(0, 100, 5):
        assert g.observe(float(t), [], token=False) is None
    assert g.state is State.DOWN and g.cuts == 0


def test_links_with_the_token_are_up_and_never_cut():
    g = LinkGuard(T)
    assert g.observe(0.0, [A], False) is None and g.state is State.UNVERIFIED
    assert g.observe(0.5, [A, B], True) is None and g.state is State.UP
    for t in range(1, 60):
        assert g.observe(float(t), [A, B], True) is None
    assert g.cuts == 0


def test_links_without_the_token_are_cut_after_token_unseen():
    g = LinkGuard(T)
    assert g.observe(0.0, [A, B], False) is None
    assert g.observe(5.9, [A, B], False) is None
    cut = g.observe(6.0, [A, B], False)
    assert isinstance(cut, Cut) and cut.reason == "token-unseen"
    assert g.cut_links == frozenset({A, B})


def test_a_token_that_vanishes_while_the_links_stay_is_a_cut_too():
    g = LinkGuard(T)
    g.observe(0.0, [A, B], True)
    assert g.observe(10.0, [A, B], False) is None and g.state is State.UNVERIFIED   # its clock starts here
    assert g.observe(15.9, [A, B], False) is None
    assert g.observe(16.0, [A, B], False).reason == "token-unseen"


def test_a_band_link_lost_while_the_other_stays_is_cut_at_once():
    g = LinkGuard(T)
    g.observe(0.0, [A, B], True)
    cut = g.observe(1.0, [A], True)                                  # B closed, A lived on
    assert cut is not None and cut.reason == "partial-loss"
    g2 = LinkGuard(T)
    g2.observe(0.0, [A, B], True)
    assert g2.observe(1.0, [A, B2], True).reason == "partial-loss"   # B replaced within one look


def test_a_whole_new_transport_is_not_a_partial_loss():
    g = LinkGuard(T)
    g.observe(0.0, [A, B], True)
    assert g.observe(1.0, [A2, B2], True) is None                   # every old link gone: a fresh transport
    assert g.observe(1.1, [], False) is None and g.state is State.DOWN
    assert g.observe(5.0, [A, B], True) is None


def test_the_links_a_cut_shut_down_are_expected_to_go_and_cuts_are_held_off():
    g = LinkGuard(T)
    g.observe(0.0, [A, B], False)
    assert g.observe(6.0, [A, B], False).reason == "token-unseen"
    assert g.observe(6.1, [B], False) is None                       # A going is the cut's doing
    assert g.observe(6.2, [A2], False) is None
    assert g.observe(9.9, [A2, B2], False) is None                  # hold-off: no second cut yet ...
    assert g.observe(10.0, [A2, B2], False) is None                 # ... and the token gets its own 6 s
    assert g.observe(12.0, [A2, B2], False).reason == "token-unseen"
    assert g.cuts == 2


def test_a_partial_loss_during_the_hold_off_is_cut_after_it():
    g = LinkGuard(T)
    g.observe(0.0, [A, B], False)
    g.observe(6.0, [A, B], False)                                    # cut 1
    g.observe(6.5, [A2, B2], True)
    assert g.observe(7.0, [A2], True) is None                       # B2 lost inside the hold-off
    assert g.observe(10.0, [A2], True).reason == "partial-loss"


def test_a_transport_without_links_asks_for_a_reopen_after_orphan_s():
    """Gap 3 (docs/link.md): the session keeps the base router's transport with no link in it;
    there is nothing to cut, so the guard asks for the session to be reopened, and again only after
    another orphan_s."""
    g = LinkGuard(T)
    g.observe(0.0, [A, B], True)
    assert g.observe(1.0, [], True, transport=True) is None and g.state is State.ORPHANED
    assert g.observe(3.9, [], True, transport=True) is None
    cut = g.observe(4.0, [], True, transport=True)
    assert cut is not None and cut.reason == "orphaned" and cut.reopen
    assert g.observe(4.1, [], True, transport=True) is None
    assert g.observe(7.0, [], True, transport=True).reopen
    assert g.cuts == 2


def test_a_transport_that_closes_or_gets_links_again_is_no_orphan():
    g = LinkGuard(T)
    g.observe(0.0, [A, B], True)
    assert g.observe(1.0, [], True, transport=True) is None         # a link closing: a moment without links
    assert g.observe(1.1, [], False, transport=False) is None and g.state is State.DOWN
    assert g.observe(9.0, [], False, transport=False) is None       # a long outage is not an orphan
    assert g.observe(9.5, [], False, transport=True) is None
    assert g.observe(10.0, [A2, B2], True, transport=True) is None and g.state is State.UP
    assert g.observe(20.0, [A2, B2], True, transport=True) is None
    assert g.observe(21.0, [], True, transport=True) is None        # orphaned again: a fresh clock
    assert g.observe(23.9, [], True, transport=True) is None
    assert g.cuts == 0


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
    (:func:`services.link.topology.service_sessions`); the rule itself is tested above."""
    shown = _Shown(links=[])
    guard = SessionGuard(shown, "airint/alive/base/router", Thresholds(6.0, 4.0, orphan_s=0.3),
                         logging.getLogger("test-guard"), cut=lambda links: pytest.fail("nothing to cut"))
    try:
        assert guard.lost.wait(3.0)
        assert guard.guard.state is State.ORPHANED
    finally:
        guard.close()


def test_service_sessions_reopen_only_when_lost(monkeypatch):
    """A lost session is closed before the next one opens; stop or a healthy end opens none."""
    import threading as th

    events = []

    class Opened:
        def __init__(self, cfg, name, log):
            self.n = sum(1 for e in events if e[0] == "open")
            events.append(("open", self.n))
            self.lost = self.n < 2          # the first two sessions are found orphaned

        def close(self):
            events.append(("close", self.n))

    monkeypatch.setattr(topology, "ServiceSession", Opened)
    stop = th.Event()
    seen = [o.n for o in topology.service_sessions(None, "filter", logging.getLogger("t"), stop)]
    assert seen == [0, 1, 2]
    assert events == [("open", 0), ("close", 0), ("open", 1), ("close", 1), ("open", 2), ("close", 2)]
    stop.set()
    assert list(topology.service_sessions(None, "filter", logging.getLogger("t"), stop)) == []


def test_addresses_of_locators():
    assert _addr("tcp/127.0.0.1:7448?prio=0-3") == ("127.0.0.1", 7448)
    assert _addr("tls/[::1]:7450") == ("::1", 7450)
    assert shutdown_sockets([("tcp/127.0.0.1:1", "tcp/127.0.0.1:2"), ("garbage", "x")]) == 0


@pytest.mark.zenoh
def test_a_cut_gives_a_fresh_session_that_routes_both_ways_again():
    """The mechanism, with real Zenoh: the guard's cut shuts the peer's links to the base router down,
    zenoh drops that transport and reconnects every band, and puts cross both ways again."""
    from shared.config import load_config
    from shared.wire.bus import open_session, qos_kwargs, wait_until
    from tests.chaos_helpers import PeerLink

    t = PeerLink()
    robot = t.robot_peer("filter")
    base = open_session(load_config(env={}).zenoh, connect=[t.base_endpoint])
    got = {"up": [], "down": []}
    subs = [base.declare_subscriber("p/up", lambda s: got["up"].append(time.time())),
            robot.declare_subscriber("p/down", lambda s: got["down"].append(time.time()))]
    stop = threading.Event()

    def pings():
        while not stop.is_set():
            try:
                robot.put("p/up", b"1", **qos_kwargs("control"))
                base.put("p/down", b"1", **qos_kwargs("control"))
            except Exception:
                return
            time.sleep(0.05)

    guard = SessionGuard(robot, "airint/alive/base/router", T, logging.getLogger("test-guard"))
    threading.Thread(target=pings, daemon=True).start()
    try:
        assert wait_until(lambda: guard.guard.state is State.UP and len(guard.router_links()) == 2, 10), guard.guard.state
        assert wait_until(lambda: min(len(got["up"]), len(got["down"])) > 5, 5)
        before = guard.router_links()
        assert shutdown_sockets(before) == 2
        t_cut = time.time()
        assert wait_until(lambda: len(guard.router_links()) == 2 and not (guard.router_links() & before), 5)
        assert wait_until(lambda: all(any(x > t_cut + 0.1 for x in g) for g in got.values()), 5), got
        assert wait_until(lambda: guard.guard.state is State.UP, 5)
        assert guard.guard.cuts == 0                                   # the guard saw a whole new transport
    finally:
        stop.set()
        guard.close()
        for s in subs:
            s.undeclare()
        base.close()
        t.close()
