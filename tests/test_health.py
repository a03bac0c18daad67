"""``airint health``: the containers' healthcheck asks the bus for the service's token."""
import subprocess
import sys

import pytest

from shared.wire.bus import open_session
from shared.config import load_config

pytestmark = pytest.mark.zenoh


def health(endpoint, *args):
    return subprocess.run([sys.executable, "-m", "cli", "health", *args, "--connect", endpoint,
                           "--timeout", "2"], capture_output=True, text=True, timeout=60)


def test_health_follows_the_liveliness_token(zenoh_router):
    with open_session(load_config(env={}).zenoh, connect=[zenoh_router]) as s:
        token = s.liveliness().declare_token("airint/alive/r9/filter")
        ok = health(zenoh_router, "filter", "--robot-id", "r9")
        assert ok.returncode == 0 and "alive" in ok.stdout, ok.stderr
        assert health(zenoh_router, "camera", "--robot-id", "r9").returncode == 1
        token.undeclare()
        gone = health(zenoh_router, "filter", "--robot-id", "r9")
        assert gone.returncode == 1 and "not found" in gone.stdout
