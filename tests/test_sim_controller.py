"""The simulated motor controller seen from the host side over a real PTY (lockstep): commands and
acks, set-point validation, watchdog, hard stops, saturation without windup."""

from __future__ import annotations

import math

import pytest

from armbridge.drivers import armlink as al
from armbridge.firmware_sim import SimConfig
from armbridge.firmware_sim.testhost import connected

K = 4096 * 100 / (2 * math.pi)  # counts per rad (default calibration)
E, W, S1 = 3, 4, 0


def _ack(host, command):
    return host.wait_for("COMMAND_ACK", 5.0, pred=lambda m: m.command == command)


def _enable(host):
    host.enable(True)
    ack = _ack(host, al.MAV_CMD_COMPONENT_ARM_DISARM)
    assert ack is not None and ack.result == al.MAV_RESULT_ACCEPTED


def _heartbeat(host, **kw):
    return host.wait_for("HEARTBEAT", 5.0, pred=lambda m: m.get_srcComponent() == 1, **kw)


def test_enable_disable_estop_acks_and_heartbeat_status():
    """ARM_DISARM 1/0 and ARM_ESTOP are each acked; the heartbeat and status follow the state; after
    e-stop, enable is DENIED until a disable clears the latch; e-stop and disable stop the arm."""
    with connected(SimConfig(lockstep=True, lockstep_timeout_s=0.02)) as (sim, host):
        hb = _heartbeat(host)
        assert hb.system_status == al.MAV_STATE_STANDBY and not hb.base_mode & al.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.custom_mode == al.ARM_CONTROLLER_STATE_DISABLED and hb.autopilot == al.MAV_AUTOPILOT_GENERIC
        _enable(host)
        states = host.run(60, answer=lambda s: [0, 0, 0, 0.3, 0, 0])
        assert states[-1].flags[E] & al.ARM_JOINT_FLAGS_ENABLED
        assert abs(states[-1].velocity[E] / K - 0.3) < 0.05
        # heartbeat while enabled: armed + ACTIVE
        hb = None
        for _ in range(1000):
            keep = []
            host.run(1, answer=lambda s: [0, 0, 0, 0.3, 0, 0], on_msg=keep.append)
            hb = next((m for m in keep if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1), None)
            if hb:
                break
        assert hb.base_mode & al.MAV_MODE_FLAG_SAFETY_ARMED and hb.system_status == al.MAV_STATE_ACTIVE
        host.estop()
        msgs = []
        host.run(30, answer=lambda s: [0, 0, 0, 0.3, 0, 0], on_msg=msgs.append)
        acks = [m for m in msgs if m.get_type() == "COMMAND_ACK"]
        assert acks and acks[0].command == al.MAV_CMD_ARM_ESTOP and acks[0].result == al.MAV_RESULT_ACCEPTED
        st = [m for m in msgs if m.get_type() == "ARM_CONTROLLER_STATUS"][-1]
        assert st.state == al.ARM_CONTROLLER_STATE_ESTOP and st.fault_flags & al.ARM_FAULT_ESTOP
        s = host.run(5, answer=lambda s: [0, 0, 0, 0.3, 0, 0])
        assert all(x.velocity[E] == 0.0 and not x.flags[E] & al.ARM_JOINT_FLAGS_ENABLED for x in s)
        host.enable(True)
        msgs = []
        host.run(10, on_msg=msgs.append)
        assert [m.result for m in msgs if m.get_type() == "COMMAND_ACK"] == [al.MAV_RESULT_DENIED]
        host.enable(False)
        msgs = []
        host.run(10, on_msg=msgs.append)
        assert [m.result for m in msgs if m.get_type() == "COMMAND_ACK"] == [al.MAV_RESULT_ACCEPTED]
        assert sim.controller.state == al.ARM_CONTROLLER_STATE_DISABLED and sim.controller.fault_flags == 0
        host.enable(True)
        msgs = []
        host.run(10, on_msg=msgs.append)
        assert [m.result for m in msgs if m.get_type() == "COMMAND_ACK"] == [al.MAV_RESULT_ACCEPTED]
        host.command(12345)
        msgs = []
        host.run(5, on_msg=msgs.append)
        assert [m.result for m in msgs if m.get_type() == "COMMAND_ACK"] == [al.MAV_RESULT_UNSUPPORTED]


