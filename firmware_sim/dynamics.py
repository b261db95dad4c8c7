"""One stream period of the regulator level, compiled: PI regulators + plant for n internal steps.

The laws are `armbridge.firmware_sim.regulator.pi_update` and `armbridge.firmware_sim.plant.gravity_into` / `plant_step`,
each in its own file; this kernel runs them for every joint and internal step of a period in one
compiled call, because doing it from Python (PIRegulator and Plant objects, one call per joint and step)
costs ~12 µs per 500 Hz period and the lockstep simulator's whole budget per period is ~50 µs.
tests/test_sim_dynamics.py checks that the kernel gives bit-identical trajectories to that composition
from Python, over saturation, hard stops, the watchdog ramp, brakes and a stalled joint.

Pure computation, no I/O. State and parameters are float64 arrays indexed [row, slot] (slots as in
armbridge.drivers.dialect.JOINT_SLOTS); the row names are below. SI units: rad, rad/s, N*m, kg*m^2, s.
"""

# numba caches this module's kernels (cache=True) keyed by this file's mtime and size, and its cache
# names the module (armbridge.*): a change of import name must change the file, or old caches load.

from __future__ import annotations

import numpy as np
from numba import njit

from armbridge.drivers import armlink as al
from armbridge.firmware_sim import plant as _plant
from armbridge.firmware_sim.plant import N_JOINTS, PlantParams, gravity_into, gravity_torques, plant_step
from armbridge.firmware_sim.regulator import pi_update

#: A joint counts as stalled when commanded faster than STALL_REF but moving slower than STALL_V for
#: STALL_S (and not on a hard stop).
STALL_REF = 0.05    # rad/s
STALL_V = 0.005     # rad/s
STALL_S = 0.2       # s

# state rows: the plant's first (a Plant can live on x[:4]); STALL: seconds the joint has been stalled
Q, QD, AT_LOW, AT_HIGH = _plant.Q, _plant.QD, _plant.AT_LOW, _plant.AT_HIGH
INTEG, VREF, SAT, TAU, STALL = range(4, 9)
N_STATE = 9
# per-joint ARM_JOINT_FLAGS bits the kernel sets (the controller adds enabled, watchdog, encoder)
_F_LOW, _F_HIGH = al.ARM_JOINT_FLAGS_LIMIT_LOW, al.ARM_JOINT_FLAGS_LIMIT_HIGH
_F_SAT, _F_STALLED = al.ARM_JOINT_FLAGS_TORQUE_SATURATED, al.ARM_JOINT_FLAGS_STALLED
# parameter rows; MASS holds (elbow, wrist, hand) in slots 0..2
KP, KI, TMAX, INERTIA, VISCOUS, COULOMB, PMIN, PMAX, AMAX, MASS = range(10)
N_PARAM = 10


def new_state() -> np.ndarray:
    return np.zeros((N_STATE, N_JOINTS))


def new_bits() -> np.ndarray:
    return np.zeros(N_JOINTS, dtype=np.int64)


def new_params(p: PlantParams) -> np.ndarray:
    prm = np.zeros((N_PARAM, N_JOINTS))
    prm[INERTIA], prm[VISCOUS], prm[COULOMB] = p.inertia, p.viscous, p.coulomb
    prm[MASS, :3] = (p.mass_elbow, p.mass_wrist, p.mass_hand)
    return prm


def warmup() -> None:
    """Compile (or load from numba's on-disk cache) the period kernel now, on scratch arrays: its first
    call otherwise costs 0.2 s (cache load) to seconds (a clean checkout compiles), and made inside a
    running simulator it is a stall during which the host's first states never go out."""
    x, prm, bits = new_state(), new_params(PlantParams()), new_bits()
    advance_period(x, prm, 1, 1e-3, True, False, -1, False, bits)
    regulate_step(x, prm, 1e-3, False, N_JOINTS)  # the MuJoCo plant calls these two from Python
    finish_period(x, 1e-3, True, N_JOINTS, bits)
    gravity_into(x[Q], 1.0, 1.0, 1.0, np.zeros(N_JOINTS))


