"""The period kernel (armbridge.firmware_sim.dynamics) against the same laws stepped from Python, one joint and
step at a time (armbridge.firmware_sim.regulator.PIRegulator + armbridge.firmware_sim.plant.Plant): bit-identical."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from armbridge.drivers import armlink as al
from armbridge.firmware_sim import dynamics as dyn
from armbridge.firmware_sim.plant import N_JOINTS, Plant, PlantParams, gravity_torques
from armbridge.firmware_sim.regulator import PIRegulator

PMIN = [-1.0, -0.6, -1.2, 0.2, -0.9, -1.5]
PMAX = [1.0, 1.2, 1.2, 2.4, 0.9, 1.5]
KP = [30.0, 40.0, 8.0, 12.0, 0.8, 4.0]
KI = [150.0, 200.0, 40.0, 60.0, 4.0, 20.0]
TMAX = [25.0, 35.0, 6.0, 10.0, 0.6, 3.0]
AMAX = [4.0, 4.0, 6.0, 6.0, 10.0, 6.0]


def _reference_period(plant, regs, v_ref, n_sub, dt, running, ramp, stalled, n):
    """The period loop composed from Python: one regulator update and one plant step at a time."""
    sat = [False] * N_JOINTS
    tau = [0.0] * N_JOINTS
    for _ in range(n_sub):
        if running:
            if ramp:
                for i in range(n):
                    r, step = v_ref[i], AMAX[i] * dt
                    v_ref[i] = 0.0 if abs(r) <= step else r - math.copysign(step, r)
            for i in range(n):
                blocked = -1 if plant.at_low[i] else (1 if plant.at_high[i] else 0)
                tau[i] = regs[i].update(v_ref[i], plant.qd[i], dt, blocked)
                sat[i] = sat[i] or regs[i].saturated
        plant.step(dt, tau, brake=not running, stalled=stalled)
    return sat


@pytest.mark.parametrize("s4_actuated", [False, True])
def test_kernel_is_bit_identical_to_the_reference(s4_actuated):
    """Over 3000 random periods (set-points beyond the torque limits, runs into the hard stops, the
    watchdog ramp, brakes on and off, a stalled joint, 1-4 internal steps) the kernel's positions,
    velocities, integrators, references, stop and saturation flags equal the reference's exactly."""
    rng = random.Random(5 + s4_actuated)
    pp = PlantParams(s4_actuated=s4_actuated)
    n = N_JOINTS if s4_actuated else N_JOINTS - 1
    q0 = [0.1, 0.3, -0.2, 1.6, 0.0]
    plant = Plant(pp, q0, PMIN, PMAX)
    regs = [PIRegulator(KP[i], KI[i], TMAX[i]) for i in range(N_JOINTS)]
    grav = gravity_torques(plant.q, pp)
    for i, r in enumerate(regs):
        r.reset(preload_torque=grav[i])
    x, prm = dyn.new_state(), dyn.new_params(pp)
    prm[dyn.KP], prm[dyn.KI], prm[dyn.TMAX] = KP, KI, TMAX
    prm[dyn.PMIN], prm[dyn.PMAX], prm[dyn.AMAX] = PMIN, PMAX, AMAX
    x[:4] = plant.state
    x[dyn.INTEG] = [r.integ for r in regs]
    v_ref = [0.0] * N_JOINTS
    bits = dyn.new_bits()
    hits = {"sat": 0, "stop": 0, "ramp": 0, "brake": 0}
    for k in range(3000):
        if k % 40 == 0:  # a new set-point, sometimes far beyond what the torque allows
            v_ref = [rng.uniform(-3.0, 3.0) if rng.random() < 0.3 else rng.uniform(-0.5, 0.5)
                     for _ in range(N_JOINTS)]
            if 1500 <= k < 2300:  # drive every joint into a hard stop and hold it there
                v_ref = [1.5 if k < 1900 else -1.5] * N_JOINTS
        running = rng.random() > 0.05
        ramp = 200 <= k % 600 < 260
        stalled = 2 if 1000 <= k < 1100 else -1
        n_sub = rng.choice([1, 2, 2, 4])
        dt = 0.002 / n_sub
        v_kernel = list(v_ref)
        sat = _reference_period(plant, regs, v_ref, n_sub, dt, running, ramp, stalled, n)
        x[dyn.VREF] = v_kernel
        x[dyn.SAT] = 0.0
        dyn.advance_period(x, prm, n_sub, dt, running, ramp, stalled, s4_actuated, bits)
        assert x[dyn.Q].tolist() == plant.q, k
        assert x[dyn.QD].tolist() == plant.qd, k
        assert x[dyn.INTEG].tolist()[:n] == [r.integ for r in regs][:n], k
        assert x[dyn.VREF].tolist() == v_ref, k
        assert (x[dyn.AT_LOW] != 0).tolist() == plant.at_low and (x[dyn.AT_HIGH] != 0).tolist() == plant.at_high
        assert (x[dyn.SAT] != 0).tolist() == sat, k
        want = [(al.ARM_JOINT_FLAGS_LIMIT_LOW if lo else 0) | (al.ARM_JOINT_FLAGS_LIMIT_HIGH if hi else 0)
                | (al.ARM_JOINT_FLAGS_TORQUE_SATURATED if st else 0)
                for lo, hi, st in zip(plant.at_low, plant.at_high, sat)]
        assert [b & ~al.ARM_JOINT_FLAGS_STALLED for b in bits.tolist()] == want, k
        hits["sat"] += any(sat)
        hits["stop"] += any(plant.at_low) or any(plant.at_high)
        hits["ramp"] += ramp and running
        hits["brake"] += not running
    # the run exercised every branch it claims to
    assert all(v > 20 for v in hits.values()), hits


