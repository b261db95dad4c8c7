"""The daemon's safety rules, judged from the wire and the recording against a scripted rig (tests/fake_rig.py
on a real PTY, pymavlink's generated code on the device side) with the real daemon in-process.

Each test reproduces a defect of issue 11 found on commit 8161f93 and fails there: stop must win over
arm, an arm request is judged on its own sample, freshness by content, deadlines on the monotonic clock,
plausible measured velocities and directions, a confirmed drive disable, a loop a flood cannot stall.
"""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from armbridge.config import from_mapping
from armbridge.daemon import Daemon
from armbridge.drivers import armlink as al
from tests.adversarial.session import udp_flood
from tests.fake_rig import FakeRig

pytestmark = pytest.mark.timeout(120)

ARM_AT = 0.8          # s of rig time: the ARM button is pressed (inputs at neutral before)
MOVE_AT = 1.3         # s: u1 rises: the patient asks for motion

BASE = {
    "daemon": {"stale_state_s": 0.2, "stale_transducer_s": 0.2, "heartbeat_timeout_s": 3.0,
               "arm_neutral_hold_s": 0.3, "enable_timeout_s": 1.0},
    "synergy": {"mapping": {"max_age_s": 0.2}},
}


def _config(**daemon):
    data = {"daemon": dict(BASE["daemon"], **daemon), "synergy": BASE["synergy"]}
    return from_mapping(data, source="<test>")


def _press(at: float, bits: int, width: float = 0.1):
    return lambda t: bits if at <= t < at + width else 0


def _move_after(at: float, u1: float = 0.7):
    return lambda t: (u1, 0.3, -0.2) if t >= at else (0.0, 0.0, 0.0)


class Session:
    """The daemon in a thread against a FakeRig, recording to `out`."""

    def __init__(self, rig: FakeRig, out: Path, config=None, operator_url: str = "", clock=None,
                 wait_disarmed: bool = True):
        self.wait_disarmed = wait_disarmed
        kw = {} if clock is None else {"clock": clock}
        self.daemon = Daemon(config or _config(), [rig.path], operator_url=operator_url, out_dir=out,
                             prefix="safety", **kw)
        self.rig = rig
        self.summary = None
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        self.summary = self.daemon.run()

    def __enter__(self):
        self._thread.start()
        # the script starts once the daemon is DISARMED (start-up, peers heard, drive confirmed disabled)
        if not self.wait_disarmed:
            self.rig.start_script()
            return self
        if not _wait(lambda: self.daemon.supervisor.state.value == "DISARMED", 40):  # first run compiles
            self.stop()
            raise AssertionError(f"the daemon never reached DISARMED: {self.daemon.supervisor.reason}")
        self.rig.start_script()
        return self

    def __exit__(self, *exc):
        self.stop()

    def stop(self) -> float:
        t = time.monotonic()
        self.daemon.stop()
        self._thread.join(timeout=30)
        assert not self._thread.is_alive(), "the daemon did not stop"
        return time.monotonic() - t

    def states(self) -> list[dict]:
        import json
        out = []
        for path in self.summary.recording:
            with open(path, "rb") as f:
                for _, ch, msg in make_reader(f).iter_messages(topics=["/bridge/state"]):
                    out.append(dict(json.loads(msg.data), t_ns=msg.log_time))
        return out


def _wait(cond, timeout: float, step: float = 0.01) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(step)
    return cond()


def _active(sess) -> bool:
    return sess.daemon.supervisor.state.value == "ACTIVE"


def test_arm_and_stop_pressed_in_the_same_sample_never_arms(tmp_path):
    """ARM and STOP set in one transducer sample (inputs at neutral): stop wins; the arm stays still."""
    with FakeRig() as rig:
        rig.buttons = _press(ARM_AT, al.ARM_BUTTONS_ARM | al.ARM_BUTTONS_STOP)
        rig.signals = _move_after(MOVE_AT)
        with Session(rig, tmp_path) as sess:
            assert _wait(lambda: rig.now() > MOVE_AT + 0.7, 10)
            assert not rig.nonzero_setpoints(), "the arm moved although STOP was pressed with ARM"
    states = sess.states()
    assert not any(s["state"] == "ACTIVE" for s in states), states
    assert any(s["event"] == "arm_refused" and "stop" in s["reason"] for s in states), states