@njit(cache=True)
def regulate_step(x, prm, dt, ramp, n):
    """One internal step of the regulators on the first n joints, in place on x: the watchdog ramp of VREF
    (ramp), then each PI regulator's torque into TAU from QD (SAT OR-ed). The plant-independent half of a
    step: advance_period runs it before the built-in plant, armbridge.firmware_sim.mujoco_plant before MuJoCo."""
    qd, integ, vref = x[QD], x[INTEG], x[VREF]
    low, high, sat, tau = x[AT_LOW], x[AT_HIGH], x[SAT], x[TAU]
    if ramp:
        for i in range(n):
            r, step = vref[i], prm[AMAX, i] * dt
            vref[i] = 0.0 if abs(r) <= step else r - np.copysign(step, r)
    for i in range(n):
        blocked = -1 if low[i] != 0.0 else (1 if high[i] != 0.0 else 0)
        u, integ[i], saturated = pi_update(prm[KP, i], prm[KI, i], prm[TMAX, i], integ[i], vref[i],
                                           qd[i], dt, blocked)
        tau[i] = u
        if saturated:
            sat[i] = 1.0


@njit(cache=True)
def finish_period(x, period, running, n, bits):
    """After a period's steps: stall detection over the period (STALL row) and each joint's
    limit/saturation/stall flag bits into `bits`; True if a joint stalled."""
    qd, vref, low, high, sat = x[QD], x[VREF], x[AT_LOW], x[AT_HIGH], x[SAT]
    # Stall detection: commanded to move, output not moving, not on a hard stop.
    any_stalled = False
    for i in range(n):
        if (running and abs(vref[i]) > STALL_REF and abs(qd[i]) < STALL_V
                and low[i] == 0.0 and high[i] == 0.0):
            x[STALL, i] += period
        else:
            x[STALL, i] = 0.0
        if x[STALL, i] >= STALL_S:
            any_stalled = True
    for i in range(N_JOINTS):
        bits[i] = ((_F_LOW if low[i] != 0.0 else 0) | (_F_HIGH if high[i] != 0.0 else 0)
                   | (_F_SAT if sat[i] != 0.0 else 0) | (_F_STALLED if x[STALL, i] >= STALL_S else 0))
    return any_stalled


@njit(cache=True)
def advance_period(x, prm, n_sub, dt, running, ramp, stalled, s4_actuated, bits):
    """Run n_sub steps of dt seconds in place on state x with parameters prm; True if a joint stalled.

    running: regulators on (enabled, brakes released); otherwise the brakes hold every joint.
    ramp: the watchdog ramps VREF to zero at AMAX. stalled: a joint index blocked mid-range, or -1
    (fault injection). SAT is OR-ed over the steps. Afterwards: stall detection over the period (STALL
    row) and each joint's limit/saturation/stall flag bits into `bits` (int64).
    """
    n = N_JOINTS if s4_actuated else N_JOINTS - 1
    q, qd = x[Q], x[QD]
    low, high, tau = x[AT_LOW], x[AT_HIGH], x[TAU]
    grav = np.zeros(N_JOINTS)
    tau[:] = 0.0
    x[SAT] = 0.0
    me, mw, mh = prm[MASS, 0], prm[MASS, 1], prm[MASS, 2]
    for _ in range(n_sub):
        if running:
            regulate_step(x, prm, dt, ramp, n)
        brake = not running
        if not brake:
            gravity_into(q, me, mw, mh, grav)
        plant_step(q, qd, low, high, tau, grav, prm[INERTIA], prm[VISCOUS], prm[COULOMB], prm[PMIN],
                   prm[PMAX], dt, brake, stalled, n, s4_actuated)
    return finish_period(x, dt * n_sub, running, n, bits)


class BuiltinPlant:
    """The hand-written plant (armbridge.firmware_sim.plant) behind the controller's plant interface:
    `advance_period` (the signature of this module's kernel), `holding_torques(q)` (the torque per slot
    that holds configuration q against gravity: the regulators' preload at brake release) and
    `set_limits(pmin, pmax)` (the hard stops changed; this plant reads them from prm), `contact` (the
    arm touched the environment during the last period: ARM_FAULT_CONTACT). The other
    implementation is armbridge.firmware_sim.mujoco_plant.MujocoPlant."""

    name = "builtin"
    contact = False  # no environment to touch (MujocoPlant's scene has one)
    advance_period = staticmethod(advance_period)  # the compiled kernel itself: no call in between

    def __init__(self, params: PlantParams):
        self.p = params

    def holding_torques(self, q) -> list[float]:
        return gravity_torques(q, self.p)

    def set_limits(self, pmin, pmax) -> None:
        pass