def test_a_saturated_push_against_a_stop_stays_on_the_limit():
    """A long saturated push against a stop leaves finite state and the joint on its limit."""
    pp = PlantParams()
    x, prm = dyn.new_state(), dyn.new_params(pp)
    prm[dyn.KP], prm[dyn.KI], prm[dyn.TMAX] = KP, KI, TMAX
    prm[dyn.PMIN], prm[dyn.PMAX], prm[dyn.AMAX] = PMIN, PMAX, AMAX
    x[dyn.Q, :5] = [0.0, 0.3, 0.0, 1.6, 0.0]
    for _ in range(2000):
        x[dyn.VREF] = [0.0, 0.0, 0.0, 0.0, 2.0, 0.0]
        dyn.advance_period(x, prm, 2, 0.001, True, False, -1, False, dyn.new_bits())
    assert np.isfinite(x).all()
    assert x[dyn.Q, 4] == PMAX[4] and x[dyn.AT_HIGH, 4] == 1.0 and x[dyn.QD, 4] == 0.0


def test_stall_detection_needs_a_command_no_motion_and_no_stop():
    """A joint commanded at 0.3 rad/s but blocked (stalled) gets STALLED after STALL_S and the kernel
    reports it; the same command on a free joint never does."""
    pp = PlantParams()
    x, prm, bits = dyn.new_state(), dyn.new_params(pp), dyn.new_bits()
    prm[dyn.KP], prm[dyn.KI], prm[dyn.TMAX] = KP, KI, TMAX
    prm[dyn.PMIN], prm[dyn.PMAX], prm[dyn.AMAX] = PMIN, PMAX, AMAX
    x[dyn.Q, :5] = [0.0, 0.3, 0.0, 1.0, 0.0]
    got = []
    for k in range(150):  # 0.3 s at 500 Hz
        x[dyn.VREF] = [0.0, 0.0, 0.0, 0.3, 0.3, 0.0]
        got.append(dyn.advance_period(x, prm, 2, 0.001, True, False, 3, False, bits))
    assert not got[90] and got[-1], "stalled after 0.2 s, not before"
    assert bits[3] & al.ARM_JOINT_FLAGS_STALLED and not bits[4] & al.ARM_JOINT_FLAGS_STALLED
    assert x[dyn.STALL, 4] == 0.0 and x[dyn.STALL, 3] >= dyn.STALL_S
