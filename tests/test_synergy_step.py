"""The synergy step in closed loop with an ideal plant: movement types, limits, switching, batch path."""

from __future__ import annotations

import dataclasses
import math
import typing

import numpy as np
import pytest
from _synergy_sim import raw_from_u, simulate
from hypothesis import given, settings
from hypothesis import strategies as st

from armbridge.synergy import (
    LIMIT_NAMES, ArmGeometry, MovementType, SynergyConfig, SynergyInputs, SynergyState, c1, hand_direction,
    step, step_batch, wrist_position,
)

CFG = SynergyConfig.default()
VMAX = np.array([lim.vel_max for lim in CFG.geometry.limits.by_slot()])
AMAX = np.array([lim.acc_max for lim in CFG.geometry.limits.by_slot()])
DT = 0.01


def _aligned_q0(phi, theta, q0=(0.2, -0.3, 0.0, 1.8, 0.0)):
    q = np.array(q0, dtype=float)
    q[2], q[4] = c1(q, phi, theta)
    return q


def _angle(a, b):
    c = np.sum(a * b, -1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.arccos(np.clip(c, -1, 1))


def _u_curve(t):
    return 0.5, 0.3 * math.cos(0.6 * t), 0.2 + 0.1 * math.sin(0.9 * t)


def _cmds(run):
    return np.array([o.qdot_cmd for o in run["outputs"]])


def test_tangential_keeps_the_hand_colinear_with_the_wrist_velocity():
    """5 s of tangential motion on a curved path: the hand points along the wrist's velocity (< 0.03 rad)."""
    q0 = _aligned_q0(0.3 * math.pi / 2, 0.2 * math.pi / 2)
    run = simulate(CFG, q0, _u_curve, lambda t: 1, t_end=5.0, dt=DT)
    w = wrist_position(run["q"], CFG.geometry)
    dw = np.diff(w, axis=0)
    moving = np.linalg.norm(dw, axis=1) > 1e-5   # the wrist moves in (almost) all ticks
    assert moving.sum() > 400
    ang = _angle(dw[moving], hand_direction(run["q"][:-1][moving]))
    assert ang.max() < 0.03
    # and the path really curved (this is not a straight line)
    assert _angle(dw[moving][0], dw[moving][-1]) > 0.2


def test_translatory_keeps_the_hand_world_direction():
    """Translatory: the hand's world direction stays at its value at entry (< 0.002 rad over 5 s)."""
    q0 = np.array([0.2, -0.3, -0.7, 1.8, 0.4])
    run = simulate(CFG, q0, _u_curve, lambda t: 2, t_end=5.0, dt=DT)
    h = hand_direction(run["q"])
    assert _angle(h, h[0]).max() < 2e-3
    assert np.linalg.norm(wrist_position(run["q"][-1]) - wrist_position(q0)) > 0.1  # the wrist moved
    assert np.ptp(run["q"][:, 2]) + np.ptp(run["q"][:, 4]) > 0.05   # alpha_s/gamma_w worked to keep the hand direction
    mem = run["outputs"][0].memory
    want = hand_direction(q0)
    assert mem["phi"] == pytest.approx(math.atan2(want[1], want[0]), abs=1e-12)
    assert mem["theta"] == pytest.approx(-math.asin(want[2]), abs=1e-12)
    assert mem["alpha_s"] is None and mem["gamma_w"] is None


def test_fixed_hand_keeps_alpha_s_and_gamma_w():
    """Fixed hand: alpha_s and gamma_w do not move while the wrist does."""
    q0 = np.array([0.2, -0.3, -0.7, 1.8, 0.4])
    run = simulate(CFG, q0, _u_curve, lambda t: 3, t_end=5.0, dt=DT)
    np.testing.assert_allclose(run["q"][:, [2, 4]], np.broadcast_to(q0[[2, 4]], (501, 2)), atol=1e-12)
    assert np.linalg.norm(wrist_position(run["q"][-1]) - wrist_position(q0)) > 0.1
    assert run["outputs"][-1].memory == {"phi": None, "theta": None, "alpha_s": -0.7, "gamma_w": 0.4}


def test_wrist_follows_the_commanded_velocity_away_from_limits():
    """Away from limits, the commanded wrist velocity equals v_w·(cos φ cos ϑ, sin φ cos ϑ, -sin ϑ)."""
    q0 = _aligned_q0(0.0, 0.0, (0.0, 0.0, 0.0, 2.0, 0.0))
    run = simulate(CFG, q0, lambda t: (0.3, 0.1, 0.1), lambda t: 1, t_end=1.0, dt=DT)
    last = run["outputs"][-1]
    assert last.scale == pytest.approx(1.0, abs=1e-9) and last.limit == "none"
    ct = math.cos(last.theta)
    want = last.v_w * np.array([math.cos(last.phi) * ct, math.sin(last.phi) * ct, -math.sin(last.theta)])
    np.testing.assert_allclose(last.wrist_velocity, want, rtol=1e-6, atol=1e-9)
    # and the plant's wrist actually moved that way
    dw = (wrist_position(run["q"][-1]) - wrist_position(run["q"][-2])) / DT
    np.testing.assert_allclose(dw, want, rtol=0.01, atol=1e-4)


def test_approaching_the_straight_arm_stops_before_the_limit_without_a_spike():
    """Driving outward: gamma_e stops at the edge minimum, gamma_e_dot stays bounded and smooth."""
    q0 = np.array([0.0, 0.0, 0.0, 1.0, 0.0])
    # straight out along the shoulder-to-wrist axis (phi = gamma_s, theta = -beta_s = 0)
    run = simulate(CFG, q0, lambda t: (1.0, 0.0, 0.0), lambda t: 3, t_end=5.0, dt=DT)
    ge = run["q"][:, 3]
    cmd = _cmds(run)
    edge = CFG.margins.edge_gamma_e_min
    assert ge.min() >= edge - 1e-9
    assert ge[-1] < edge + 0.02                      # it did get there
    assert np.abs(cmd[:, 3]).max() <= VMAX[3] + 1e-12
    assert np.abs(np.diff(cmd[:, 3])).max() <= AMAX[3] * DT * (1 + 1e-9)   # no spike: bounded jerk-free
    assert abs(cmd[-1, 3]) < 1e-3                    # at rest at the edge
    limits = [o.limit for o in run["outputs"]]
    assert "workspace_edge" in limits
    # inward motion from the edge is allowed at once
    st, qe = run["state"], tuple(run["q"][-1])
    signed = dataclasses.replace(CFG, mapping=dataclasses.replace(CFG.mapping, signed_speed=True))
    back = simulate(signed, qe, lambda t: (-1.0, 0.0, 0.0), lambda t: 3, t_end=0.5, dt=DT, state=st)
    assert back["q"][-1, 3] > edge + 0.1 and back["outputs"][-1].scale == pytest.approx(1.0)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-1.2, 1.2), st.floats(-1.2, 1.2), st.floats(-1.2, 1.2),
                          st.integers(0, 3)), min_size=5, max_size=40),
       st.tuples(st.floats(-1.5, 1.5), st.floats(-1.1, 1.1), st.floats(-2.9, 2.9), st.floats(0.12, 2.9),
                 st.floats(-1.5, 1.5)),
       st.booleans())
