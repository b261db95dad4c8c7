"""Quick fault campaign: `armbridge sim --lockstep` and `armbridge run` as real processes over a real PTY,
one fault (or a seeded combination) injected while ACTIVE and moving, verdict from the recording read
back with the reference mcap reader (bench/fault_campaign.py has the checks and the long campaign)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location(
    "fault_campaign", Path(__file__).resolve().parents[1] / "bench" / "fault_campaign.py")
fc = importlib.util.module_from_spec(_spec)
sys.modules["fault_campaign"] = fc  # dataclasses look their module up
_spec.loader.exec_module(fc)


def _run(tmp_path, faults):
    # the daemon's --duration is wall time, the faults' times device time: the run lasts until 1.5 s
    # after the last fault (a loaded machine's lockstep runs near real time; a drop at 4.34 s with a 4 s
    # run ended before the daemon could see the silence, seed 3 on CI)
    r = fc.run_one(faults, tmp_path / "run", seed=7, duration_s=max(4.0, max(f.t_s for f in faults) + 1.5))
    assert r.applied, r.violations
    return r


@pytest.mark.slow  # run by .ci/run's second step (pytest -m slow), not the default run
@pytest.mark.parametrize("fault, outcome", [
    (fc.Fault("fw", 4.0), "FAULT"),
    (fc.Fault("drop_all", 3.5, value=1.0), "FAULT"),
    (fc.Fault("disconnect", 4.2, value=0.6), "FAULT"),
    (fc.Fault("corrupt", 3.2, value=0.05), None),  # harmless or FAULT; survival must be clean
])
def test_single_fault_stops_or_is_survived_cleanly(tmp_path, fault, outcome):
    """A fault applied while ACTIVE: set-points zero from its deadline on, no motion after FAULT without
    a re-arm, the daemon runs to its --duration and exits 0, the recording reads with the seeking reader."""
    r = _run(tmp_path, [fault])
    assert r.ok, r.violations
    if outcome:
        assert r.outcome == outcome and r.fault_transitions >= 1, (r.outcome, r.fault_reasons)


@pytest.mark.slow  # run by .ci/run's second step (pytest -m slow), not the default run
def test_seeded_combination(tmp_path):
    """A seeded 2-3 fault combination (the campaign's plan) ends safe and recorded."""
    faults = fc.plan(2, seed=3)[1]
    assert 2 <= len(faults) <= 3
    r = _run(tmp_path, faults)
    assert r.ok, ([f.label() for f in faults], r.violations)


def test_plan_is_seeded_and_covers_every_fault():
    """The same seed gives the same plan; a plan of 20 runs injects every fault kind at least once."""
    a, b = fc.plan(20, seed=5), fc.plan(20, seed=5)
    assert [[f.label() for f in r] for r in a] == [[f.label() for f in r] for r in b]
    assert {f.kind for r in a for f in r} == set(fc.KINDS)
    assert all(fc.T_FAULT[0] <= f.t_s <= fc.T_FAULT[1] for r in a for f in r)


@pytest.mark.slow  # run by .ci/run's second step (pytest -m slow): the default run's 10-minute budget
def test_stuck_encoder_on_a_commanded_joint_faults(tmp_path):
    """The elbow encoder freezes while the reach commands the elbow: the host must fault within 0.2 s of
    commanded motion without measured motion (the firmware does not detect it, by design)."""
    r = _run(tmp_path, [fc.Fault("enc_stuck", 4.0, slot=3)])
    assert r.ok, r.violations
