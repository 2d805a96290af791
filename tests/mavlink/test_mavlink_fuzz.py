"""Fuzzing the receive path: mutated valid frames with recomputed CRC (tools/fuzz_mavlink.py).

The default suite runs a short, fixed-seed fuzz; the slow mark runs 20,000 frames. The full
100,000-frame run is ``python tools/fuzz_mavlink.py`` (numbers in docs/mavlink.md).
"""

from __future__ import annotations

import importlib.util
import logging
import sys
from pathlib import Path

import pytest

TOOL = Path(__file__).resolve().parents[2] / "tools" / "fuzz_mavlink.py"


@pytest.fixture(scope="module")
def tool():
    spec = importlib.util.spec_from_file_location("cosim_tool_fuzz_mavlink", TOOL)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod      # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(autouse=True)
def quiet():
    lg = logging.getLogger("cosim.sinks.mavlink")
    old = lg.level
    lg.setLevel(logging.CRITICAL)
    yield
    lg.setLevel(old)


def test_mutations_really_reach_the_decoder(tool):
    rep = tool.fuzz(1000, seed=3)
    assert rep.ok, rep.violations
    st = rep.stats["open"]
    # most mutated frames pass the checksum and get decoded; many are refused on their values
    assert st["rx_frames"] > 0.6 * rep.frames
    assert st["invalid_value"] > 0 and st["unknown_target"] > 0 and rep.commands_open > 0
    assert rep.stats["signed"]["bad_signature"] > 0.2 * rep.frames


def test_fuzz_is_deterministic(tool):
    a, b = tool.fuzz(200, seed=5), tool.fuzz(200, seed=5)
    assert a.stats["open"]["commands"] == b.stats["open"]["commands"]
    assert a.commands_open == b.commands_open


@pytest.mark.slow
def test_fuzz_20k(tool):
    rep = tool.fuzz(20_000, seed=11)
    assert rep.ok, rep.violations
