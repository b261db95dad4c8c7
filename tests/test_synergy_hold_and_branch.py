"""Issue 11, items 1 and 2, at the kernel level.

1. At neutral nothing moves, in any movement type: every set-point is exactly zero after activation, after
   mode switches at neutral, after re-arming, with S4 actuated and off its coupling, from any pose.
2. C1 never changes branch by itself: at the S3/W window the wrist slows to a stop against the named
   constraint, and no reference ever moves faster than its joint's vel_max.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from _synergy_sim import raw_from_u, simulate
from hypothesis import given, settings
from hypothesis import strategies as st

from armbridge.synergy import SynergyConfig, SynergyInputs, SynergyState, c1, c1_branch, step
from armbridge.synergy.converters import shoulder_direction_scalar

CFG = SynergyConfig.default()
CFG_S4 = dataclasses.replace(CFG, geometry=dataclasses.replace(CFG.geometry, s4_actuated=True))
VMAX = np.array([lim.vel_max for lim in CFG.geometry.limits.by_slot()])
DT = 0.002
NEUTRAL = raw_from_u(0.0, 0.0, 0.0)

# poses spread over the workspace: the hand anywhere but along C1's neutral direction (+x)
_rng = np.random.default_rng(11)
POSES = [(0.0, 0.3, 0.0, 1.6, 0.0),              # the simulator's default pose (the demo)
         (0.4, -0.2, 1.2, 1.1, -0.6), (-1.0, 0.7, -2.5, 2.6, 1.2), (0.86, -0.417, 2.9, 1.401, 0.881)]
POSES += [tuple(_rng.uniform((-1.4, -1.0, -2.8, 0.3, -1.4), (1.4, 1.0, 2.8, 2.8, 1.4))) for _ in range(8)]


def _neutral_raw(rng):
    """Neutral with transducer noise inside the deadband (200 counts)."""
    return tuple(float(32768 + rng.integers(-150, 151)) for _ in range(4))


def _run(cfg, q, state, selectors, rng, active=True, s4_offset=0.0, raw=None):
    """Ticks at neutral (one per selector entry) on an ideal plant; the commands."""
    q = np.array(q, dtype=float)
    s4 = -q[3] / 2 + s4_offset
    cmds = []
    for sel in selectors:
        out, state = step(cfg, state, SynergyInputs(
            dt_s=DT, q_measured=tuple(q), raw_channels=raw or _neutral_raw(rng), sample_age_s=0.001,
            selector=sel, active=active, s4_measured=s4))
        cmd = np.array(out.qdot_cmd)
        cmds.append(cmd)
        q = q + cmd[:5] * DT
        s4 = s4 + cmd[5] * DT
    return np.array(cmds), state, q, out


@pytest.mark.parametrize("cfg", [CFG, CFG_S4], ids=["s4_coupled", "s4_actuated"])
@pytest.mark.parametrize("mode", [0, 1, 2, 3])
def test_neutral_gives_exactly_zero_commands_in_every_mode(cfg, mode):
    """200 ticks at neutral after activation in each mode, from 12 poses (S4 0.04 rad off its coupling
    when actuated): every set-point is exactly 0.0, and the memory holds alpha_s, gamma_w."""
    rng = np.random.default_rng(mode)
    for q0 in POSES:
        cmds, stt, q, out = _run(cfg, q0, SynergyState.initial(), [mode] * 200, rng, s4_offset=0.04)
        assert np.all(cmds == 0.0), (q0, mode, np.abs(cmds).max(), out.limit)
        if mode != 0:
            assert out.references == {"alpha_s": q0[2], "gamma_w": q0[4]}
            assert out.memory["alpha_s"] == q0[2] and out.memory["gamma_w"] == q0[4]
        if mode in (1, 2):
            assert "held" in out.reason and out.limit == "none"


@pytest.mark.parametrize("cfg", [CFG, CFG_S4], ids=["s4_coupled", "s4_actuated"])
def test_mode_switches_and_rearming_at_neutral_give_exactly_zero(cfg):
    """Every switch between the four types at neutral, then a FAULT-like inactive spell and re-arming: 0.0."""
    rng = np.random.default_rng(5)
    order = [1, 2, 3, 0, 1, 3, 2, 0, 2, 1, 0, 3, 1]
    sels = [s for s in order for _ in range(40)]
    for q0 in POSES:
        cmds, stt, q, _ = _run(cfg, q0, SynergyState.initial(), sels, rng, s4_offset=-0.03)
        assert np.all(cmds == 0.0), (q0, np.abs(cmds).max())
        _, stt, q, _ = _run(cfg, q, stt, [1] * 20, rng, active=False)
        cmds, stt, q, _ = _run(cfg, q, stt, [1] * 100 + [2] * 100, rng, s4_offset=-0.03)
        assert np.all(cmds == 0.0), (q0, np.abs(cmds).max())


def test_rearming_after_motion_starts_from_rest_and_stays_still():
    """Moving fast when the rig faults (inactive), re-armed at neutral (after the daemon's 0.3 s neutral
    hold): nothing of the old command, the old entry offset, the old tracking error or S4's offset moves
    the arm."""
    rng = np.random.default_rng(9)
    q0 = np.array([0.1, -0.2, 0.9, 1.7, -0.5])   # the hand far from C1's direction: a large entry offset
    run = simulate(CFG_S4, q0, lambda t: (0.8, 0.3, 0.2), lambda t: 1, t_end=0.3, dt=DT, s4_offset=0.05)
    assert np.abs(run["outputs"][-1].qdot_cmd).max() > 0.1
    q = run["q"][-1] + np.array([0.0, 0.0, 0.05, 0.0, -0.05])   # and the arm drifted while disarmed
    _, stt, q, _ = _run(CFG_S4, q, run["state"], [1] * int(0.3 / DT), rng, active=False)
    cmds, stt, q, _ = _run(CFG_S4, q, stt, [1] * 300, rng, s4_offset=0.05)
    assert np.all(cmds == 0.0), np.abs(cmds).max()


def test_releasing_the_signal_stops_the_hand():
    """Tangential from a hand far off C1's direction: the offset shrinks only while the wrist travels.
    Once the patient lets go (u1 back to 0, u2/u3 held) alpha_s and gamma_w come to rest within the
    wrist's own deceleration, with the offset still unfinished: no motion by elapsed time alone."""
    q0 = np.array([0.1, -0.2, 0.9, 1.7, -0.5])
    cfg = CFG

    def u(t):
        return (0.4 if t < 0.25 else 0.0, 0.2, 0.1)
    run = simulate(cfg, q0, u, lambda t: 1, t_end=2.0, dt=DT)
    ref = np.array([[o.references["alpha_s"], o.references["gamma_w"]] for o in run["outputs"]])
    v_w = np.array([o.v_w for o in run["outputs"]])
    held = np.nonzero(v_w == 0.0)[0]
    assert held.size and held[0] < 0.5 / DT
    # from the first held tick on the references do not move at all
    assert np.all(ref[held[0]:] == ref[held[0]])
    # the hand is still off C1's direction (the offset was not blended out by time)
    want = c1_branch(run["q"][-1], 0.2 * math.pi / 2, 0.1 * math.pi / 2, cfg.geometry)[0]
    assert np.abs(ref[-1] - want).max() > 0.1
    # and orientation joints rest: their set-points are zero once the wrist stopped
    cmd = np.array([o.qdot_cmd for o in run["outputs"]])
    assert np.all(cmd[int(1.0 / DT):, [2, 4]] == 0.0)
    assert np.abs(cmd[-1]).max() < 1e-6


