"""Shared pytest fixtures.

``zenoh_router``: a Python zenoh router on a free loopback port; yields its endpoint
(``tcp/127.0.0.1:PORT``) for client sessions (``connect=[endpoint]``) and closes it after.
"""
from __future__ import annotations

import pytest

from shared.wire.bus import open_session
from shared.config import load_config
from tests.procs import free_port


@pytest.fixture
def zenoh_router():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(load_config(env={}).zenoh, mode="router", listen=[endpoint], connect=[])
    try:
        yield endpoint
    finally:
        session.close()