def test_no_commanded_joint_velocity_exceeds_its_limit(seq, q0, s4_actuated):
    """Random signals, selectors and start states: |qdot_cmd| <= vel_max on every slot, every tick."""
    geo = dataclasses.replace(CFG.geometry, s4_actuated=s4_actuated)
    cfg = dataclasses.replace(CFG, geometry=geo)
    stt = SynergyState.initial()
    q = np.array(q0)
    for u1, u2, u3, sel in seq:
        for _ in range(5):
            out, stt = step(cfg, stt, SynergyInputs(dt_s=DT, q_measured=tuple(q), raw_channels=raw_from_u(
                u1, u2, u3), sample_age_s=0.0, selector=sel, active=True, s4_measured=-q[3] / 2))
            cmd = np.array(out.qdot_cmd)
            assert np.all(np.isfinite(cmd))
            assert np.all(np.abs(cmd) <= VMAX + 1e-12), (cmd, out.limit)
            assert 0.0 <= out.scale <= 1.0 and out.limit in LIMIT_NAMES
            q = q + cmd[:5] * DT


def test_acceleration_limits_hold_in_normal_motion():
    """Over a run with changing signals and mode switches, no slot's command changes by > acc_max·dt."""
    sel = lambda t: (1, 2, 3, 1, 0, 1)[min(5, int(t))]  # noqa: E731
    run = simulate(CFG, _aligned_q0(0.4, 0.3), _u_curve, sel, t_end=6.0, dt=DT)
    cmd = np.vstack([np.zeros(6), _cmds(run)])
    assert np.all(np.abs(np.diff(cmd, axis=0)) <= AMAX * DT * (1 + 1e-9) + 1e-15)


