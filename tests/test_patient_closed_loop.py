"""The simulated patient closing the loop through each host scheme (armbridge.synergy.schemes) on a small
deterministic case: pure, no processes (the patient's board, the host's step and an ideal arm that
follows every set-point at 100 Hz)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from armbridge.firmware_sim import patient as P
from armbridge.synergy import SchemeState, SynergyConfig, SynergyInputs, SynergyState, step_scheme
from armbridge.synergy import geometry as G
from tests.test_patient import _Ctl, _spec, _target


def _config(scheme):
    cfg = SynergyConfig.default()
    return replace(cfg, scheme=scheme, mapping=replace(cfg.mapping, phi_range=math.pi))


def _closed_loop(scheme, task="tac", seconds=20.0, trace=None, spec=None, **kw):
    """The patient against the host's scheme and an ideal arm that follows every set-point (100 Hz).
    `trace` gets (t, selector, q, patient) after every step."""
    cfg = _config(scheme)
    spec = spec or _spec(scheme=scheme, task=task, **kw)
    ctl = _Ctl(spec.initial_pose)
    board = P.PatientBoard(spec, 5, ctl)
    syn, sch = SynergyState.initial(), SchemeState.initial()
    q = np.array(spec.initial_pose)
    dt = 0.01
    for k in range(int(seconds / dt)):
        t = k * dt
        m = board.sample(t, int(t * 1e6))
        if trace is not None:
            trace.append((t, int(m.selector), q.copy(), getattr(board.patient, "_relevel", False)))
        active = board.patient.enabled_at is not None and not m.buttons & P.STOP_BUTTON
        inp = SynergyInputs(dt_s=dt if k else 0.0, q_measured=tuple(q.tolist()), raw_channels=tuple(
            float(c) for c in m.channels), sample_age_s=0.0, selector=int(m.selector), active=bool(active))
        out, syn, sch = step_scheme(cfg, syn, sch, inp)
        q = q + np.array(out.qdot_cmd[:5]) * dt
        ctl.plant.q = list(q) + [-q[3] / 2]
        if board.patient.monitor.done and board.patient._stopped:
            break
    return board.patient, q


@pytest.mark.parametrize("scheme", ["synergy", "sequential"])
def test_the_patient_acquires_a_reach_and_orient_target(scheme):
    patient, _ = _closed_loop(scheme)
    assert patient.monitor.results and patient.monitor.results[0][0], patient.monitor.results
    if scheme == "sequential":
        assert patient.switches >= 2          # it had to work through the joint groups


def test_with_c0_the_wrist_arrives_but_the_hand_cannot_be_turned():
    patient, q = _closed_loop("c0")
    tgt = _target()
    assert np.linalg.norm(G.wrist_position(q) - tgt.position_m) < tgt.position_tol_m
    assert patient.monitor.results == [(False, pytest.approx(16.0))]   # timed out: direction never within 10 deg


def test_synergy_orients_the_hand_first_then_translates_it():
    """Reach and orient in synergy as the movement types intend: TANGENTIAL until the hand points along
    the target's direction, then TRANSLATORY (the hand keeps it) to the target; no fallback needed."""
    trace = []
    patient, _ = _closed_loop("synergy", trace=trace)
    assert patient.monitor.results[0][0] and patient.fallbacks == 0
    tgt = _target()
    types = [sel for _, sel, _, _ in trace if sel in (int(P.TANGENTIAL), int(P.TRANSLATORY))]
    assert types[0] == int(P.TANGENTIAL) and int(P.TRANSLATORY) in types
    q_switch = next(q for _, sel, q, _ in trace if sel == int(P.TRANSLATORY))
    h = G.hand_direction(q_switch)
    assert math.acos(min(1.0, float(np.dot(h, tgt.direction)))) < tgt.direction_tol_rad
    d0 = np.linalg.norm(G.wrist_position(np.array(trace[0][2])) - tgt.position_m)
    assert np.linalg.norm(G.wrist_position(q_switch) - tgt.position_m) > tgt.position_tol_m  # translating was left to do
    assert d0 > tgt.position_tol_m


def test_the_sequential_patient_carries_the_cup_without_spilling_it():
    """Feeding under the joint-by-joint scheme: no group carries the cup and keeps it level at once, so
    the patient carries with the shoulder or elbow until the cup leans ~6 deg, re-levels with the hand
    group, and carries on. It gets closer to the mouth and never tilts the cup to the spill angle
    (before, its steps traded the tilt for the distance: 45 deg, every trial spilled)."""
    from armbridge.evaluate import tasks as T
    from armbridge.evaluate.metrics import SPILL_TILT_RAD

    cfg = _config("sequential")
    spec = T.trial_spec("feeding", "sequential", 0, cfg)
    trace = []
    patient, q = _closed_loop("sequential", seconds=15.0, trace=trace, spec=spec)
    mouth = np.array(spec.targets[0].position_m)
    d0 = np.linalg.norm(G.wrist_position(np.array(spec.initial_pose), cfg.geometry) - mouth)
    d = np.linalg.norm(G.wrist_position(q, cfg.geometry) - mouth)
    max_tilt = max(P.angle_between(P.hand_direction(x[2]), P.UP) for x in trace)
    relevels = sum(1 for a, b in zip(trace, trace[1:]) if b[3] and not a[3])
    assert max_tilt < SPILL_TILT_RAD, math.degrees(max_tilt)
    assert d < d0 - 0.05, (d0, d)        # it carried the cup at least 5 cm toward the mouth
    assert relevels >= 1 and patient.switches >= 4
