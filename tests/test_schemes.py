"""The control schemes (armbridge.synergy.schemes) alone, and switched in a running daemon only while DISARMED
(the real daemon in-process against tests/fake_rig.py on a real PTY)."""

from __future__ import annotations

import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from armbridge.config import ConfigError, from_mapping
from armbridge.drivers import armlink as al
from armbridge.synergy import (MovementType, SchemeState, SynergyConfig, SynergyInputs, SynergyState, step,
                               step_scheme)
from armbridge.synergy.schemes import GROUP_NAMES, SEQUENTIAL_GROUPS, joint_rates

Q = (0.1, 0.3, 0.2, 1.5, 0.1)
DT = 0.01


def _raw(u1=0.0, u2=0.0, u3=0.0):
    return tuple(float(round(32768 + u * 16384)) for u in (u1, u2, u3, 0.0))


def _inputs(u=(0.0, 0.0, 0.0), selector=1, q=Q, active=True, dt=DT):
    return SynergyInputs(dt_s=dt, q_measured=q, raw_channels=_raw(*u), sample_age_s=0.001, selector=selector,
                         active=active)


def _cfg(scheme, **seq):
    c = SynergyConfig.default()
    return replace(c, scheme=scheme, sequential=replace(c.sequential, **seq))


def _run(cfg, inputs_seq):
    syn, sch = SynergyState.initial(), SchemeState.initial()
    outs = []
    for inp in inputs_seq:
        out, syn, sch = step_scheme(cfg, syn, sch, inp)
        outs.append(out)
    return outs


def test_synergy_is_the_synergy_level_unchanged():
    seq = [_inputs((0.6, 0.2, -0.1), selector=s) for s in [1] * 30 + [2] * 30 + [3] * 30]
    got = _run(_cfg("synergy"), seq)
    st = SynergyState.initial()
    for inp, o in zip(seq, got):
        want, st = step(SynergyConfig.default(), st, inp)
        assert o == want


def test_c0_reads_every_moving_selector_as_the_hand_fixed_to_the_arm():
    cfg = _cfg("c0")
    for sel in (MovementType.TANGENTIAL, MovementType.TRANSLATORY):
        seq = [_inputs((0.6, 0.3, -0.2), selector=int(sel))] * 60
        outs = _run(cfg, seq)
        fixed = _run(SynergyConfig.default(), [_inputs((0.6, 0.3, -0.2), selector=int(MovementType.FIXED_HAND))] * 60)
        assert outs == fixed
        assert all(o.mode == MovementType.FIXED_HAND for o in outs)
        assert max(abs(o.qdot_cmd[0]) for o in outs) > 0.02          # the wrist moves ...
        assert max(abs(o.qdot_cmd[2]) + abs(o.qdot_cmd[4]) for o in outs) < 1e-9   # ... the hand does not turn
    stop = _run(cfg, [_inputs((0.6, 0.3, -0.2), selector=0)] * 10)
    assert all(o.mode == MovementType.STOP and max(map(abs, o.qdot_cmd)) == 0.0 for o in stop)


def test_sequential_drives_the_selected_group_only_after_the_dwell():
    cfg = _cfg("sequential", switch_dwell_s=0.3)
    rates = joint_rates(cfg)
    for sel, joints in enumerate(SEQUENTIAL_GROUPS, start=1):
        outs = _run(cfg, [_inputs((0.0, 0.5, -0.4), selector=sel)] * 150)
        # the dwell: nothing moves for the first 0.3 s
        assert all(max(map(abs, o.qdot_cmd)) == 0.0 for o in outs[:30]), sel
        assert GROUP_NAMES[sel - 1] in outs[10].reason and "dwell" in outs[10].reason
        last = outs[-1].qdot_cmd
        u_eff = [o for o in outs[-1].u[1:3]]
        for k, slot in enumerate(joints):
            assert last[slot] == pytest.approx(rates[slot] * u_eff[k], rel=1e-9), (sel, slot)
        others = [j for j in range(6) if j not in joints]
        assert all(last[j] == 0.0 for j in others), (sel, last)
        # acceleration-limited: no step larger than acc_max * dt
        lims = cfg.geometry.limits.by_slot()
        cmds = np.array([o.qdot_cmd for o in outs])
        assert np.all(np.abs(np.diff(cmds, axis=0)) <= np.array([l.acc_max * DT for l in lims]) + 1e-12)