def test_mode_switches_do_not_jump_the_references():
    """At every switch the alpha_s/gamma_w references start at the measured values and move smoothly."""
    sel = lambda t: (1, 2, 3, 1, 2, 1)[min(5, int(t / 0.8))]  # noqa: E731
    q0 = np.array([0.1, -0.2, 0.9, 1.7, -0.5])   # hand NOT along the initial direction
    run = simulate(CFG, q0, _u_curve, sel, t_end=4.8, dt=DT)
    outs, q = run["outputs"], run["q"]
    ref = np.array([[o.references["alpha_s"], o.references["gamma_w"]] for o in outs])
    modes = [o.mode for o in outs]
    switches = [i for i in range(1, len(outs)) if modes[i] != modes[i - 1]] + [0]
    assert len(switches) >= 5
    for i in switches:
        np.testing.assert_allclose(ref[i], q[i, [2, 4]], atol=1e-9)   # starts at the measured state
    # within a mode the reference moves smoothly (C1 of a smooth path, plus the blend)...
    steps = np.abs(np.diff(ref, axis=0))
    within = np.array([modes[i + 1] == modes[i] for i in range(len(outs) - 1)])
    assert steps[within].max() < 0.05
    # ...and the set-points never jump, across switches included
    cmd = np.vstack([np.zeros(6), _cmds(run)])
    assert np.all(np.abs(np.diff(cmd, axis=0)) <= AMAX * DT * (1 + 1e-9) + 1e-15)


def test_stop_decelerates_and_inactive_zeroes_and_relatches():
    """STOP brings every set-point to zero within the acceleration limits; inactive gives zero at once;
    memory re-latches from the measured state on activation."""
    q0 = np.array([0.1, -0.2, 0.3, 1.7, -0.2])
    run = simulate(CFG, q0, _u_curve, lambda t: 3 if t < 1 else 0, t_end=2.0, dt=DT)
    cmd = _cmds(run)
    assert np.abs(cmd[99]).max() > 0.01
    assert np.all(cmd[-1] == 0.0)
    assert run["outputs"][-1].limit == "stop" and run["outputs"][-1].mode is MovementType.STOP
    st = run["state"]
    q1 = run["q"][-1] + np.array([0, 0, 0.2, 0, 0.1])   # the arm was moved while inactive
    inp = dict(dt_s=DT, raw_channels=raw_from_u(0.5, 0, 0), sample_age_s=0.0, selector=3)
    out, st = step(CFG, st, SynergyInputs(q_measured=tuple(q1), active=False, **inp))
    assert out.qdot_cmd == (0.0,) * 6 and out.limit == "inactive" and out.memory["alpha_s"] is None
    out, st = step(CFG, st, SynergyInputs(q_measured=tuple(q1), active=True, **inp))
    assert out.memory["alpha_s"] == q1[2] and out.memory["gamma_w"] == q1[4]


