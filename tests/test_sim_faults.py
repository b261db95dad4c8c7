"""Fault injection, each switch observed from the host side (parameters and SimConfig fields)."""

from __future__ import annotations

import math
import os
import time

from armbridge.drivers import armlink as al
from armbridge.firmware_sim import SimConfig
from armbridge.firmware_sim.faults import JUMP_COUNTS
from armbridge.firmware_sim.testhost import HostGone, ScriptedHost, connected

K = 4096 * 100 / (2 * math.pi)
E, W = 3, 4
MOVE_E = [0, 0, 0, 0.3, 0, 0]


def _enable(host):
    host.enable(True)
    ack = host.wait_for("COMMAND_ACK", 5.0)
    assert ack is not None and ack.result == al.MAV_RESULT_ACCEPTED


def test_drop_rate():
    """FLT_DROP = 0.2: about a fifth of the state frames never arrive (gaps in seq), the rest are intact;
    the simulator counts exactly the frames it dropped."""
    cfg = SimConfig(lockstep=True, lockstep_timeout_s=0.003, drop_rate=0.2, seed=3)
    with connected(cfg) as (sim, host):
        s = host.run(800, timeout=30.0)
        span = s[-1].seq - s[0].seq + 1
        missing = span - len(s)
        assert 0.13 < missing / span < 0.27
        assert host.bad_frames == 0
        assert sim.fault_counts["dropped_frames"] >= missing


def test_corruption_rate():
    """FLT_CORRUPT = 0.1: the host's parser rejects corrupted frames (bad CRC), state frames go missing,
    and what does decode is intact (monotonic seq, plausible values)."""
    cfg = SimConfig(lockstep=True, lockstep_timeout_s=0.003, corrupt_rate=0.1, seed=4)
    with connected(cfg) as (sim, host):
        s = host.run(600, timeout=30.0)
        assert host.bad_frames > 20
        assert sim.fault_counts["corrupted_frames"] > 60
        assert all(b.seq > a.seq for a, b in zip(s, s[1:]))
        assert s[-1].seq - s[0].seq + 1 > len(s)


def test_added_latency_realtime():
    """FLT_LATENCY_MS = 100 set over PARAM_SET: frames arrive ~100 ms later relative to their device time."""
    with connected(SimConfig(lockstep=False)) as (sim, host):
        t_host0 = time.monotonic()

        def offsets(n):
            out = []
            for m in host.run(n, timeout=10.0):
                out.append((time.monotonic() - t_host0) - m.time_usec / 1e6)
            return out

        # the smallest arrival-minus-device time of a window: the path's own latency; a host that falls
        # behind (a loaded machine) only adds to some samples, and a median then measures the host
        before = min(offsets(200)[50:])
        host.param_set("FLT_LATENCY_MS", 100.0)
        offsets(150)  # the delay line fills
        after = min(offsets(200)[50:])
        assert 0.07 < after - before < 0.2, (before, after)
        assert sim.fault_counts["delayed_frames"] > 100


def test_disconnect_and_reconnect_behind_the_same_symlink(tmp_path):
    """FLT_DISC_T/FLT_DISC_D: the PTY goes away (the host's fd fails, the symlink disappears) and comes back
    as a new PTY behind the same symlink; after the host reopens it and speaks, streaming resumes."""
    link = str(tmp_path / "arm0")
    cfg = SimConfig(lockstep=False, link_path=link, disconnect_at_s=0.6, disconnect_for_s=0.5)
    with connected(cfg) as (sim, host):
        first_target = os.readlink(link)
        gone = False
        t0 = time.monotonic()
        while time.monotonic() - t0 < 5.0:
            try:
                host.run(10, timeout=0.5)
            except HostGone:
                gone = True
                break
        assert gone, "the host never saw the link drop"
        assert not os.path.lexists(link), "the symlink must be gone while the link is down"
        assert first_target.startswith("/dev/pts/")
        host.close()
        t0 = time.monotonic()
        while not os.path.lexists(link) and time.monotonic() - t0 < 5.0:
            time.sleep(0.02)
        assert os.path.islink(link)
        with ScriptedHost(link) as h2:
            h2.heartbeat()
            s = h2.run(20, timeout=5.0)
            assert len(s) == 20 and s[0].time_usec > 1.0e6
        assert sim.fault_counts["disconnects"] == 1