def test_sequential_switching_groups_costs_a_dwell_each_time():
    cfg = _cfg("sequential", switch_dwell_s=0.5)
    seq = [_inputs((0.0, 0.6, 0.0), selector=1)] * 100 + [_inputs((0.0, 0.6, 0.0), selector=2)] * 100
    outs = _run(cfg, seq)
    assert outs[99].qdot_cmd[0] > 0.1
    # after the switch the shoulder decelerates and the elbow waits out the dwell
    assert all(o.qdot_cmd[3] == 0.0 for o in outs[100:150])
    assert outs[199].qdot_cmd[3] > 0.1 and outs[199].qdot_cmd[0] == 0.0


def test_sequential_stops_at_a_joint_limit_and_never_past_it():
    cfg = _cfg("sequential", switch_dwell_s=0.0, joint_speed_fraction=1.0)
    hi = cfg.geometry.limits.s1.pos_max
    q = list(Q)
    syn, sch = SynergyState.initial(), SchemeState.initial()
    for _ in range(800):
        out, syn, sch = step_scheme(cfg, syn, sch, _inputs((0.0, 0.9, 0.0), selector=1, q=tuple(q)))
        q[0] += out.qdot_cmd[0] * DT
        assert q[0] <= hi + 1e-9
    assert q[0] == pytest.approx(hi, abs=0.02) and abs(out.qdot_cmd[0]) < 1e-3
    assert out.limit == "joint_position"


@pytest.mark.parametrize("why", ["inactive", "stale", "nan"])
def test_sequential_is_zero_whenever_the_synergy_level_would_be(why):
    cfg = _cfg("sequential", switch_dwell_s=0.0)
    warm = [_inputs((0.0, 0.8, 0.5), selector=1)] * 50
    bad = {"inactive": _inputs((0.0, 0.8, 0.5), active=False),
           "stale": replace(_inputs((0.0, 0.8, 0.5)), sample_age_s=5.0),
           "nan": replace(_inputs((0.0, 0.8, 0.5)), q_measured=(float("nan"),) + Q[1:])}[why]
    outs = _run(cfg, warm + [bad])
    assert max(map(abs, outs[-2].qdot_cmd)) > 0.05
    assert outs[-1].qdot_cmd == (0.0,) * 6


def test_the_scheme_is_typed_configuration():
    assert from_mapping({"synergy": {"scheme": "c0"}}).synergy.scheme == "c0"
    with pytest.raises(ConfigError, match=r"\[synergy\] scheme: must be one of"):
        from_mapping({"synergy": {"scheme": "joint-by-joint"}}, source="rig.toml")
    with pytest.raises(ConfigError, match=r"switch_dwell_s: must be <= 5"):
        from_mapping({"synergy": {"sequential": {"switch_dwell_s": 9.0}}})


# ---- in a running daemon ------------------------------------------------------------------------------
def test_a_running_daemon_changes_scheme_only_while_disarmed(tmp_path):
    from tests.fake_rig import FakeRig
    from tests.test_daemon_safety import Session, _config, _wait

    with FakeRig() as rig:
        rig.buttons = lambda t: al.ARM_BUTTONS_ARM if 0.8 <= t < 0.9 else (
            al.ARM_BUTTONS_STOP if 2.5 <= t < 2.6 else 0)
        rig.selector = lambda t: al.ARM_SELECTOR_TANGENTIAL
        rig.signals = lambda t: (0.6, 0.3, -0.2) if 1.2 <= t < 2.3 else (0.0, 0.0, 0.0)
        with Session(rig, tmp_path, config=_config()) as sess:
            d = sess.daemon
            d.request_scheme("sequential")                       # DISARMED: applied at the next tick
            assert _wait(lambda: d.syn_config.scheme == "sequential", 10)
            with pytest.raises(ValueError, match="unknown scheme"):
                d.request_scheme("joint")
            assert _wait(lambda: d.supervisor.state.value == "ACTIVE", 10)
            d.request_scheme("synergy")                          # ACTIVE: refused
            assert _wait(lambda: len(d.scheme_changes) == 2, 10)
            assert d.scheme_changes[1][:2] == ("synergy", False) and "ACTIVE" in d.scheme_changes[1][2]
            assert d.syn_config.scheme == "sequential"
            assert _wait(lambda: rig.now() > 2.8 and d.supervisor.state.value == "DISARMED", 10)
            d.request_scheme("c0")                               # DISARMED again: applied
            assert _wait(lambda: d.syn_config.scheme == "c0", 10)
    assert [c[:2] for c in d.scheme_changes] == [("sequential", True), ("synergy", False), ("c0", True)]
