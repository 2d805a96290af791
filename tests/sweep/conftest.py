"""The small sweep (small.toml, 8 planar runs) flown once for every test that reads it."""

from __future__ import annotations

from pathlib import Path

import pytest

from cosim.sweep import run_sweep

SMALL = Path(__file__).resolve().parent / "small.toml"


@pytest.fixture(scope="session")
def small_sweep(tmp_path_factory) -> Path:
    """small.toml flown on the local process pool with two workers: its folder."""
    out = tmp_path_factory.mktemp("small") / "sweep"
    res = run_sweep(SMALL, out, workers=2)
    assert res.success, res.message
    assert res.counts == {"ok": 8} and res.n_new == 8 and res.n_skipped == 0
    return out