def test_s4_actuated_follows_minus_half_gamma_e_and_corrects_an_offset():
    """Actuated S4: set-point -gamma_e_dot/2 plus a correction toward S4 = -gamma_e/2; coupled: slot 5 = 0."""
    cfg = dataclasses.replace(CFG, geometry=dataclasses.replace(CFG.geometry, s4_actuated=True))
    run = simulate(cfg, _aligned_q0(0.2, 0.1), _u_curve, lambda t: 1, t_end=3.0, dt=DT, s4_offset=0.05)
    err = run["s4"] + run["q"][:, 3] / 2
    assert abs(err[0]) == pytest.approx(0.05)
    assert abs(err[-1]) < 1e-3
    coupled = simulate(CFG, _aligned_q0(0.2, 0.1), _u_curve, lambda t: 1, t_end=1.0, dt=DT)
    assert np.all(_cmds(coupled)[:, 5] == 0.0)
    # actuated S4 must be measured: NaN is a non-finite state
    out, _ = step(cfg, SynergyState.initial(), SynergyInputs(
        dt_s=DT, q_measured=(0, 0, 0, 1.5, 0), raw_channels=raw_from_u(0.5, 0, 0), sample_age_s=0,
        selector=1, active=True))
    assert out.limit == "state_invalid" and out.qdot_cmd == (0.0,) * 6


@pytest.mark.parametrize("field, value, reason", [
    ("q_measured", (0.0, float("nan"), 0.0, 1.5, 0.0), "measured state non-finite"),
    ("qdot_measured", (0.0, 0.0, float("inf"), 0.0, 0.0), "measured state non-finite"),
    ("q_measured", (0.0, 0.0, 1.5), "measured state non-finite"),        # wrong length
    ("q_measured", "garbage", "measured state non-finite"),
    ("raw_channels", (None, 1, 2, 3), "non-finite"),
    ("dt_s", 0.0, "dt invalid"),
    ("dt_s", float("nan"), "dt invalid"),
    ("dt_s", 3.0, "dt invalid"),
    ("selector", 7, "selector invalid"),
    ("selector", "TANGENTIAL", "selector invalid"),
])
def test_bad_inputs_give_zero_output_and_a_reason(field, value, reason):
    """NaN, wrong shapes, garbage types, bad dt or selector: zero set-points and a specific reason."""
    base = dict(dt_s=DT, q_measured=(0.0, -0.2, 0.3, 1.5, 0.1), raw_channels=raw_from_u(0.8, 0.3, 0.2),
                sample_age_s=0.0, selector=1, active=True)
    st = SynergyState.initial()
    for _ in range(20):
        out, st = step(CFG, st, SynergyInputs(**base))
    assert np.abs(out.qdot_cmd).max() > 0
    out, st = step(CFG, st, SynergyInputs(**{**base, field: value}))
    assert out.qdot_cmd == (0.0,) * 6
    assert reason in out.reason
    # and the next good tick recovers (from rest, within the acceleration limits)
    out, st = step(CFG, st, SynergyInputs(**base))
    assert np.all(np.abs(out.qdot_cmd) <= AMAX * DT + 1e-12)