def test_leaving_the_hold_is_bumpless_and_the_offset_shrinks_with_travel():
    """From a held pose, u1 pushed: the reference starts at the held value, then approaches C1's target
    in proportion to the wrist's travel (blend_per_m rad per metre)."""
    q0 = np.array([0.1, -0.2, 0.9, 1.7, -0.5])
    run = simulate(CFG, q0, lambda t: (0.0 if t < 0.2 else 0.5, 0.0, 0.0), lambda t: 1, t_end=1.2, dt=DT)
    ref = np.array([[o.references["alpha_s"], o.references["gamma_w"]] for o in run["outputs"]])
    n0 = int(0.2 / DT) + 1
    np.testing.assert_array_equal(ref[:n0], np.broadcast_to(q0[[2, 4]], (n0, 2)))
    assert np.all(np.abs(np.diff(ref, axis=0)) <= VMAX[[2, 4]] * DT + 1e-12)
    # the offset to C1 shrank while the wrist travelled
    want0 = c1_branch(q0, 0.0, 0.0, CFG.geometry)[0]
    want1 = c1_branch(run["q"][-1], 0.0, 0.0, CFG.geometry)[0]
    assert np.abs(ref[-1] - want1).max() < np.abs(q0[[2, 4]] - want0).max() - 0.1