def test_an_arm_press_in_the_sample_where_u1_jumps_is_refused(tmp_path):
    """The neutral check is made on the very sample carrying the press, not on the filtered past: a
    press in the sample where u1 jumps to full scale must not arm."""
    with FakeRig() as rig:
        rig.buttons = _press(ARM_AT, al.ARM_BUTTONS_ARM, width=0.01)
        rig.signals = _move_after(ARM_AT, u1=1.0)
        with Session(rig, tmp_path) as sess:
            assert _wait(lambda: rig.now() > ARM_AT + 1.0, 10)
            assert not rig.nonzero_setpoints(), "armed on the sample in which u1 jumped"
    states = sess.states()
    assert not any(s["state"] == "ACTIVE" for s in states), states
    assert any(s["event"] == "arm_refused" and "neutral" in s["reason"] for s in states), states


def test_a_held_stop_button_refuses_an_arm_press(tmp_path):
    """STOP held (level, not only its edge) while ARM is pressed: refused."""
    with FakeRig() as rig:
        rig.buttons = lambda t: al.ARM_BUTTONS_STOP | (al.ARM_BUTTONS_ARM if ARM_AT <= t < ARM_AT + 0.1 else 0)
        rig.signals = _move_after(MOVE_AT)
        with Session(rig, tmp_path) as sess:
            assert _wait(lambda: rig.now() > MOVE_AT + 0.5, 10)
            assert not rig.nonzero_setpoints()
            assert not _active(sess)


def _armed_and_moving(rig, sess, after: float = MOVE_AT + 0.4) -> float:
    assert _wait(lambda: rig.now() > after, 10)
    assert _active(sess), sess.daemon.supervisor.reason
    assert rig.nonzero_setpoints(MOVE_AT), "the arm should be moving by now"
    return rig.now()


@pytest.mark.parametrize("stream", ["transducer", "joint_state"])
def test_a_frozen_stream_resent_byte_for_byte_faults_and_never_resumes(tmp_path, stream):
    """A relay re-sending the last ARM_TRANSDUCER (or ARM_JOINT_STATE) frame byte for byte: the frames
    arrive on time but are not fresh; FAULT within the staleness deadline, set-points zero, and motion
    does not resume when the real stream returns."""
    with FakeRig() as rig:
        rig.buttons = _press(ARM_AT, al.ARM_BUTTONS_ARM)
        rig.signals = _move_after(MOVE_AT)
        with Session(rig, tmp_path) as sess:
            t_freeze = _armed_and_moving(rig, sess)
            setattr(rig, "freeze_transducer" if stream == "transducer" else "freeze_state", True)
            assert _wait(lambda: sess.daemon.supervisor.state.value == "FAULT", 2.0), \
                f"no FAULT on a frozen {stream}: {sess.daemon.supervisor.reason}"
            t_fault = rig.now()
            setattr(rig, "freeze_transducer" if stream == "transducer" else "freeze_state", False)
            time.sleep(0.6)
            late = [s for s in rig.nonzero_setpoints(t_fault + 0.1)]
            assert not late, f"motion resumed after the frozen {stream}: {late[:3]}"
            assert sess.daemon.supervisor.state.value == "FAULT"
    assert t_fault - t_freeze < 0.2 + 0.5, "FAULT came far past the staleness deadline"
    faults = [s for s in sess.states() if s["event"] == "fault"]
    assert faults and ("stale" in faults[0]["reason"] or "not fresh" in faults[0]["reason"]), faults
    assert sess.summary.stale_rejects, "the repeated frames must be counted"


def test_a_wall_clock_step_back_does_not_hide_a_silent_transducer(tmp_path, monkeypatch):
    """The wall clock steps back by 60 s while the transducer goes silent: the silence must still FAULT
    within the deadline (deadlines run on the monotonic clock), and motion must not resume when the
    transducer returns."""
    real = time.time_ns
    step = {"ns": 0}
    monkeypatch.setattr(time, "time_ns", lambda: real() + step["ns"])
    with FakeRig() as rig:
        rig.buttons = _press(ARM_AT, al.ARM_BUTTONS_ARM)
        rig.signals = _move_after(MOVE_AT)
        with Session(rig, tmp_path) as sess:
            _armed_and_moving(rig, sess)
            step["ns"] = -60_000_000_000
            rig.send_transducer = False
            assert _wait(lambda: sess.daemon.supervisor.state.value == "FAULT", 2.0), \
                "a silent transducer was hidden by the wall-clock step"
            t_fault = rig.now()
            rig.send_transducer = True
            time.sleep(0.5)
            assert not rig.nonzero_setpoints(t_fault + 0.1)


