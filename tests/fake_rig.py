"""A scripted rig on the far end of a real PTY: motor controller (1, 1) and transducer board (1, 158),
written with pymavlink's generated code only (not the host's codec), so safety tests control every
byte the daemon sees and observe every set-point it sends.

    with FakeRig(period_s=0.002) as rig:          # rig.path: the PTY the daemon opens
        rig.signals = lambda t: (0.0, 0.0, 0.0)   # u1..u3 as a function of rig time
        rig.buttons = lambda t: 0
        ...
        rig.setpoints                             # [(rig time s, seq, state_seq, velocity tuple)]

The plant integrates the applied set-point per slot (`sign` per slot on the device side: a rig whose
S2 encoder is mounted the other way is sign[1] = -1). Hooks make it misbehave: freeze the transducer or
joint-state stream (re-send the last frame byte for byte), override a reported velocity, ignore
disable commands, report a state of its own.
"""

from __future__ import annotations

import math
import os
import select
import threading
import time
import tty

from armbridge.drivers import armlink as al

COUNTS_PER_RAD = 4096 * 100 / (2 * math.pi)   # the host's default calibration
Q0 = (0.0, -0.3, 0.2, 1.5, 0.3, -0.75)
ENC_PARAMS = {f"ENC_{k}_{slot}": v for slot in ("S1", "S2", "S3", "E", "W", "S4")
              for k, v in (("CPR", 4096.0), ("GEAR", 100.0), ("SIGN", 1.0), ("ZERO", 0.0))}


def raw_of(u: float) -> int:
    """docs/interfaces.md: raw = 32768 + u * 16384."""
    return int(min(65535, max(0, round(32768 + u * 16384))))