def test_c1_rates_match_finite_differences():
    """c1_rates_from_x: the alpha_s, gamma_w rates a wrist motion causes at a fixed direction, vs C1 at
    q and q + qdot·h (both branches)."""
    from armbridge.synergy.converters import c1_rates_from_x
    rng = np.random.default_rng(2)
    h = 1e-7
    for _ in range(200):
        q = rng.uniform((-1.5, -1.0, -3.0, 0.3, -1.5), (1.5, 1.0, 3.0, 2.8, 1.5))
        phi, theta = rng.uniform(-math.pi, math.pi), rng.uniform(-1.4, 1.4)
        qd = rng.uniform(-1, 1, 5)
        x1, y1, z1 = shoulder_direction_scalar(q[0], q[1], phi, theta)
        if y1 * y1 + z1 * z1 < 1e-3:
            continue
        a0, g0 = c1(q, phi, theta)
        a1, g1 = c1(q + qd * h, phi, theta)
        d = phi - q[0]
        for br in (0, 1):
            ra, rg = c1_rates_from_x(x1, y1, z1, math.cos(d), math.sin(d), math.cos(theta), math.cos(q[1]),
                                     math.sin(q[1]), br, qd[0], qd[1], qd[3])
            da = (a1 - a0 + math.pi) % (2 * math.pi) - math.pi
            dg0 = g1 - g0
            dg = dg0 if br == 0 else -(dg0 + 0.5 * qd[3] * h) - 0.5 * qd[3] * h
            assert ra == pytest.approx(da / h, rel=1e-4, abs=1e-5)
            assert rg == pytest.approx(dg / h, rel=1e-4, abs=1e-5)


def _aligned(q0, phi, theta):
    q = np.array(q0, dtype=float)
    q[2], q[4] = c1_branch(q, phi, theta, CFG.geometry)[0]
    return q


@pytest.mark.parametrize("q0, u, sel", [
    # tangential: the wrist walks the hand toward alpha_s = 3.0 (on main: 3.0 -> -0.14 rad in one tick)
    ((0.86, -0.417, 2.622, 1.401, 0.881), (0.41, -0.11, -0.24), 1),
    # translatory: the held world direction needs alpha_s past 3.0 as the wrist moves
    ((0.503, -0.362, 2.922, 0.84, -0.63), (0.35, 0.37, 0.03), 2),
])
def test_at_the_s3_window_the_wrist_stops_instead_of_changing_branch(q0, u, sel):
    """Driving the hand into the S3 limit: no reference ever moves more than vel_max·dt in a tick, C1's
    branch is kept, and the whole arm slows to a stop against `orientation_limit` naming S3."""
    phi, theta = u[1] * math.pi / 2, u[2] * math.pi / 2
    q0 = _aligned(q0, phi, theta) if sel == 1 else np.array(q0)
    dt = 0.01
    run = simulate(CFG, q0, lambda t: u, lambda t: sel, t_end=4.0, dt=dt)
    outs = run["outputs"]
    ref = np.array([[o.references["alpha_s"], o.references["gamma_w"]] for o in outs])
    steps = np.abs(np.diff(ref, axis=0))
    assert steps[:, 0].max() <= VMAX[2] * dt + 1e-9, steps[:, 0].max()
    assert steps[:, 1].max() <= VMAX[4] * dt + 1e-9, steps[:, 1].max()
    lim = CFG.geometry.limits.s3
    assert ref[:, 0].max() <= lim.pos_max + 1e-12 and ref[-1, 0] > lim.pos_max - 0.01   # it got there
    cmd = np.array([o.qdot_cmd for o in outs])
    assert np.abs(cmd[-1]).max() < 1e-4, cmd[-1]           # at rest against the window
    assert np.abs(cmd[int(0.2 / dt)]).max() > 0.05          # after having moved
    last = outs[-1]
    assert last.limit == "orientation_limit" and "S3" in last.reason, (last.limit, last.reason)
    assert run["q"][:, 2].max() <= lim.pos_max + 1e-9


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-1.0, 1.0),
                          st.integers(0, 3), st.integers(1, 30)), min_size=3, max_size=25),
       st.tuples(st.floats(-1.5, 1.5), st.floats(-1.1, 1.1), st.floats(-2.95, 2.95), st.floats(0.2, 2.9),
                 st.floats(-1.55, 1.55)),
       st.booleans())