def test_an_implausible_measured_velocity_faults_naming_the_joint(tmp_path):
    """3e38 counts/s reported for S2 (finite, in range for float32): FAULT naming S2."""
    with FakeRig() as rig:
        rig.buttons = _press(ARM_AT, al.ARM_BUTTONS_ARM)
        rig.signals = _move_after(MOVE_AT)
        with Session(rig, tmp_path) as sess:
            _armed_and_moving(rig, sess)
            rig.velocity_override = {1: 3e38}
            assert _wait(lambda: sess.daemon.supervisor.state.value == "FAULT", 1.0)
            assert "S2" in sess.daemon.supervisor.reason and "velocity" in sess.daemon.supervisor.reason


def _dialect_bits(prefix: str) -> dict:
    return {getattr(al, n): n for n in dir(al) if n.startswith(prefix) and not n.endswith("_ENUM_END")
            and isinstance(getattr(al, n), int)}


def test_every_fault_bit_and_joint_flag_of_the_dialect_is_judged():
    """A bit the dialect gains (ARM_FAULT_CONTACT, ARM_JOINT_FLAGS_CONTACT with the MuJoCo scene) is in
    the daemon's fault maps or, for a joint flag, explicitly listed as a healthy joint's status: never
    ignored by omission. (Before: ARM_FAULT_SETPOINT_REJECTED and both contact bits were ignored.)"""
    from armbridge.daemon import loop

    faults = _dialect_bits("ARM_FAULT_")
    assert set(faults) == set(loop._FAULT_BITS), {faults[b] for b in set(faults) - set(loop._FAULT_BITS)}
    flags = _dialect_bits("ARM_JOINT_FLAGS_")
    judged = set(loop._JOINT_FAULT_BITS) | set(loop._JOINT_STATUS_BITS)
    assert not set(loop._JOINT_FAULT_BITS) & set(loop._JOINT_STATUS_BITS)
    assert set(flags) == judged, {flags[b] for b in set(flags) - judged}


@pytest.mark.parametrize("where, bit, words", [
    ("status", al.ARM_FAULT_CONTACT, "contact"),
    ("status", al.ARM_FAULT_SETPOINT_REJECTED, "set-point rejected"),
    ("joint", al.ARM_JOINT_FLAGS_CONTACT, "W contact"),
])
def test_a_controller_reporting_contact_or_a_rejected_setpoint_faults(tmp_path, where, bit, words):
    """While ACTIVE and moving, the controller reports the hand touching the table (the MuJoCo scene's
    contact bits) or that it rejected a set-point: FAULT at once, naming it; not 0.2 s later as a stall."""
    with FakeRig() as rig:
        rig.buttons = _press(ARM_AT, al.ARM_BUTTONS_ARM)
        rig.signals = _move_after(MOVE_AT)
        with Session(rig, tmp_path) as sess:
            _armed_and_moving(rig, sess)
            if where == "status":
                rig.fault_flags = bit
            else:
                rig.joint_flags = [0, 0, 0, 0, bit, 0]
            assert _wait(lambda: sess.daemon.supervisor.state.value == "FAULT", 1.0)
            assert words in sess.daemon.supervisor.reason, sess.daemon.supervisor.reason


def test_a_joint_moving_against_its_command_faults(tmp_path):
    """The device's S2 turns the other way from what the host's calibration assumes (sign mismatch):
    FAULT "S2 moves against its command"."""
    with FakeRig() as rig:
        rig.sign[1] = -1
        rig.buttons = _press(ARM_AT, al.ARM_BUTTONS_ARM)
        rig.signals = lambda t: (0.8, 0.0, 0.6) if t >= MOVE_AT else (0.0, 0.0, 0.0)  # mostly beta_s
        with Session(rig, tmp_path) as sess:
            assert _wait(lambda: sess.daemon.supervisor.state.value == "FAULT", 6.0), \
                f"no FAULT for S2 moving against its command ({sess.daemon.supervisor.state.value})"
            assert "S2 moves against its command" in sess.daemon.supervisor.reason


def test_startup_disables_a_controller_left_enabled_and_waits_for_confirmation(tmp_path):
    """A controller left ENABLED (a killed daemon): the new daemon disables it and stays out of
    DISARMED (cannot arm) until the controller reports disabled."""
    with FakeRig(controller_state=al.ARM_CONTROLLER_STATE_ENABLED) as rig:
        rig.ignore_disable = True
        rig.buttons = _press(ARM_AT, al.ARM_BUTTONS_ARM)
        with Session(rig, tmp_path, wait_disarmed=False) as sess:
            assert _wait(lambda: rig.now() > ARM_AT + 1.5, 15)
            assert sess.daemon.supervisor.state.value == "DISCONNECTED"
            assert rig.disables() >= 3, "the disable must be repeated until confirmed"
            assert "not confirmed disabled" in sess.daemon.supervisor.reason
            rig.ignore_disable = False
            assert _wait(lambda: sess.daemon.supervisor.state.value == "DISARMED", 2.0)
    states = sess.states()
    assert any(s["event"] == "alarm" and "not confirmed disabled" in s["reason"] for s in states), states


