"""MAVProxy, a real ground station, scripted through stdin against a realtime run.

Needs MAVProxy (``pip install MAVProxy``); skipped without it. One signed session (about 30 s
of wall time) covers the issue's MAVProxy checks: it detects every vehicle, the advisor's
suggestion appears as STATUSTEXT, ``mode AUTO`` on vehicle 2 without the key is DENIED, and with
``signing key`` it is ACCEPTED and UAV 2 becomes the leader in the run's events. Another
session (survey) checks that ``wp list`` and ``fence list`` show the scenario's waypoints and
areas of interest and that MAVProxy announces no fence breach.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

TOOL = Path(__file__).resolve().parents[2] / "tools" / "mavlink_interop.py"


def _tool():
    spec = importlib.util.spec_from_file_location("cosim_tool_mavlink_interop", TOOL)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod      # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def test_mavproxy_signed_session(tmp_path):
    tool = _tool()
    if tool.find_mavproxy() is None:
        pytest.skip("MAVProxy is not installed (pip install MAVProxy)")
    res = tool.mavproxy_session(tmp_path, signed=True)
    assert res.ok, f"failed: {res.failed()}\n" + "\n".join(res.transcript[-40:])
    assert res.stats.get("commands", 0) >= 1 and res.stats.get("unauthorized", 0) >= 1


def test_mavproxy_lists_the_mission_and_the_fence(tmp_path):
    tool = _tool()
    if tool.find_mavproxy() is None:
        pytest.skip("MAVProxy is not installed (pip install MAVProxy)")
    res = tool.mavproxy_mission_session(tmp_path)
    assert res.ok, f"failed: {res.failed()}\n" + "\n".join(res.transcript[-40:])