def test_references_never_jump(seq, q0, signed):
    """Random signal sequences (steps in every channel, mode switches), poses and speed sign: within each
    run of one mode a reference moves at most vel_max·dt per tick; on entering a mode it starts at the
    measured value."""
    mapping = dataclasses.replace(CFG.mapping, signed_speed=signed)
    cfg = dataclasses.replace(CFG, mapping=mapping)
    dt = 0.01
    stt = SynergyState.initial()
    q = np.array(q0)
    prev = None
    for u1, u2, u3, sel, n in seq:
        for _ in range(n):
            out, stt = step(cfg, stt, SynergyInputs(dt_s=dt, q_measured=tuple(q), raw_channels=raw_from_u(
                u1, u2, u3), sample_age_s=0.0, selector=sel, active=True))
            ref = out.references
            if ref["alpha_s"] is None:
                prev = None
            elif prev is None or prev[0] != out.mode:
                assert (ref["alpha_s"], ref["gamma_w"]) == (q[2], q[4])
                prev = (out.mode, ref["alpha_s"], ref["gamma_w"])
            else:
                assert abs(ref["alpha_s"] - prev[1]) <= VMAX[2] * dt + 1e-9, (prev, ref)
                assert abs(ref["gamma_w"] - prev[2]) <= VMAX[4] * dt + 1e-9, (prev, ref)
                prev = (out.mode, ref["alpha_s"], ref["gamma_w"])
            q = q + np.array(out.qdot_cmd)[:5] * dt


def test_v_w_rest_is_validated_against_v_max():
    """v_w_rest at or above v_max would keep the wrist from ever moving: refused, naming the key."""
    from armbridge.config import ConfigError, build
    with pytest.raises(ConfigError, match="v_w_rest"):
        build(SynergyConfig, {"mapping": {"v_w_rest": 0.2}}, "rig.toml", "synergy", default=CFG)
    with pytest.raises(ConfigError, match="v_w_rest"):
        build(SynergyConfig, {"mapping": {"v_w_rest": -0.1}}, "rig.toml", "synergy", default=CFG)
    cfg = build(SynergyConfig, {"mapping": {"v_w_rest": 0.02}}, "rig.toml", "synergy", default=CFG)
    assert cfg.mapping.v_w_rest == 0.02


def test_what_arming_calls_neutral_is_rest():
    """u1 held just inside the daemon's neutral tolerance (0.08): v_w = 0, nothing moves; just above the
    rest deadband v_w grows from 0 continuously, and full u1 still gives v_max."""
    rng = np.random.default_rng(1)
    cal = CFG.mapping.ch0

    def raw_for(*u):   # raw counts whose normalised u (after the channel deadband) is exactly u
        return tuple(cal.neutral + math.copysign(cal.deadband + abs(x) * (cal.full_scale - cal.deadband), x)
                     if x else cal.neutral for x in u + (0.0,))
    raw = raw_for(0.0799, 0.05, -0.05)
    cmds, _, _, out = _run(CFG, POSES[0], SynergyState.initial(), [1] * 100, rng, raw=raw)
    assert out.u[0] == pytest.approx(0.0799) and out.v_w == 0.0 and np.all(cmds == 0.0)
    rest, vmax = CFG.mapping.v_w_rest, CFG.mapping.v_max
    for u1, want in ((rest / vmax + 0.01, 0.01 * vmax * vmax / (vmax - rest)), (1.0, vmax)):
        _, _, _, out = _run(CFG, POSES[0], SynergyState.initial(), [1], rng, raw=raw_for(u1, 0.0, 0.0))
        assert out.v_w == pytest.approx(want, rel=1e-3)
