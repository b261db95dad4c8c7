"""Regulator level of the simulator, pure: PI with anti-windup on the plant, gravity, hard stops."""

from __future__ import annotations

import math

from armbridge.firmware_sim.plant import Encoders, Plant, PlantParams, gravity_torques
from armbridge.firmware_sim.regulator import PIRegulator

DT = 1e-3
PMIN = [-1.5, -1.2, -1.6, 0.05, -1.2, -1.5]
PMAX = [1.5, 1.2, 1.6, 2.6, 1.2, 0.0]


class NaivePI:
    """A PI without anti-windup, to show the step test can tell the difference."""

    def __init__(self, kp, ki, tmax):
        self.kp, self.ki, self.tmax, self.integ, self.saturated = kp, ki, tmax, 0.0, False

    def update(self, v_ref, v, dt, blocked_dir=0):
        e = v_ref - v
        self.integ += e * dt
        u = self.kp * e + self.ki * self.integ
        return max(-self.tmax, min(self.tmax, u))


def _step_response(reg, v_ref=1.0, seconds=2.5, joint=0):
    plant = Plant(PlantParams(), [0.0, 0.0, 0.0, 1.6, 0.0], PMIN, PMAX)
    v, sat = [], []
    tau = [0.0] * 6
    for _ in range(int(seconds / DT)):
        tau[joint] = reg.update(v_ref, plant.qd[joint], DT)
        sat.append(abs(tau[joint]) >= reg.tmax)
        plant.step(DT, tau, brake=False)
        v.append(plant.qd[joint])
    return v, sat


def test_saturated_step_settles_without_windup_overshoot():
    """A velocity step that needs more torque than TMAX (S1: 5 N*m, 1.2 kg*m^2 -> ~0.3 s at the limit)
    rises at the torque limit and, once saturation ends, overshoots by < 2 % and settles within 2 %;
    the same PI without anti-windup overshoots by > 10 % (so the bound is a real one)."""
    v, sat = _step_response(PIRegulator(48.0, 384.0, 5.0))
    last_sat = max(i for i, s in enumerate(sat) if s)
    assert last_sat * DT > 0.1, "the step must really saturate the torque"
    after = v[last_sat:]
    assert max(after) < 1.02, f"overshoot {max(after) - 1:.3f} rad/s after saturation ended"
    assert all(abs(x - 1.0) < 0.02 for x in v[last_sat + 500:]), "did not settle within 2 %"
    v_naive, _ = _step_response(NaivePI(48.0, 384.0, 5.0))
    assert max(v_naive) > 1.10, "the naive PI should wind up (test discriminates)"


def test_unsaturated_step_tracks():
    """A small step (no saturation) reaches the reference within 2 % in 0.2 s, against gravity on S2."""
    reg = PIRegulator(48.0, 384.0, 40.0)
    plant = Plant(PlantParams(), [0.0, 0.3, 0.0, 1.6, 0.0], PMIN, PMAX)
    reg.reset(preload_torque=gravity_torques(plant.q, plant.p)[1])
    tau = [0.0] * 6
    for k in range(400):
        tau[1] = reg.update(-0.1, plant.qd[1], DT)
        plant.step(DT, tau, brake=False)
        if k == 200:
            assert abs(plant.qd[1] + 0.1) < 0.002
    assert not reg.saturated


def test_gravity_depends_on_configuration_and_pulls_down():
    """Gravity (along -z, z up) loads S2 so that it would fall toward beta_s > 0 (wrist down); the load
    is largest with the arm horizontal and stretched, shrinks as the arm folds, vanishes on S1."""
    p = PlantParams()
    g_horiz = gravity_torques([0.0, 0.0, 0.0, 0.5, 0.0], p)
    g_fold = gravity_torques([0.0, 0.0, 0.0, 2.5, 0.0], p)
    g_down = gravity_torques([0.0, 1.2, 0.0, 0.5, 0.0], p)
    assert g_horiz[0] == 0.0
    assert g_horiz[1] < 0.0  # a negative load torque accelerates beta_s positive: the wrist drops
    assert abs(g_fold[1]) < abs(g_horiz[1])
    assert abs(g_down[1]) < abs(g_horiz[1])
    # finite-difference check of dV/dq against the wrist height z_w = -sin(beta)*R
    q = [0.2, 0.4, 0.3, 1.2, 0.2]
    pw = PlantParams(mass_elbow=0.0, mass_hand=0.0, mass_wrist=1.0)

    def v(qq):
        r = 2 * 0.05 + 2 * 0.30 * math.cos(qq[3] / 2)
        return 9.81 * (-math.sin(qq[1]) * r)

    for j in range(5):
        h = 1e-6
        qp, qm = list(q), list(q)
        qp[j] += h
        qm[j] -= h
        assert abs((v(qp) - v(qm)) / (2 * h) - gravity_torques(q, pw)[j]) < 1e-5


def test_hard_stop_clamps_and_zeroes_velocity():
    """Driven into PMAX the joint stops exactly there, velocity 0, LIMIT flag raised; driven back it leaves."""
    plant = Plant(PlantParams(), [0.0, 0.0, 0.0, 1.6, 1.0], PMIN, PMAX)
    reg = PIRegulator(0.8, 6.4, 3.0)
    tau = [0.0] * 6
    for _ in range(1500):
        tau[4] = reg.update(2.0, plant.qd[4], DT, 1 if plant.at_high[4] else 0)
        plant.step(DT, tau, brake=False)
    assert plant.q[4] == PMAX[4] and plant.qd[4] == 0.0 and plant.at_high[4]
    for _ in range(100):
        tau[4] = reg.update(-1.0, plant.qd[4], DT, 1 if plant.at_high[4] else 0)
        plant.step(DT, tau, brake=False)
    assert plant.q[4] < PMAX[4] - 0.02 and not plant.at_high[4], "integrator wound up against the stop"


def test_brake_holds_and_coupled_s4():
    """With the brake on nothing moves under gravity; S4 (coupled) reads -gamma_e/2."""
    plant = Plant(PlantParams(), [0.0, 0.3, 0.0, 1.6, 0.0], PMIN, PMAX)
    q0 = list(plant.q)
    for _ in range(1000):
        plant.step(DT, [0.0] * 6, brake=True)
    assert plant.q == q0
    assert plant.q[5] == -0.8


def test_encoder_quantization():
    """counts = round(angle * 4096 * 100 / 2 pi); velocity = count difference / period."""
    enc = Encoders()
    c0, _ = enc.sample([0.0, 1.0, -1.0, 0.5, 0.0, 0.0], 0.002)
    assert c0[1] == round(409600 / (2 * math.pi)) and c0[2] == -c0[1]
    c1, v1 = enc.sample([0.0, 1.0 + 1e-3, -1.0, 0.5, 0.0, 0.0], 0.002)
    assert v1[1] == (c1[1] - c0[1]) / 0.002 and v1[0] == 0.0
