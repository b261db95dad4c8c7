"""Device drivers: the pure decode/encode functions, and MotorController / TransducerBoard against a
scripted firmware peer (a thread using armbridge.drivers.armlink directly) on the far end of a real PTY."""

from __future__ import annotations

import math
import os
import select
import threading

import pytest

from armbridge.drivers import armlink
from armbridge.drivers.link import LinkTimeoutError, open_link
from armbridge.drivers.motor_controller import (EncoderCalibration, JointState, MotorController, calibrations,
                                      decode_joint_state, encode_setpoint)
from armbridge.drivers.transducer_board import TransducerBoard, TransducerSample, decode_transducer
from tests.link_helpers import live_threads, open_fds, open_pty, recv_n

CAL = EncoderCalibration(counts_per_rev=2048, gear_ratio=50, sign=-1, zero_offset=100)


class ScriptedFirmware(threading.Thread):
    """Motor controller (1, 1) and transducer board (1, 158) on a PTY master, written with the generated
    codec only. Acks commands like the real firmware (enable is refused while e-stopped), answers each
    ARM_SETPOINT with an ARM_JOINT_STATE, and sends `transducer_samples` samples at start."""

    def __init__(self, master_fd: int, transducer_samples=()):
        super().__init__(daemon=True)
        self.fd = master_fd
        self.mc = armlink.MAVLink(None, 1, 1)
        self.tb = armlink.MAVLink(None, 1, 158)
        self.rx = armlink.MAVLink(None)
        self.samples = list(transducer_samples)
        self.commands: list = []
        self.setpoints: list = []
        self.state = "disabled"
        self.stop_event = threading.Event()
        self.errors: list = []

    def _send(self, mav, msg):
        raw = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        os.write(self.fd, raw)

    def run(self):
        try:
            self._send(self.mc, armlink.MAVLink_heartbeat_message(0, 8, 0, 0, 3, 3))
            for s in self.samples:
                self._send(self.tb, s)
            while not self.stop_event.is_set():
                if not select.select([self.fd], [], [], 0.02)[0]:
                    continue
                try:
                    data = os.read(self.fd, 4096)
                except OSError:
                    continue  # EIO until the host opens the slave
                for m in self.rx.parse_buffer(data) or []:
                    self._handle(m)
        except Exception as err:  # surfaced by the test
            self.errors.append(err)

    def _handle(self, m):
        t = m.get_type()
        if t == "COMMAND_LONG" and (m.target_system, m.target_component) == (1, 1):
            self.commands.append(m)
            result = armlink.MAV_RESULT_ACCEPTED
            if m.command == armlink.MAV_CMD_COMPONENT_ARM_DISARM:
                if m.param1 == 1:
                    if self.state == "estop":
                        result = armlink.MAV_RESULT_DENIED
                    else:
                        self.state = "enabled"
                else:
                    self.state = "disabled"
            elif m.command == armlink.MAV_CMD_ARM_ESTOP:
                self.state = "estop"
            else:
                return  # unknown command: no answer (lets the host time out)
            self._send(self.mc, armlink.MAVLink_command_ack_message(m.command, result))
        elif t == "ARM_SETPOINT":
            self.setpoints.append(m)
            n = len(self.setpoints)
            self._send(self.mc, armlink.MAVLink_arm_joint_state_message(
                time_usec=5_000_000 + n, setpoint_time_usec=m.time_usec,
                position=[100 + 512 * k for k in range(6)], velocity=[2048.0 * k for k in range(6)],
                seq=n, setpoint_seq=m.seq, flags=[1] * 6))


@pytest.fixture
def rig():
    fds, threads = open_fds(), live_threads()
    master, path = open_pty()
    samples = [armlink.MAVLink_arm_transducer_message(7_000_000 + i, [32768 + 16384, 32768, 16384, 0], i,
                                                      armlink.ARM_BUTTONS_ARM if i else 0, 1) for i in range(3)]
    link = open_link(path, heartbeat=False).open()
    fw = ScriptedFirmware(master, samples)
    fw.start()
    yield link, fw, samples
    fw.stop_event.set()
    fw.join(5)
    link.close()
    os.close(master)
    assert not fw.errors
    assert open_fds() == fds and live_threads() <= threads


def test_encoder_calibration_formula():
    """angle = sign*(counts - zero_offset)*2*pi/(counts_per_rev*gear_ratio); velocity without the offset."""
    assert math.isclose(CAL.angle_rad(612), -512 * 2 * math.pi / (2048 * 50))
    assert math.isclose(CAL.angle_rad(100), 0.0, abs_tol=0)
    assert math.isclose(CAL.velocity_rad_s(1024.0), -1024 * 2 * math.pi / (2048 * 50))
    default = EncoderCalibration()
    assert math.isclose(default.angle_rad(4096 * 100), 2 * math.pi)
    assert calibrations(None) == (default,) * 6 and calibrations(CAL) == (CAL,) * 6


@pytest.mark.parametrize("kwargs", [dict(counts_per_rev=0), dict(gear_ratio=0), dict(sign=2),
                                    dict(zero_offset=float("nan")), dict(counts_per_rev=float("inf"))])
def test_bad_calibration_is_refused(kwargs):
    """Zero/negative scale, a sign other than +-1 and non-finite values are ValueErrors."""
    with pytest.raises(ValueError):
        EncoderCalibration(**kwargs)
    with pytest.raises(ValueError, match="6 EncoderCalibration"):
        calibrations([CAL] * 5)