def test_encoder_stuck():
    """FLT_ENC_STUCK = 3: E's reported counts freeze (velocity 0) while the joint really moves."""
    with connected(SimConfig(lockstep=True)) as (sim, host):
        _enable(host)
        host.run(50, answer=lambda s: MOVE_E)
        q_before = sim.controller.plant.q[E]
        host.param_set("FLT_ENC_STUCK", 3)
        s = host.run(100, answer=lambda s: MOVE_E)[5:]
        assert len({x.position[E] for x in s}) == 1 and all(x.velocity[E] == 0.0 for x in s)
        assert sim.controller.plant.q[E] - q_before > 0.05
        assert sim.fault_counts["enc_stuck_frames"] >= 95
        host.param_set("FLT_ENC_STUCK", -1)
        s = host.run(20, answer=lambda s: MOVE_E)[5:]
        assert len({x.position[E] for x in s}) > 10


def test_encoder_jump():
    """FLT_ENC_JUMP = 4: W's counts jump by JUMP_COUNTS back and forth; those frames carry
    ARM_JOINT_FLAGS_ENCODER_FAULT and the controller reports ARM_FAULT_ENCODER."""
    with connected(SimConfig(lockstep=True)) as (sim, host):
        _enable(host)
        host.param_set("FLT_ENC_JUMP", 4)
        msgs = []
        s = host.run(120, answer=lambda s: [0] * 6, on_msg=msgs.append)
        jumps = [(a, b) for a, b in zip(s, s[1:]) if abs(b.position[W] - a.position[W]) >= JUMP_COUNTS - 10]
        assert len(jumps) >= 3
        assert all(b.flags[W] & al.ARM_JOINT_FLAGS_ENCODER_FAULT for _, b in jumps)
        assert any(m.fault_flags & al.ARM_FAULT_ENCODER for m in msgs if m.get_type() == "ARM_CONTROLLER_STATUS")
        assert sim.fault_counts["enc_jump_events"] >= 4


def test_stalled_joint():
    """FLT_STALL = 3: E commanded at 0.3 rad/s does not move; after 0.2 s the frames carry STALLED and the
    status ARM_FAULT_STALL."""
    with connected(SimConfig(lockstep=True, stall_joint=3)) as (sim, host):
        _enable(host)
        s = host.run(200, answer=lambda s: MOVE_E)
        assert len({x.position[E] for x in s}) == 1
        assert s[-1].flags[E] & al.ARM_JOINT_FLAGS_STALLED and not s[10].flags[E] & al.ARM_JOINT_FLAGS_STALLED
        assert sim.controller.fault_flags & al.ARM_FAULT_STALL


def test_firmware_fault():
    """FLT_FW = 1: controller state FAULT with ARM_FAULT_FIRMWARE, torque off (no motion, ENABLED cleared),
    heartbeat CRITICAL; enable is denied until the fault is gone and a disable cleared the latch."""
    with connected(SimConfig(lockstep=True)) as (sim, host):
        _enable(host)
        host.run(30, answer=lambda s: MOVE_E)
        host.param_set("FLT_FW", 1)
        msgs = []
        s = host.run(600, answer=lambda s: MOVE_E, on_msg=msgs.append)
        st = [m for m in msgs if m.get_type() == "ARM_CONTROLLER_STATUS"][-1]
        assert st.state == al.ARM_CONTROLLER_STATE_FAULT and st.fault_flags & al.ARM_FAULT_FIRMWARE
        assert all(x.velocity[E] == 0.0 and not x.flags[E] & al.ARM_JOINT_FLAGS_ENABLED for x in s[5:])
        hbs = [m for m in msgs if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1]
        assert hbs and hbs[-1].system_status == al.MAV_STATE_CRITICAL
        assert hbs[-1].custom_mode == al.ARM_CONTROLLER_STATE_FAULT
        host.enable(True)
        msgs = []
        host.run(5, on_msg=msgs.append)
        assert [m.result for m in msgs if m.get_type() == "COMMAND_ACK"] == [al.MAV_RESULT_DENIED]
        assert sim.fault_counts["firmware_faults"] == 1


def test_garbage_burst():
    """FLT_GARBAGE = 500 (PARAM_SET) and garbage_bytes@t (SimConfig): that many junk bytes reach the host
    (its parser discards them as bad data) and the stream carries on intact afterwards."""
    cfg = SimConfig(lockstep=True, garbage_bytes=300, garbage_at_s=0.1)
    with connected(cfg) as (sim, host):
        host.run(100)
        assert sim.fault_counts["garbage_bytes"] == 300
        host.param_set("FLT_GARBAGE", 500)
        s = host.run(100)
        assert len(s) == 100 and all(b.seq == a.seq + 1 for a, b in zip(s, s[1:]))
        assert sim.fault_counts["garbage_bytes"] == 800 and sim.fault_counts["garbage_bursts"] == 2
        assert host.bad_bytes >= 700
        assert sim.params["FLT_GARBAGE"] == 0.0