def test_disabled_does_not_move():
    """Disabled (the boot state): set-points are not executed, every joint holds (brake)."""
    with connected(SimConfig(lockstep=True)) as (sim, host):
        s = host.run(100, answer=lambda s: [0.5, 0.5, 0.5, 0.5, 0.5, 0])
        assert len(s) == 100
        assert s[-1].position == s[0].position and all(v == 0.0 for v in s[-1].velocity)
        assert all(f & al.ARM_JOINT_FLAGS_ENABLED == 0 for f in s[-1].flags)


def test_rejected_setpoints_counted_and_not_applied():
    """NaN, infinite and over-VMAX set-points are rejected, counted in ARM_CONTROLLER_STATUS and flagged;
    the previous valid set-point stays in force; a valid one clears the flag."""
    with connected(SimConfig(lockstep=True)) as (sim, host):
        _enable(host)
        host.run(50, answer=lambda s: [0, 0, 0, 0.2, 0, 0])
        bad = iter([[math.nan, 0, 0, 0, 0, 0], [0, 0, 0, math.inf, 0, 0], [0, 0, 0, 0, 5.0, 0]])
        msgs = []
        states = host.run(3, answer=lambda s: next(bad), on_msg=msgs.append)
        st = host.wait_for("ARM_CONTROLLER_STATUS", 3.0, pred=lambda m: m.rejected_setpoints >= 3)
        assert st is not None and st.rejected_setpoints == 3
        assert st.fault_flags & al.ARM_FAULT_SETPOINT_REJECTED
        assert sim.controller.rejected_setpoints == 3
        # the last applied set-point is still the valid one (seq 49): the bad ones did not land
        s = host.run(2, answer=lambda s: [0, 0, 0, 0.2, 0, 0])
        assert s[0].setpoint_seq == 49
        assert abs(s[0].velocity[E] / K - 0.2) < 0.02
        s = host.run(5, answer=lambda s: [0, 0, 0, 0.2, 0, 0])
        assert not sim.controller.fault_flags & al.ARM_FAULT_SETPOINT_REJECTED


@pytest.mark.parametrize("mode", ["dead_host", "only_bad_setpoints"])
def test_watchdog_stops_motion_within_timeout_plus_period(mode):
    """No valid set-point for WD_TIMEOUT_MS: within timeout + one period the state frames carry
    ARM_JOINT_FLAGS_WATCHDOG and the references ramp to zero at AMAX (50 rad/s^2), so motion stops by
    timeout + one period + v/AMAX + 30 ms (three time constants of the 100 rad/s velocity loop); the
    next valid set-point clears it."""
    v0 = 0.3
    with connected(SimConfig(lockstep=True, lockstep_timeout_s=2.0)) as (sim, host):
        _enable(host)
        host.run(100, answer=lambda s: [0, 0, 0, v0, 0, 0])
        last_seq = host.setpoint_seq - 1
        sim.config.lockstep_timeout_s = 0.005  # from now on a silent host does not hold time up
        answer = (lambda s: None) if mode == "dead_host" else (lambda s: [0, 0, 0, math.nan, 0, 0])
        after = host.run(80, answer=answer, timeout=20.0)
        assert len(after) == 80
        period = 2000
        # The last valid set-point was applied one period before the first frame that echoes it.
        t_last = next(x.time_usec for x in after if x.setpoint_seq == last_seq) - period
        assert all(x.setpoint_seq == last_seq for x in after if x.time_usec > t_last + period)
        flagged = [x for x in after if x.flags[E] & al.ARM_JOINT_FLAGS_WATCHDOG]
        assert flagged, "watchdog never tripped"
        assert flagged[0].time_usec <= t_last + 50_000 + period
        unflagged_before = [x for x in after if x.time_usec < flagged[0].time_usec]
        assert all(abs(x.velocity[E] / K - v0) < 0.02 for x in unflagged_before[1:]), "stopped too early"
        t_stop = t_last + 50_000 + period + int(v0 / 50.0 * 1e6) + 30_000
        late = [x for x in after if x.time_usec >= t_stop]
        assert late and all(abs(x.velocity[E]) / K < 0.01 for x in late)
        st = sim.controller
        assert st.watchdog_trips == 1 and st.fault_flags & al.ARM_FAULT_WATCHDOG
        s2 = host.run(20, answer=lambda s: [0, 0, 0, v0, 0, 0])
        assert not s2[-1].flags[E] & al.ARM_JOINT_FLAGS_WATCHDOG
        assert not sim.controller.fault_flags & al.ARM_FAULT_WATCHDOG


