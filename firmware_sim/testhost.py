"""A minimal scripted host for tests and benchmarks, written directly on pymavlink's generated code
(armbridge.drivers.armlink, through armbridge.firmware_sim.wire), never on the host's own codec.

It opens the simulator's device itself (a PTY path, `udp://HOST:PORT` or `tcp://HOST:PORT`) without
armbridge.drivers.link, so the simulator's tests exercise the simulator and nothing of the host's link layer.
"""

from __future__ import annotations

import errno
import os
import select
import socket
import time
import tty

from armbridge.drivers import armlink as al
from armbridge.drivers.names import HOST, MOTOR_CONTROLLER
from armbridge.firmware_sim import wire


class HostGone(OSError):
    """The device went away (PTY closed by the simulator)."""


class ScriptedHost:
    def __init__(self, device: str, sysid: int = HOST.sysid, compid: int = HOST.compid, spin_s: float = 0.0):
        self.device = device
        self.spin_s = spin_s
        self.mav = wire.parser(sysid, compid)
        self.sock = None
        self.fd = None
        if device.startswith("udp://") or device.startswith("tcp://"):
            host, port = device[6:].rsplit(":", 1)
            kind = socket.SOCK_DGRAM if device.startswith("udp") else socket.SOCK_STREAM
            self.sock = socket.socket(socket.AF_INET, kind)
            self.sock.connect((host, int(port)))
            self.sock.setblocking(False)
        else:
            self.fd = os.open(device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
            tty.setraw(self.fd)
        self.bad_frames = 0
        self.bad_bytes = 0
        self.rx_bytes = 0
        self.setpoint_seq = 0
        self._pending: list = []

    def close(self) -> None:
        if self.fd is not None:
            try:
                os.close(self.fd)
            except OSError:
                pass
            self.fd = None
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def __enter__(self) -> ScriptedHost:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _fileno(self) -> int:
        return self.fd if self.fd is not None else self.sock.fileno()

    def write(self, data: bytes) -> None:
        if self.fd is not None:
            view = memoryview(data)
            while view:
                try:
                    n = os.write(self.fd, view)
                except BlockingIOError:
                    select.select([], [self.fd], [], 0.1)
                    continue
                view = view[n:]
        else:
            self.sock.send(data)

    def send(self, msg) -> bytes:
        raw = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.write(raw)
        return raw

    def heartbeat(self) -> None:
        self.send(al.MAVLink_heartbeat_message(al.MAV_TYPE_ONBOARD_CONTROLLER, al.MAV_AUTOPILOT_INVALID,
                                               0, 0, al.MAV_STATE_ACTIVE, 3))

    def command(self, command: int, p1: float = 0.0, target_component: int = 1) -> None:
        self.send(al.MAVLink_command_long_message(1, target_component, command, 0, p1, 0, 0, 0, 0, 0, 0))

    def enable(self, on: bool = True) -> None:
        self.command(al.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if on else 0.0)

    def estop(self) -> None:
        self.command(al.MAV_CMD_ARM_ESTOP)

    def param_set(self, name: str, value: float) -> None:
        self.send(al.MAVLink_param_set_message(*MOTOR_CONTROLLER, name.encode(), float(value), al.MAV_PARAM_TYPE_REAL32))

    def setpoint(self, state, velocity) -> None:
        """ARM_SETPOINT answering `state`; host time is the state's device time, so runs reproduce."""
        self.send(al.MAVLink_arm_setpoint_message(state.time_usec, state.time_usec, [float(v) for v in velocity],
                                                  self.setpoint_seq, state.seq, *MOTOR_CONTROLLER))
        self.setpoint_seq += 1

    def read_raw(self, timeout: float) -> bytes:
        """What arrives within `timeout` s (one read). With `spin_s` set, the link is polled that long
        before sleeping in select (a lockstep peer's answer is then taken without a wake-up)."""
        if self.spin_s > 0:
            t_end = time.perf_counter() + min(self.spin_s, timeout)
            while True:
                data = self._read_now()
                if data or time.perf_counter() >= t_end:
                    break
                os.sched_yield()  # let the peer (or a kworker) run if it shares this CPU
            if data:
                return data
        r = select.select([self._fileno()], [], [], timeout)[0]
        return self._read_now() if r else b""

    def _read_now(self) -> bytes:
        try:
            if self.fd is not None:
                data = os.read(self.fd, 65536)
            else:
                data = self.sock.recv(65536)
        except BlockingIOError:
            return b""
        except OSError as err:
            if err.errno == errno.EIO:
                raise HostGone(err.errno, "device closed") from err
            raise
        if self.fd is not None and not data:
            raise HostGone(errno.EIO, "device closed")
        self.rx_bytes += len(data)
        return data

    def recv(self, timeout: float = 0.5) -> list:
        """Messages decoded from what arrives within `timeout` (one read); bad frames are counted.
        Messages left over by a previous run() come first."""
        if self._pending:
            out, self._pending = self._pending, []
            return out
        data = self.read_raw(timeout)
        out = []
        for m in self.mav.parse_buffer(data) or []:
            if wire.rejected(m):
                self.bad_frames += 1
                self.bad_bytes += len(m.data)
            else:
                out.append(m)
        return out

    def wait_for(self, msg_type: str, timeout: float = 5.0, pred=None, keep: list | None = None):
        """The first message of `msg_type` (matching pred) within timeout, else None; others go to keep
        (default: joint states are kept for the next run(), so a lockstep simulator is not left waiting)."""
        deadline = time.monotonic() + timeout
        skipped: list = []
        try:
            while time.monotonic() < deadline:
                msgs = self.recv(min(0.2, max(0.0, deadline - time.monotonic())))
                for k, m in enumerate(msgs):
                    if m.get_type() == msg_type and (pred is None or pred(m)):
                        skipped += msgs[k + 1:]
                        return m
                    if keep is not None:
                        keep.append(m)
                    elif m.get_type() == "ARM_JOINT_STATE":
                        skipped.append(m)
            return None
        finally:
            self._pending = skipped + self._pending

    def run(self, n_states: int, answer=None, timeout: float = 10.0, on_msg=None) -> list:
        """Answer up to n_states ARM_JOINT_STATE frames with answer(state) -> velocities (or None = no
        set-point); returns the states. Other messages go to on_msg(m)."""
        states = []
        deadline = time.monotonic() + timeout
        while len(states) < n_states and time.monotonic() < deadline:
            msgs = self.recv(0.5)
            for k, m in enumerate(msgs):
                if len(states) >= n_states:
                    self._pending = msgs[k:] + self._pending  # for the next call
                    break
                if m.get_type() == "ARM_JOINT_STATE":
                    states.append(m)
                    v = answer(m) if answer is not None else [0.0] * 6
                    if v is not None:
                        self.setpoint(m, v)
                elif on_msg is not None:
                    on_msg(m)
        return states


class connected:
    """`with connected(SimConfig(...)) as (sim, host):` a started Simulator with a ScriptedHost on its
    device that has already sent its HEARTBEAT (so the simulator streams)."""

    def __init__(self, config=None):
        from armbridge.firmware_sim.simulator import SimConfig, Simulator  # late: keep this module light
        self.sim = Simulator(config or SimConfig(lockstep=True))
        self.host = None

    def __enter__(self):
        device = self.sim.start()
        try:
            self.host = ScriptedHost(device)
            self.host.heartbeat()
        except BaseException:
            self.sim.stop()
            raise
        return self.sim, self.host

    def __exit__(self, *exc) -> None:
        if self.host is not None:
            self.host.close()
        self.sim.stop()