def _batch_scenario(n=600, seed=3):  # n >= 500: the faults below sit at fixed ticks
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT
    u = np.stack([0.5 + 0.5 * np.sin(0.7 * t), 0.4 * np.cos(0.5 * t), 0.3 * np.sin(0.3 * t)], 1)
    raw = np.column_stack([32768 + u * 16384 + rng.normal(0, 30, u.shape), np.full(n, 32768.0)])
    sel = np.repeat([1, 2, 3, 0, 1, 7, 2, 3, 1, 1], n // 10)
    active = np.ones(n, bool)
    active[120:140] = False
    age = np.full(n, 0.003)
    age[200:205] = 0.2                    # stale
    raw[300, 1] = np.nan                  # NaN sample
    raw[310, 0] = 0.0                     # rail
    dt = np.full(n, DT)
    dt[400] = 0.0                         # bad dt
    q = np.empty((n, 5))
    qd = np.zeros((n, 5))
    q[0] = (0.1, -0.3, 0.4, 1.6, 0.2)
    return t, raw, sel, active, age, dt, q, qd


def test_batch_path_is_bit_identical_to_a_loop_of_step():
    """step_batch over recorded samples (with mode switches, inactivity, stale/NaN/rail samples, bad dt
    and an invalid selector) equals a loop of step, bit for bit, on every output and the final state."""
    geo = dataclasses.replace(CFG.geometry, s4_actuated=True)
    cfg = dataclasses.replace(CFG, geometry=geo)
    t, raw, sel, active, age, dt, q, qd = _batch_scenario()
    n = t.size
    s4 = np.empty(n)
    st = SynergyState.initial()
    outs = []
    for i in range(n):     # record a closed-loop run, as the daemon would
        if i:
            cmd = np.array(outs[-1].qdot_cmd)
            q[i] = q[i - 1] + cmd[:5] * DT
            qd[i] = cmd[:5]
        s4[i] = -q[i, 3] / 2 + 0.01
        q_in = q[i].copy()
        if i == 450:
            q_in[2] = np.nan   # a NaN encoder reading
        out, st = step(cfg, st, SynergyInputs(
            dt_s=dt[i], q_measured=tuple(q_in), qdot_measured=tuple(qd[i]), s4_measured=s4[i],
            raw_channels=tuple(raw[i]), sample_age_s=age[i], selector=int(sel[i]), active=bool(active[i])))
        outs.append(out)
    q_batch = q.copy()
    q_batch[450, 2] = np.nan
    batch = {"dt_s": dt, "q_measured": q_batch, "qdot_measured": qd, "s4_measured": s4,
             "raw_channels": raw, "sample_age_s": age, "selector": sel, "active": active}
    b, final = step_batch(cfg, SynergyState.initial(), batch)
    assert np.array_equal(final.vec, st.vec, equal_nan=True)
    loop = {
        "qdot_cmd": np.array([o.qdot_cmd for o in outs]),
        "mode": np.array([int(o.mode) for o in outs]),
        "memory_phi": np.array([np.nan if o.memory["phi"] is None else o.memory["phi"] for o in outs]),
        "memory_theta": np.array([np.nan if o.memory["theta"] is None else o.memory["theta"] for o in outs]),
        "memory_alpha_s": np.array([np.nan if o.memory["alpha_s"] is None else o.memory["alpha_s"]
                                    for o in outs]),
        "memory_gamma_w": np.array([np.nan if o.memory["gamma_w"] is None else o.memory["gamma_w"]
                                    for o in outs]),
        "ref_alpha_s": np.array([np.nan if o.references["alpha_s"] is None else o.references["alpha_s"]
                                 for o in outs]),
        "ref_gamma_w": np.array([np.nan if o.references["gamma_w"] is None else o.references["gamma_w"]
                                 for o in outs]),
        "wrist_velocity": np.array([o.wrist_velocity for o in outs]),
        "scale": np.array([o.scale for o in outs]),
        "limit": np.array([o.limit for o in outs]),
        "reason": np.array([o.reason for o in outs], dtype=object),
        "u": np.array([o.u for o in outs]),
        "v_w": np.array([o.v_w for o in outs]),
        "phi": np.array([o.phi for o in outs]),
        "theta": np.array([o.theta for o in outs]),
        "signal_valid": np.array([o.signal_valid for o in outs]),
    }
    for key, want in loop.items():
        got = b[key]
        if want.dtype.kind == "f":
            assert np.array_equal(got, want, equal_nan=True), key
        else:
            assert np.array_equal(got, want), key
    # the scenario really exercised what it claims
    lim = set(b["limit"])
    assert {"inactive", "signal_invalid", "state_invalid", "stop"} <= lim
    assert len(set(b["mode"])) == 4
    assert any("selector invalid" in r for r in b["reason"])


def test_batch_rejects_malformed_arrays():
    """step_batch names the missing field or the wrong shape."""
    t, raw, sel, active, age, dt, q, qd = _batch_scenario()
    q[:] = 0.0
    batch = {"dt_s": dt, "q_measured": q, "raw_channels": raw, "sample_age_s": age, "selector": sel,
             "active": active}
    with pytest.raises(ValueError, match="raw_channels"):
        step_batch(CFG, SynergyState.initial(), {**batch, "raw_channels": raw[:, :3]})
    with pytest.raises(ValueError, match="selector"):
        step_batch(CFG, SynergyState.initial(), {k: v for k, v in batch.items() if k != "selector"})


def _numeric_fields(cls, prefix=""):
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        h = hints[f.name]
        if dataclasses.is_dataclass(h):
            yield from _numeric_fields(h, prefix + f.name + ".")
        elif h in (int, float):
            yield prefix + f.name, f


def test_every_numeric_config_field_has_unit_range_and_doc_and_a_default_inside():
    """SynergyConfig's numeric fields carry unit/min/max/doc metadata; every default lies in [min, max]."""
    fields = list(_numeric_fields(SynergyConfig))
    assert len(fields) > 30
    d = SynergyConfig.default()
    for name, f in fields:
        meta = f.metadata
        assert {"unit", "min", "max", "doc"} <= set(meta), name
        val = d
        for part in name.split("."):
            val = getattr(val, part)
        assert meta["min"] <= val <= meta["max"], name


def test_the_daemon_config_loader_builds_and_validates_synergy_config():
    """armbridge.config.build turns a TOML-like table into SynergyConfig and rejects an out-of-range value."""
    from armbridge.config import ConfigError, build
    cfg = build(SynergyConfig, {"geometry": {"a": 0.06, "s4_actuated": True, "limits": {"e": {"vel_max": 0.8}}},
                                "mapping": {"v_max": 0.1, "ch1": {"cutoff_hz": 3.0}}},
                "rig.toml", "synergy", default=SynergyConfig.default())
    assert cfg.geometry.a == 0.06 and cfg.geometry.s4_actuated and cfg.geometry.limits.e.vel_max == 0.8
    assert cfg.mapping.ch1.cutoff_hz == 3.0 and cfg.geometry.l == 0.30
    assert cfg.packed()[1] == 0.30
    with pytest.raises(ConfigError, match="l"):
        build(SynergyConfig, {"geometry": {"l": -1.0}}, "rig.toml", "synergy", default=SynergyConfig.default())
    with pytest.raises(ConfigError, match="pos_min"):
        build(SynergyConfig, {"geometry": {"limits": {"w": {"pos_min": 2.0, "pos_max": 1.0}}}}, "rig.toml",
              "synergy", default=SynergyConfig.default())
    assert ArmGeometry().a == 0.05


def test_joint_position_limit_slows_stops_and_allows_motion_away():
    """Driving S1 into its limit: gamma_s slows inside the margin and stops at the limit, never past it;
    the wrist's direction is kept while slowing (one factor); moving away is allowed at once."""
    lim = CFG.geometry.limits.s1
    q0 = np.array([1.2, 0.0, 0.0, 2.6, 0.0])     # folded arm: the straight line stays in the workspace
    # horizontal, perpendicular to the arm's plane: gamma_s increases toward its 1.6 rad limit
    cfg = dataclasses.replace(CFG, mapping=dataclasses.replace(CFG.mapping, phi_center=1.2 + math.pi / 2))
    run = simulate(cfg, q0, lambda t: (1.0, 0.0, 0.0), lambda t: 3, t_end=3.0, dt=DT)
    gs = run["q"][:, 0]
    assert gs.max() <= lim.pos_max + 1e-12
    assert gs[-1] > lim.pos_max - 0.02
    outs = run["outputs"]
    assert "joint_position" in [o.limit for o in outs]
    for o in outs:
        if o.limit == "joint_position" and np.linalg.norm(o.wrist_velocity) > 1e-4:
            want = np.array([math.cos(o.phi) * math.cos(o.theta), math.sin(o.phi) * math.cos(o.theta),
                             -math.sin(o.theta)])
            assert _angle(np.array(o.wrist_velocity), want) < 0.02   # slowed along the same direction
    away = simulate(cfg, run["q"][-1], lambda t: (1.0, -1.0, 0.0), lambda t: 3, t_end=0.5, dt=DT,
                    state=run["state"])
    assert away["q"][-1, 0] < gs[-1] - 0.01


def test_hand_on_the_shoulder_to_wrist_axis_holds_alpha_s():
    """Tangential with the wrist moving straight out along the shoulder-to-wrist axis: alpha_s held,
    reported as alpha_undefined, gamma_w points the hand along the axis."""
    q0 = np.array([0.0, 0.0, 0.7, 2.0, -0.5])    # the hand starts off the axis
    run = simulate(CFG, q0, lambda t: (0.3, 0.0, 0.0), lambda t: 1, t_end=1.0, dt=DT)
    outs = run["outputs"]
    assert all(o.references["alpha_s"] == pytest.approx(0.7, abs=1e-9) for o in outs)
    assert outs[-1].limit == "alpha_undefined" and "alpha_s held" in outs[-1].reason
    # gamma_w converges toward -gamma_e/2 (hand along x1)
    q = run["q"][-1]
    assert abs(q[4] + q[3] / 2) < abs(q0[4] + q0[3] / 2)


def test_direction_outside_the_wrist_range_is_clamped_and_reported():
    """A hand direction no admissible (alpha_s, gamma_w) reaches: the gamma_w reference is clamped into
    its limits, the step reports wrist_range, and the wrist still moves."""
    # mostly backward: x1 = cos(phi) = -0.9, so |gamma_w| = acos(-0.9) ± 0.6 > 1.6 on both branches
    cfg = dataclasses.replace(CFG, mapping=dataclasses.replace(CFG.mapping, phi_center=math.pi - 0.451))
    q0 = np.array([0.0, 0.0, 0.0, 1.2, 0.0])
    run = simulate(cfg, q0, lambda t: (0.2, 0.0, 0.0), lambda t: 1, t_end=0.5, dt=DT)
    last = run["outputs"][-1]
    wl = CFG.geometry.limits.w
    assert last.limit == "wrist_range" and "clamped" in last.reason
    assert wl.pos_min <= last.references["gamma_w"] <= wl.pos_max
    assert np.linalg.norm(last.wrist_velocity) > 0.01


def test_input_containers_do_not_change_the_result():
    """Tuples (the fast path), lists and numpy arrays of the same inputs give bit-identical outputs;
    state and packed config are read-only."""
    from armbridge.synergy import pack_inputs
    base = dict(dt_s=DT, s4_measured=-0.8, sample_age_s=0.001, active=True)
    a = SynergyInputs(q_measured=(0.1, -0.2, 0.3, 1.6, 0.2), qdot_measured=(0.0,) * 5,
                      raw_channels=(41000.0, 36000, 30000, 32768), selector=MovementType.TRANSLATORY, **base)
    b = SynergyInputs(q_measured=np.array(a.q_measured), qdot_measured=[0.0] * 5,
                      raw_channels=np.array(a.raw_channels, dtype=np.uint16), selector=np.int64(2), **base)
    assert np.array_equal(pack_inputs(a), pack_inputs(b))
    oa, sa = step(CFG, SynergyState.initial(), a)
    ob, sb = step(CFG, SynergyState.initial(), b)
    assert oa == ob and np.array_equal(sa.vec, sb.vec, equal_nan=True)
    with pytest.raises(ValueError):
        sa.vec[0] = 1.0
    with pytest.raises(ValueError):
        CFG.packed()[0] = 1.0
