"""Shared test fixtures: free loopback ports and Zenoh buses on explicit endpoints."""
from __future__ import annotations

import socket
from pathlib import Path

import pytest

from gateway.contract.config import load_config

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
FIXTURES = REPO / "fixtures"


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A loopback port nobody holds right now (TCP by default, UDP with SOCK_DGRAM)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def cfg():
    return load_config()


@pytest.fixture
def zenoh_pair(cfg):
    """Two Zenoh peers on loopback (explicit endpoints, scouting off): (listener, connector, endpoint)."""
    from gateway.contract.bus import Bus
    import time

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    a = Bus.open(cfg.zenoh, listen=[endpoint])
    b = Bus.open(cfg.zenoh, connect=[endpoint])
    time.sleep(0.3)  # let the peers meet
    yield a, b, endpoint
    b.close()
    a.close()
