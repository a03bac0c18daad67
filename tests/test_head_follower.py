"""When the robot's detector queries the trainer's head (services/robot/detector.py, HeadFollower).

The trainer's status announces its head_version every 2 s; a robot behind it asks for each
newly announced version ``head_put_grace_s`` after it first saw it (the put is on its way: asking
at once brought every head across the link twice) and again every ``head_requery_s`` until it has
caught up, so a head put into a dead link (or a trainer token that never reappears) does not leave
it behind.
"""
from __future__ import annotations

import logging
from types import SimpleNamespace

from shared.wire.protocol import TrainerStatus
from services.robot.detector import HeadFollower
from services.runtime import Rejections


def make(requery_s=2.0, version=0, grace_s=0.0):
    core = SimpleNamespace(head_version=version, model_id="m1", bad=Rejections(logging.getLogger("test")))
    return core, HeadFollower(core, requery_s, grace_s)


def status(version, model_id="m1") -> bytes:
    return TrainerStatus(1.0, "training", head_version=version, model_id=model_id).encode()


def test_queries_at_once_for_a_newer_version_then_every_period_until_caught_up():
    core, f = make()
    f.asked(0.0)                                   # the query at start
    f.on_status("k", status(0), 0.1)
    assert not f.due(0.1)                          # nothing published yet
    f.on_status("k", status(3), 0.2)
    assert f.behind and f.due(0.2)                 # newly announced: at once
    f.asked(0.2)
    assert not f.due(1.0)                          # asked for v3 already; wait for the answer
    assert f.due(2.2)                              # no answer (put into a dead link): ask again
    f.asked(2.2)
    f.on_status("k", status(4), 2.3)
    assert f.due(2.3)                              # a newer one: at once again
    f.asked(2.3)
    core.head_version = 4                          # applied
    assert not f.behind and not f.due(10.0)
    assert f.queries == 4


def test_other_models_stale_and_bad_statuses_do_not_trigger_queries():
    core, f = make(version=5)
    f.on_status("k", status(9, model_id="other"), 0.0)  # its heads would be refused anyway
    f.on_status("k", status(2), 0.0)                    # older than the applied one
    f.on_status("k", b"\x00not msgpack", 0.0)
    assert not f.due(100.0) and f.announced == 2
    assert core.bad.total == 1


def test_a_newly_announced_version_waits_for_its_put_before_it_is_queried():
    core, f = make(requery_s=2.0, grace_s=1.0)
    f.asked(0.0)
    f.on_status("k", status(1), 10.0)
    assert not f.due(10.5)                         # the put that came with it is on its way
    f.on_status("k", status(1), 10.6)              # the same announcement again: the clock does not restart
    assert f.due(11.0)                             # not here after the grace: ask
    f.asked(11.0)
    core.head_version = 1
    f.on_status("k", status(2), 12.0)
    core.head_version = 2                          # the put arrived within the grace: no query at all
    assert not f.due(13.5) and f.queries == 2
