"""Shared fixtures: scenario paths, cached simulations, the real data in ../shared/data (skipped if absent)."""
from __future__ import annotations

import functools
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"
SHARED_DATA = ROOT.parent / "shared" / "data"


def scenario_path(name: str) -> Path:
    return SCENARIOS / f"{name}.toml"


@functools.lru_cache(maxsize=16)
def _simulated(name: str, seed: int | None):
    from graphfuse.sim import load_scenario, simulate
    return simulate(load_scenario(scenario_path(name)), seed=seed)


@pytest.fixture
def simulated():
    """simulated(name, seed=None) -> a fresh copy of the scenario's Recording (simulated once per session)."""
    return lambda name, seed=None: _simulated(name, seed).copy()


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data not available: {SHARED_DATA} is absent (it lives in ../shared/data)")
    return SHARED_DATA


@pytest.fixture
def test2_bag(shared_data) -> Path:
    p = shared_data / "robot_localization" / "test2.bag"
    if not p.exists():
        pytest.skip(f"{p} is absent")
    return p


@pytest.fixture(scope="module")
def short():
    """The first 20 s of straight_turn_straight (latched topics whole): small inputs for many bad-input runs."""
    from graphfuse.sim import load_scenario, simulate
    rec = simulate(load_scenario(scenario_path("straight_turn_straight")))
    end = rec.start_ns + 20 * 10**9
    for name, t in list(rec.topics.items()):
        if len(t) > 1 and name not in ("/tf_static", "/map"):
            rec.topics[name] = t.select(t.stamp <= end)
    return rec
