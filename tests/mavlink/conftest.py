"""Fixtures for the MAVLink bridge tests."""

from __future__ import annotations

import pytest
from mavlink_testkit import make_run

from cosim.pilot import PilotQueue


@pytest.fixture
def run_info():
    return make_run()


@pytest.fixture
def pilot_queue():
    return PilotQueue()


@pytest.fixture
def sent():
    """A list that a bridge listener fills with (vehicle id, message)."""
    return []


@pytest.fixture
def bridge_factory(run_info, pilot_queue, sent):
    """Start socket-less bridges (closed after the test) that record what they send."""
    from cosim.sinks.mavlink import MavlinkBridge
    made = []

    def make(**kw):
        b = MavlinkBridge(urls=kw.pop("urls", []), **kw)
        b.add_listener(lambda vid, msg, data: sent.append((vid, msg)))
        b.start(run_info, pilot_queue)
        made.append(b)
        return b

    yield make
    for b in made:
        b.close({})