def test_hard_stop_holds_and_releases():
    """Driven at +2 rad/s into PMAX_W (set to 1.2 rad), W stops exactly at the stop (counts of 1.2 rad),
    velocity 0, LIMIT_HIGH set, and stays; commanded back it leaves the stop within 30 ms (no wound-up
    integrator)."""
    with connected(SimConfig(lockstep=True, params={"PMAX_W": 1.2})) as (sim, host):
        _enable(host)
        s = host.run(600, answer=lambda s: [0, 0, 0, 0, 2.0, 0])
        at = [x for x in s if x.flags[W] & al.ARM_JOINT_FLAGS_LIMIT_HIGH]
        assert len(at) > 200
        assert all(x.position[W] == round(1.2 * K) and x.velocity[W] == 0.0 for x in at[1:])
        back = host.run(15, answer=lambda s: [0, 0, 0, 0, -1.0, 0])
        assert back[-1].position[W] < round(1.2 * K) - 0.005 * K
        assert not back[-1].flags[W] & al.ARM_JOINT_FLAGS_LIMIT_HIGH


def test_saturated_step_no_windup_from_host_side():
    """With TMAX_S1 = 5 N*m a 1 rad/s step on S1 saturates (TORQUE_SATURATED flag seen), then the
    measured velocity overshoots by less than 3 % (+ one count/period of quantization) and settles."""
    with connected(SimConfig(lockstep=True, params={"TMAX_S1": 5.0})) as (sim, host):
        _enable(host)
        s = host.run(600, answer=lambda s: [1.0, 0, 0, 0, 0, 0])  # 1.2 s: stays clear of PMAX_S1
        sat = [i for i, x in enumerate(s) if x.flags[S1] & al.ARM_JOINT_FLAGS_TORQUE_SATURATED]
        assert sat and sat[-1] > 50
        v = [x.velocity[S1] / K for x in s]
        assert max(v[sat[-1]:]) < 1.03 + 1 / (K * 0.002)
        assert all(abs(x - 1.0) < 0.03 for x in v[-100:])


def test_s4_coupled_and_actuated():
    """Coupled (default): slot 5 reports -gamma_e/2 and ignores its set-point; with s4_actuated it is a
    regulated joint that follows its own set-point."""
    with connected(SimConfig(lockstep=True)) as (sim, host):
        _enable(host)
        s = host.run(100, answer=lambda s: [0, 0, 0, 0.3, 0, 0.5])
        assert all(abs(x.position[5] + x.position[E] / 2) <= 1 for x in s)
        assert s[-1].position[E] > s[0].position[E]
        assert not s[-1].flags[5] & al.ARM_JOINT_FLAGS_ENABLED
    with connected(SimConfig(lockstep=True, s4_actuated=True)) as (sim, host):
        _enable(host)
        s = host.run(100, answer=lambda s: [0, 0, 0, 0, 0, -0.5])
        assert s[-1].flags[5] & al.ARM_JOINT_FLAGS_ENABLED
        assert abs(s[-1].velocity[5] / K + 0.5) < 0.03 and s[-1].position[E] == s[0].position[E]


def test_stop_is_prompt_in_lockstep():
    """stop() returns promptly even with a long lockstep timeout and a silent host."""
    import time

    with connected(SimConfig(lockstep=True, lockstep_timeout_s=5.0)) as (sim, host):
        host.run(3)
        t0 = time.monotonic()
        sim.stop()
        assert time.monotonic() - t0 < 1.0
        assert sim._thread is None
