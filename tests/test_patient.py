"""The simulated patient (armbridge.firmware_sim.patient): its own kinematics equal the host's, the
experimenter's rule, determinism per seed, what it sends through the board's raw channels
(tests/test_patient_closed_loop.py: the patient against each host scheme)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from armbridge.firmware_sim import patient as P
from armbridge.firmware_sim.controller import DISABLED, ENABLED
from armbridge.firmware_sim.transducer import RAW_SCALE, RAW_ZERO
from armbridge.synergy import geometry as G

Q0 = (0.0, 0.3, 0.0, 1.6, 0.0)
Q_TARGET = (0.4, 0.0, 0.3, 1.2, 0.4)


def test_the_patients_kinematics_are_the_hosts():
    rng = np.random.default_rng(4)
    geom = G.ArmGeometry(a=0.07, l=0.25)
    for q in rng.uniform(-1.5, 1.5, (50, 5)):
        q[3] = abs(q[3]) + 0.1
        np.testing.assert_allclose(P.wrist_point(q, geom.a, geom.l), G.wrist_position(q, geom), atol=1e-12)
        np.testing.assert_allclose(P.hand_direction(q), G.hand_direction(q), atol=1e-12)
        # and against the chain of rotations itself, not only the closed forms
        np.testing.assert_allclose(P.hand_direction(q), G.forward_kinematics(q, geom)["hand"], atol=1e-12)
        v = rng.normal(size=3)
        np.testing.assert_allclose(P.direction_angles(v), G.direction_angles(v), atol=1e-12)


def _target(q=Q_TARGET, tol=0.02, dir_tol_deg=10.0, direction=True):
    return P.Target(tuple(G.wrist_position(np.array(q))), tol,
                    tuple(G.hand_direction(np.array(q))) if direction else None, math.radians(dir_tol_deg))


def _spec(scheme="synergy", task="tac", **kw):
    return P.TrialSpec(task=task, scheme=scheme, targets=kw.pop("targets", (_target(),)), initial_pose=Q0,
                       phi_range=math.pi, **kw)


def test_a_trial_spec_round_trips_through_json():
    s = _spec(targets=(_target(), _target(direction=False)), level=True)
    assert P.TrialSpec.from_dict(json.loads(json.dumps(s.to_dict()))) == s
    with pytest.raises(ValueError, match="scheme"):
        _spec(scheme="joint")


def test_the_experimenter_acquires_after_the_dwell_and_fails_at_the_timeout():
    tgt = _target(direction=False)
    spec = _spec(targets=(tgt, tgt), dwell_s=0.5, timeout_s=3.0, go_s=1.0)
    m = P.TaskMonitor(spec)
    m.start(0.0)                 # armed at 0: the first target appears at go_s = 1.0 s
    far, near = Q0, Q_TARGET
    for k in range(700):
        t = k * 0.01
        # inside from 2.0 s, out again at 2.3 s (no dwell), in from 2.6 s: acquired at 3.1 s
        q = near if (2.0 <= t < 2.3 or 2.6 <= t < 3.5) else far
        m.update(t, q)
    assert m.results[0][0] is True and m.results[0][1] == pytest.approx(3.1)
    # the second target appeared at 3.1 s; inside only until 3.5 s, so failed 3 s later
    assert m.results[1][0] is False and m.results[1][1] == pytest.approx(6.1)
    assert m.done


class _Ctl:
    """A controller stand-in: a pose and an enabled state."""

    def __init__(self, q=Q0, state=ENABLED):
        self.plant = type("Plant", (), {})()
        self.plant.q = list(q) + [-q[3] / 2]
        self.state = state


def _frames(seed, n=400, ctl=None, **kw):
    b = P.PatientBoard(_spec(**kw), seed, ctl or _Ctl())
    return [b.sample(k * 0.01, k * 10_000) for k in range(n)]


def test_the_patient_is_deterministic_per_seed():
    def fields(frames):
        return [(list(m.channels), m.buttons, m.selector, m.seq, m.time_usec) for m in frames]
    a, b, c = _frames(3), _frames(3), _frames(4)
    assert fields(a) == fields(b)
    assert fields(a) != fields(c)


def test_it_presses_arm_at_neutral_and_again_when_the_rig_does_not_come_up():
    frames = _frames(1, n=150, ctl=_Ctl(state=DISABLED))
    pressed = [k for k, m in enumerate(frames) if m.buttons & P.ARM_BUTTON]
    edges = [k for k in pressed if k - 1 not in pressed]
    assert edges[0] == 50 and len(edges) >= 2, edges       # at 0.5 s, and retried while not enabled
    for k in pressed:                                        # at neutral: well inside the arming tolerance
        u = [(c - RAW_ZERO) / RAW_SCALE for c in frames[k].channels[:3]]
        assert max(abs(x) for x in u) < 0.08, (k, u)
    assert all(m.selector == int(P.STOP) for m in frames)   # nothing selected before the rig is up


def test_the_head_is_finer_than_the_shoulder():
    """At rest: the shoulder's channel (u1) spreads more and in coarser steps than the head's (u2, u3)."""
    frames = _frames(2, n=2000, ctl=_Ctl(state=DISABLED))
    raw = np.array([m.channels[:3] for m in frames[100:]], dtype=float)
    u = (raw - RAW_ZERO) / RAW_SCALE
    assert u[:, 0].std() > 1.5 * u[:, 1].std() and u[:, 0].std() > 1.5 * u[:, 2].std()
    steps = [np.min(np.diff(np.unique(u[:, i]))) for i in range(3)]
    assert steps[0] >= 1 / 32 - 1e-4 and steps[1] < 1 / 64, steps