def test_decode_joint_state_is_pure_and_exact():
    """decode_joint_state converts every slot with its own calibration and device time to ns."""
    cals = [EncoderCalibration(4096, 100, 1, 0)] * 5 + [CAL]
    msg = armlink.MAVLink_arm_joint_state_message(1_234_567, 1_000_000, [4096 * 25] * 5 + [612],
                                                  [409.6] * 5 + [1024.0], 9, 8, [1, 0, 1, 0, 1, 64])
    js = decode_joint_state(msg, cals)
    assert isinstance(js, JointState)
    assert all(math.isclose(p, math.pi / 2) for p in js.position_rad[:5])
    assert math.isclose(js.position_rad[5], CAL.angle_rad(612))
    assert math.isclose(js.velocity_rad_s[0], 409.6 * 2 * math.pi / 409600)
    assert (js.seq, js.setpoint_seq, js.time_ns, js.setpoint_time_ns, js.flags) == \
        (9, 8, 1_234_567_000, 1_000_000_000, (1, 0, 1, 0, 1, 64))
    with pytest.raises(ValueError, match="ARM_JOINT_STATE"):
        decode_joint_state(armlink.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 3), cals)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_set_points_are_refused_and_not_sent(bad):
    """A NaN or infinite velocity anywhere raises ValueError and nothing goes on the wire."""
    with pytest.raises(ValueError, match="non-finite"):
        encode_setpoint([0, 0, bad, 0, 0, 0], 1, 1, 1)
    with pytest.raises(ValueError, match="6 joint velocities"):
        encode_setpoint([0.0] * 5, 1, 1, 1)
    link = open_link("loop://nonfinite", heartbeat=False).open()
    try:
        mc = MotorController(link)
        with pytest.raises(ValueError):
            mc.send_setpoints([bad] * 6, 1, 1, 1)
        assert link.stats.frames_out == 0 and link.stats.bytes_out == 0
    finally:
        link.close()


def test_commands_are_acked_by_the_firmware(rig):
    """enable/estop/disable go out as COMMAND_LONG to (1, 1) and return the firmware's COMMAND_ACK
    result; enable while e-stopped is denied; frames received meanwhile reach on_message."""
    link, fw, _ = rig
    mc = MotorController(link, CAL)
    others = []
    assert mc.enable(wait_ack=True, timeout=5, on_message=others.append) == armlink.MAV_RESULT_ACCEPTED
    assert {r.msg.get_type() for r in others} >= {"HEARTBEAT"}
    assert mc.estop(wait_ack=True, timeout=5) == armlink.MAV_RESULT_ACCEPTED
    assert mc.enable(wait_ack=True, timeout=5) == armlink.MAV_RESULT_DENIED
    assert mc.disable(wait_ack=True, timeout=5) == armlink.MAV_RESULT_ACCEPTED
    assert mc.enable(wait_ack=True, timeout=5) == armlink.MAV_RESULT_ACCEPTED
    cmds = [(c.command, c.param1, c.target_system, c.target_component) for c in fw.commands]
    A, E = armlink.MAV_CMD_COMPONENT_ARM_DISARM, armlink.MAV_CMD_ARM_ESTOP
    assert cmds == [(A, 1, 1, 1), (E, 0, 1, 1), (A, 1, 1, 1), (A, 0, 1, 1), (A, 1, 1, 1)]
    with pytest.raises(LinkTimeoutError, match="no COMMAND_ACK"):
        mc.command(31000, wait_ack=True, timeout=0.3)


def test_set_points_reach_the_firmware_and_state_decodes(rig):
    """send_setpoints arrives at the firmware field for field; its ARM_JOINT_STATE answer decodes with
    the calibration, carrying back the set-point's seq and time."""
    link, fw, _ = rig
    mc = MotorController(link, CAL)
    v = [0.5, -0.25, 0.125, 1.0, -2.0, 0.0]
    sent = mc.send_setpoints(v, seq=41, state_seq=40, state_time_usec=4_000_000)
    assert sent.written
    states = []
    while len(states) < 1:
        rx = link.recv(timeout=5)
        assert rx is not None
        if rx.msg.get_type() == "ARM_JOINT_STATE" and mc.is_mine(rx.msg):
            states.append(mc.decode_state(rx.msg))
    sp = fw.setpoints[0]
    assert (list(sp.velocity), sp.seq, sp.state_seq, sp.state_time_usec, sp.target_system,
            sp.target_component) == (v, 41, 40, 4_000_000, 1, 1)
    js = states[0]
    assert js.setpoint_seq == 41 and js.setpoint_time_ns == sp.time_usec * 1000
    assert js.position_rad == tuple(CAL.angle_rad(100 + 512 * k) for k in range(6))
    assert js.velocity_rad_s == tuple(CAL.velocity_rad_s(2048.0 * k) for k in range(6))
    assert js.time_ns == 5_000_001_000


def test_transducer_board_samples_decode(rig):
    """ARM_TRANSDUCER from (1, 158) decodes to TransducerSample with raw channels, buttons, selector."""
    link, fw, samples = rig
    board = TransducerBoard(link)
    got = []
    for rx in recv_n(link, 4):
        if rx.msg.get_type() == "ARM_TRANSDUCER":
            assert board.is_mine(rx.msg)
            got.append(board.decode_sample(rx.msg))
    assert got == [TransducerSample((49152, 32768, 16384, 0), s.buttons, 1, s.seq, s.time_usec * 1000)
                   for s in samples]
    assert not got[0].arm_requested and got[1].arm_requested and not got[1].stop_pressed
    with pytest.raises(ValueError, match="ARM_TRANSDUCER"):
        decode_transducer(armlink.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 3))