def test_disable_on_fault_is_repeated_until_the_controller_confirms(tmp_path):
    """After a FAULT the daemon keeps sending disable until the controller reports disabled."""
    with FakeRig() as rig:
        rig.buttons = _press(ARM_AT, al.ARM_BUTTONS_ARM)
        rig.signals = _move_after(MOVE_AT)
        with Session(rig, tmp_path) as sess:
            _armed_and_moving(rig, sess)
            rig.ignore_disable = True
            t = rig.now()
            rig.send_transducer = False  # -> stale transducer FAULT
            assert _wait(lambda: sess.daemon.supervisor.state.value == "FAULT", 2.0)
            time.sleep(0.8)
            assert rig.disables(t) >= 4, rig.disables(t)
            assert "not confirmed disabled" in sess.daemon.supervisor.reason
            assert not rig.nonzero_setpoints(rig.now() - 0.5)


def test_an_operator_flood_neither_stalls_the_loop_nor_delays_stop(tmp_path):
    """A UDP flood of COMMAND_LONG on the operator link: set-points keep flowing at the state rate,
    stop() is honoured within 100 ms, and the FAULT raised meanwhile is in the recording."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with FakeRig() as rig:
        rig.buttons = _press(ARM_AT, al.ARM_BUTTONS_ARM)
        rig.signals = _move_after(MOVE_AT)
        sess = Session(rig, tmp_path, operator_url=f"udp://127.0.0.1:{port}?listen=1")
        with sess:
            _armed_and_moving(rig, sess)
            mav = al.MAVLink(None, 255, 190)
            frame = al.MAVLink_command_long_message(1, 191, al.MAV_CMD_DO_SET_MODE, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav)
            # its own process, as a real attacker's: a thread here would fight the daemon and the fake
            # rig (both threads of this process) for the GIL, which is not what is being tested
            t0 = rig.now()
            flooder = udp_flood(port, 4.0, [frame])
            time.sleep(1.0)
            rig.send_transducer = False  # a FAULT in the middle of the flood
            time.sleep(0.6)
            t1 = rig.now()
            sess.daemon.stop()
            # the safe stop, judged on the wire: the daemon's final disable within 100 ms of the request
            assert _wait(lambda: rig.disables(t1) > 0, 5.0), "no disable on the wire after stop()"
            took = min(t for t, c, p in rig.commands if t >= t1 and c == al.MAV_CMD_COMPONENT_ARM_DISARM
                       and p < 0.5) - t1
            sess.stop()
            flooder.kill()
            flooder.wait(10)
    sp = [s[0] for s in rig.setpoints if t0 <= s[0] <= t1]
    gaps = sorted(b - a for a, b in zip(sp, sp[1:]))
    assert len(sp) > 0.5 * (t1 - t0) / rig.period_s, f"{len(sp)} set-points in {t1 - t0:.2f} s of flood"
    assert gaps[-1] < 0.1, f"the loop stalled for {gaps[-1] * 1e3:.0f} ms under the flood"
    assert took < 0.1, f"the safe stop took {took * 1e3:.0f} ms under the flood"
    assert any(s["event"] == "fault" for s in sess.states()), "the FAULT record was lost"


def test_a_controller_enabled_behind_the_daemons_back_is_disabled_again(tmp_path):
    """A ground station (or anyone on the line) enables the controller while the daemon is DISARMED: the
    daemon disables it again as soon as a report says ENABLED, and the set-points stay zero."""
    with FakeRig() as rig:
        with Session(rig, tmp_path) as sess:
            time.sleep(0.3)
            t = rig.now()
            rig.state = al.ARM_CONTROLLER_STATE_ENABLED   # not the daemon's doing
            assert _wait(lambda: rig.disables(t) > 0, 1.0), "the drive stayed enabled behind the daemon's back"
            assert _wait(lambda: rig.state == al.ARM_CONTROLLER_STATE_DISABLED, 1.0)
            assert sess.daemon.supervisor.state.value == "DISARMED"
            assert not rig.nonzero_setpoints()