class FakeRig:
    def __init__(self, period_s: float = 0.002, q0=Q0, controller_state: int = al.ARM_CONTROLLER_STATE_DISABLED):
        self.period_s = period_s
        self.q = list(q0)
        self.sign = [1] * 6
        self.state = controller_state
        self.ignore_disable = False
        self.ignore_enable = False
        self.signals = lambda t: (0.0, 0.0, 0.0)
        self.buttons = lambda t: 0
        self.selector = lambda t: al.ARM_SELECTOR_TANGENTIAL
        self.freeze_transducer = False
        self.freeze_state = False
        self.velocity_override: dict[int, float] = {}   # slot -> counts/s reported instead
        self.fault_flags = 0                             # ARM_CONTROLLER_STATUS.fault_flags reported
        self.joint_flags = [0] * 6                       # ARM_JOINT_STATE.flags reported (and in the status)
        self.send_transducer = True
        self.send_state = True
        self.setpoints: list[tuple[float, int, int, tuple]] = []
        self.commands: list[tuple[float, int, float]] = []   # (t, command, param1) addressed to (1, 1)
        self._v = [0.0] * 6
        self._ctl = al.MAVLink(None, 1, 1)
        self._brd = al.MAVLink(None, 1, al.MAV_COMP_ID_PERIPHERAL)
        self._parser = al.MAVLink(None, 0, 0)
        self._parser.robust_parsing = True
        self._seq_state = 0
        self._seq_sample = 0
        self._last_state = b""
        self._last_sample = b""
        self._last_setpoint_seq = 0
        self._stop = threading.Event()
        self._lock = threading.Lock()
        master, slave = os.openpty()
        tty.setraw(slave)
        self.path = os.ttyname(slave)
        os.close(slave)
        self._fd = master
        os.set_blocking(master, False)
        self._boot = time.monotonic()      # device time counts from here
        self._t0 = math.inf                # script time 0: set by start_script()
        self._thread = threading.Thread(target=self._run, name="fake-rig", daemon=True)

    # -- control ---------------------------------------------------------------------------------
    def __enter__(self) -> "FakeRig":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2)
        try:
            os.close(self._fd)
        except OSError:
            pass

    def start_script(self) -> None:
        """Script time 0 is now: signals, buttons and selector see t >= 0 from here (-inf before)."""
        self._t0 = time.monotonic()

    def now(self) -> float:
        """Script time, s (-inf before start_script)."""
        return time.monotonic() - self._t0

    def device_s(self) -> float:
        return time.monotonic() - self._boot

    def nonzero_setpoints(self, since: float = 0.0) -> list:
        with self._lock:
            return [s for s in self.setpoints if s[0] >= since and any(v != 0.0 for v in s[3])]

    def disables(self, since: float = 0.0) -> int:
        with self._lock:
            return sum(1 for t, c, p in self.commands if t >= since and c == al.MAV_CMD_COMPONENT_ARM_DISARM
                       and p < 0.5)

    # -- the firmware ----------------------------------------------------------------------------
    def _write(self, data: bytes) -> None:
        try:
            os.write(self._fd, data)
        except (BlockingIOError, OSError):
            pass  # nobody reading yet (the PTY buffer is full): a real UART drops too

    def _pack(self, mav, msg) -> bytes:
        raw = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        return raw

    def _run(self) -> None:
        next_t = time.monotonic()
        next_hb = 0.0
        next_status = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now < next_t:
                r, _, _ = select.select([self._fd], [], [], next_t - now)
                if r:
                    self._read()
                continue
            next_t += self.period_s
            if next_t < now - 0.05:
                next_t = now  # held up for long: do not burst
            t = self.now()
            dev = self.device_s()
            self._read()
            self._step(t, dev)
            if dev >= next_hb:
                next_hb = dev + 1.0
                self._write(self._pack(self._ctl, al.MAVLink_heartbeat_message(
                    al.MAV_TYPE_GENERIC, al.MAV_AUTOPILOT_GENERIC, 0, self.state, al.MAV_STATE_STANDBY, 3)))
                self._write(self._pack(self._brd, al.MAVLink_heartbeat_message(
                    al.MAV_TYPE_GENERIC, al.MAV_AUTOPILOT_INVALID, 0, 0, al.MAV_STATE_ACTIVE, 3)))
            if dev >= next_status:
                next_status = dev + 0.1
                self._write(self._pack(self._ctl, al.MAVLink_arm_controller_status_message(
                    int(dev * 1e6), self.fault_flags, 0, 0, self.state, list(self.joint_flags))))

    def _step(self, t: float, dev: float) -> None:
        enabled = self.state == al.ARM_CONTROLLER_STATE_ENABLED
        for j in range(6):
            v = self._v[j] if enabled else 0.0
            self.q[j] += self.sign[j] * v * self.period_s
        t_us = int(dev * 1e6) + 1
        if self.send_state:
            if self.freeze_state and self._last_state:
                self._write(self._last_state)
            else:
                self._seq_state += 1
                pos = [int(round(x * COUNTS_PER_RAD)) for x in self.q]
                vel = [self.sign[j] * (self._v[j] if enabled else 0.0) * COUNTS_PER_RAD for j in range(6)]
                for j, c in self.velocity_override.items():
                    vel[j] = c
                raw = self._pack(self._ctl, al.MAVLink_arm_joint_state_message(
                    t_us, 0, pos, vel, self._seq_state, self._last_setpoint_seq, list(self.joint_flags)))
                self._last_state = raw
                self._write(raw)
        if self.send_transducer:
            if self.freeze_transducer and self._last_sample:
                self._write(self._last_sample)
            else:
                self._seq_sample += 1
                u = self.signals(t)
                raw = self._pack(self._brd, al.MAVLink_arm_transducer_message(
                    t_us, [raw_of(u[0]), raw_of(u[1]), raw_of(u[2]), 32768], self._seq_sample,
                    int(self.buttons(t)), int(self.selector(t))))
                self._last_sample = raw
                self._write(raw)

    def _read(self) -> None:
        try:
            data = os.read(self._fd, 65536)
        except (BlockingIOError, OSError):
            return
        if not data:
            return
        t = self.now()
        for m in self._parser.parse_buffer(data) or []:
            typ = m.get_type()
            if typ == "ARM_SETPOINT":
                vel = tuple(float(v) for v in m.velocity)
                with self._lock:
                    self.setpoints.append((t, m.seq, m.state_seq, vel))
                if all(math.isfinite(v) for v in vel):
                    self._v = list(vel)
                self._last_setpoint_seq = m.seq
            elif typ == "PARAM_REQUEST_READ" and (m.target_system, m.target_component) == (1, 1):
                # the controller's own calibration, read back by the host (docs/interfaces.md): this
                # rig's encoders are the host's defaults
                name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
                value = ENC_PARAMS.get(name.rstrip("\x00"))
                if value is not None:
                    self._write(self._pack(self._ctl, al.MAVLink_param_value_message(
                        name.encode(), float(value), al.MAV_PARAM_TYPE_REAL32, len(ENC_PARAMS),
                        list(ENC_PARAMS).index(name))))
            elif typ == "COMMAND_LONG" and (m.target_system, m.target_component) == (1, 1):
                with self._lock:
                    self.commands.append((t, m.command, m.param1))
                if m.command == al.MAV_CMD_COMPONENT_ARM_DISARM:
                    if m.param1 >= 0.5 and not self.ignore_enable:
                        self.state = al.ARM_CONTROLLER_STATE_ENABLED
                        self._v = [0.0] * 6
                    elif m.param1 < 0.5 and not self.ignore_disable:
                        self.state = al.ARM_CONTROLLER_STATE_DISABLED
                    self._write(self._pack(self._ctl, al.MAVLink_command_ack_message(
                        m.command, al.MAV_RESULT_ACCEPTED, 0, 0, m.get_srcSystem(), m.get_srcComponent())))
