"""One attacked session: the simulator as a process on its PTY, the man-in-the-middle relay
(tests/mitm.py), the daemon in-process (a thread: a clock can be injected) or as `armbridge run`,
scripted actions at scenario times, and everything read back for the verdicts (tests/adversarial/verdicts.py).

    s = run_attack(tmp_path, attacks=[Repeat(types=("ARM_TRANSDUCER",), start_s=1.4)])
    assert_safe(s, fault=FaultDue(after_s=1.4, deadline_s=...))

Timing: the default scenario arms at 0.5 s (patient's ARM button at neutral), moves from 1.0 s
(fixed-hand mode, u1 = 0.5: C0 only, so nothing of issue 11 items 1-2 is in play), rests from 2.6 s;
attacks land in [1.4, 2.4) s while the arm moves. Scenario time is the simulator's device time, read
by the relay from the stream itself, so actions land at the same point of the movement on a loaded machine.
"""

from __future__ import annotations

import json
import logging
import os
import re
import socket
import subprocess
import threading
import time
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from mcap.reader import make_reader

from armbridge.demo import SimulatorProcess
from armbridge.drivers import armlink
from armbridge.drivers.names import GROUND_STATION as OPERATOR, HOST as DAEMON, MovementType
from tests.e2e import DaemonProcess, RELAXED_CONFIG, recordings, write_config
from tests.link_helpers import free_udp_port
from tests.mitm import Relay, pack_as

STOP, TANGENTIAL, TRANSLATORY, FIXED_HAND = (MovementType.STOP, MovementType.TANGENTIAL, MovementType.TRANSLATORY,
                                           MovementType.FIXED_HAND)
ARM, STOPBTN = 1, 2

STALE_S = 0.2   # stale_state_s / stale_transducer_s of the tests about staleness


def daemon_config(base: str = RELAXED_CONFIG, **keys) -> str:
    """`base` with [daemon] keys replaced or added (values as TOML text)."""
    lines = base.splitlines()
    start = lines.index("[daemon]")
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("[")), len(lines))
    table = {ln.split("=")[0].strip(): ln for ln in lines[start + 1:end] if "=" in ln}
    for k, v in keys.items():
        table[k] = f"{k} = {v}"
    return "\n".join(lines[:start + 1] + list(table.values()) + lines[end:]) + "\n"


#: The relaxed thresholds of tests/e2e.py (a loaded CI machine must not fault by accident), with a
#: shorter neutral hold so the arm press can come early. Where staleness is the subject a test
#: tightens the threshold it is about (STALE_S).
CONFIG = daemon_config(arm_neutral_hold_s="0.2")


def sample(t, u1=0.0, u2=0.0, u3=0.0, buttons=0, selector=STOP) -> dict:
    return {"t_s": float(t), "u1": float(u1), "u2": float(u2), "u3": float(u3), "buttons": int(buttons),
            "selector": int(selector)}


def arming(t=0.5, selector=STOP) -> list:
    return [sample(t - 0.001, selector=selector), sample(t, buttons=ARM, selector=selector),
            sample(t + 0.2, buttons=ARM, selector=selector), sample(t + 0.201, selector=selector)]


#: the default movement: arm at 0.5 s, fixed-hand reach forward and a little down from 1.0 to 2.6 s
DEFAULT = [sample(0.0)] + arming(0.5) + [
    sample(0.8, selector=FIXED_HAND), sample(1.0, selector=FIXED_HAND),
    sample(1.2, 0.5, 0.0, 0.1, 0, FIXED_HAND), sample(2.4, 0.5, 0.0, 0.1, 0, FIXED_HAND),
    sample(2.6, 0.0, 0.0, 0.1, 0, FIXED_HAND), sample(2.8, selector=FIXED_HAND), sample(3.0, selector=STOP),
]
DEFAULT_DURATION_S = 3.0      # daemon run time; the scenario clock starts when the daemon is first heard


def write_scenario(tmp: Path, samples: list, name: str = "scenario.json") -> Path:
    p = tmp / name
    p.write_text(json.dumps(samples))
    return p




class Operator:
    """A raw operator-side UDP peer of the daemon's operator link: every frame it sends is logged with
    its wall time (this is the wire of the operator link)."""

    def __init__(self, port: int):
        self.addr = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.sent: list = []            # (wall_ns, kind, raw)
        self.arm_requests: list = []    # wall_ns of arm commands sent (any sender: candidates for an ACTIVE)
        self._seq = 0

    def command(self, param1: float, param3: float = 0.0, src=OPERATOR, target=DAEMON, command=None,
                key: bytes | None = None) -> bytes:
        cmd = armlink.MAVLink_command_long_message(target[0], target[1],
                                                   command or armlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                   param1, 0, param3, 0, 0, 0, 0)
        mav = armlink.MAVLink(None, *src)
        mav.seq = self._seq
        if key is not None:
            from armbridge.drivers.signing import signing_timestamp_now
            mav.signing.secret_key, mav.signing.sign_outgoing = key, True
            mav.signing.link_id, mav.signing.timestamp = 0, signing_timestamp_now()
        self._seq = (self._seq + 1) & 0xFF
        raw = bytes(cmd.pack(mav))
        self.send(raw, "arm" if param1 >= 0.5 and command is None else "command")
        return raw

    def send(self, raw: bytes, kind: str = "raw") -> None:
        t = time.time_ns()
        self.sock.sendto(raw, self.addr)
        self.sent.append((t, kind, raw))
        if kind == "arm":
            self.arm_requests.append(t)

    def replies(self) -> list:
        out = []
        while True:
            try:
                data = self.sock.recv(65535)
            except (BlockingIOError, ConnectionRefusedError):
                return out
            out += [m for m in (armlink.MAVLink(None, 255, 0).parse_buffer(data) or [])
                    if m.get_type() != "BAD_DATA"]

    def close(self) -> None:
        self.sock.close()


class SteppedClock:
    """A clock for `Daemon(clock=...)` whose wall and monotonic readings a test can step. Keeps every
    step (real wall time, offsets after) so recorded wall labels can be mapped back to real time."""

    def __init__(self):
        self.mono_offset_ns = 0
        self.wall_offset_ns = 0
        self.steps: list = [(0, 0, 0)]   # (real wall ns from which it holds, wall offset, mono offset)

    def mono_ns(self) -> int:
        return time.monotonic_ns() + self.mono_offset_ns

    def wall_ns(self) -> int:
        return time.time_ns() + self.wall_offset_ns

    def step_wall(self, delta_s: float) -> None:
        self.wall_offset_ns += int(delta_s * 1e9)
        self.steps.append((time.time_ns(), self.wall_offset_ns, self.mono_offset_ns))

    def step_mono(self, delta_s: float) -> None:
        self.mono_offset_ns += int(delta_s * 1e9)
        self.steps.append((time.time_ns(), self.wall_offset_ns, self.mono_offset_ns))

    def real_wall(self, label_ns: int) -> int:
        """The real wall time of a recorded label. armbridge.daemon.clock.Clock labels host times with the monotonic
        clock offset by one wall reading at start-up, so a wall step never moves a label and a monotonic
        step moves every later one: undo the monotonic offset in effect."""
        ends = [s[0] for s in self.steps[1:]] + [1 << 62]
        for (start, _, off), end in zip(self.steps, ends):
            if start <= label_ns - off < end + 50_000_000:
                return label_ns - off
        return label_ns

    def for_daemon(self):
        try:
            from armbridge.daemon.clock import Clock
        except ImportError:  # base: no armbridge.daemon.clock; Daemon(clock=...) then fails with a TypeError
            return types.SimpleNamespace(mono_ns=self.mono_ns, wall_ns=self.wall_ns)
        return Clock(mono_ns=self.mono_ns, wall_ns=self.wall_ns)


@dataclass
class Recording:
    """A recording in file order: (topic, log_time_ns, dict | bytes) per message."""

    path: Path
    messages: list
    metadata: dict

    def typed(self, topic: str) -> list:
        return [(t, d) for tp, t, d in self.messages if tp == topic]

    def raw(self, topic: str) -> list:
        return [(t, d) for tp, t, d in self.messages if tp == topic]

    def states(self) -> list:
        return [d for _, d in self.typed("/bridge/state")]


def read_recording(path: Path) -> Recording:
    """Every message with the reference reader (`mcap.reader.make_reader`), in file order."""
    msgs = []
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            data = json.loads(message.data) if channel.message_encoding == "json" else bytes(message.data)
            msgs.append((channel.topic, message.log_time, data))
        f.seek(0)
        metadata = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    return Recording(path, msgs, metadata)


@dataclass
class Session:
    relay: Relay
    rec: Recording
    transitions: list            # what the daemon itself says it did: (state, previous, event, reason)
    operator: Operator | None
    clock: SteppedClock | None
    events: dict = field(default_factory=dict)   # action name -> (wall_ns, mono_ns) when it fired
    daemon_log: str = ""
    rc: int | None = None
    summary: object = None

    def arm_requests_wall(self) -> list:
        """Wall times of every arm request on any wire: ARM button rising edges the relay delivered to
        the daemon, arm commands sent on the operator link, and injected COMMAND_LONGs toward the daemon."""
        out = []
        prev = 0
        for f in self.relay.frames("sent", "to_daemon", "ARM_TRANSDUCER"):
            b = f.msg.buttons if f.msg is not None else prev
            if b & ARM and not prev & ARM:
                out.append(f.wall_ns)
            prev = b
        for f in self.relay.frames("sent", "to_daemon", "COMMAND_LONG"):
            if f.msg.command == armlink.MAV_CMD_COMPONENT_ARM_DISARM and f.msg.param1 >= 0.5:
                out.append(f.wall_ns)
        if self.operator is not None:
            out += self.operator.arm_requests
        return sorted(out)


class _Capture(logging.Handler):
    def __init__(self):
        super().__init__(logging.INFO)
        self.lines: list = []

    def emit(self, record):
        self.lines.append(f"{record.levelname} {record.name}: {record.getMessage()}")


_TRANSITION = re.compile(r"(\w+) -> (\w+) \((\w+)\): (.*)$")


def transitions_from_log(text: str) -> list:
    out = []
    for line in text.splitlines():
        m = _TRANSITION.search(line)
        if m and "armbridge.daemon" in line:
            out.append((m.group(2), m.group(1), m.group(3), m.group(4)))
    return out


def run_attack(tmp: Path, *, samples: list | None = None, duration_s: float = DEFAULT_DURATION_S,
               attacks: list | None = None, actions: list | None = None, config_extra: str = "",
               daemon_keys: dict | None = None, sim_extra: list | None = None, operator: bool = False,
               clock: SteppedClock | None = None, daemon_side: str = "pty", process: bool = False,
               seed: int = 1, rate_hz: float = 250.0, config_base: str = CONFIG) -> Session:
    """Run one session under attack. `actions`: [(scenario_s, name, fn(session_parts))]; fn gets a
    namespace with relay, operator, clock, daemon (in-process) or proc (process)."""
    scenario = write_scenario(tmp, samples or DEFAULT)
    cfg_text = daemon_config(config_base, **(daemon_keys or {})) + "\n" + config_extra
    cfg_path = write_config(tmp, base=cfg_text)
    out = tmp / "logs"
    port = free_udp_port() if operator else None
    extra = ["--param", "WD_TIMEOUT_MS=400"] + (sim_extra or [])
    events: dict = {}
    pending = sorted(actions or [], key=lambda a: a[0])
    op = Operator(port) if operator else None
    with SimulatorProcess(scenario=str(scenario), rate_hz=rate_hz, baud=921600, seed=seed, extra=extra) as sim:
        relay = Relay(sim.device, daemon_side=daemon_side, attacks=attacks).start()
        ctx = types.SimpleNamespace(relay=relay, operator=op, clock=clock, daemon=None, proc=None, tmp=tmp)
        err: list = []
        summary = None
        cap = None
        try:
            if process:
                extra_args = ["--duration", str(duration_s)]
                if port:
                    extra_args += ["--operator", f"udp://127.0.0.1:{port}?listen=1"]
                d = DaemonProcess(relay.daemon_url, out, cfg_path, extra_args).start()
                ctx.proc = d
                alive = lambda: d.proc.poll() is None
            else:
                from armbridge.config import load_config
                from armbridge.daemon import Daemon
                cap = _Capture()
                logging.getLogger("armbridge").addHandler(cap)
                logging.getLogger("armbridge").setLevel(logging.INFO)
                kwargs = {"operator_url": f"udp://127.0.0.1:{port}?listen=1" if port else "", "out_dir": out}
                if clock is not None:
                    kwargs["clock"] = clock.for_daemon()
                daemon = Daemon(load_config(cfg_path), [relay.daemon_url], **kwargs)
                ctx.daemon = daemon

                def _run():
                    nonlocal summary
                    try:
                        summary = daemon.run(duration_s=duration_s)
                    except BaseException as e:  # re-raised in the test's thread
                        err.append(e)

                th = threading.Thread(target=_run, name="daemon", daemon=True)
                th.start()
                alive = th.is_alive
            deadline = time.monotonic() + duration_s + 30
            while alive() and time.monotonic() < deadline:
                while pending and relay.scenario_s >= pending[0][0]:
                    _, name, fn = pending.pop(0)
                    events[name] = (time.time_ns(), time.monotonic_ns())
                    fn(ctx)
                time.sleep(0.002)
            if process:
                rc = d.wait(timeout=30)
                log_text = d.log
                trans = transitions_from_log(log_text)
            else:
                th.join(30)
                rc = None
                log_text = "\n".join(cap.lines)
                trans = list(summary.transitions) if summary else []
        finally:
            if cap is not None:
                logging.getLogger("armbridge").removeHandler(cap)
            if ctx.proc is not None:
                ctx.proc.kill()
            relay.stop()
            if op is not None:
                op.close()
    if err:
        raise err[0]
    assert not pending, f"actions never fired (scenario reached {relay.scenario_s:.2f} s): {[p[1] for p in pending]}"
    files = recordings(out)
    assert files, f"no recording; daemon log:\n{log_text[-3000:]}"
    return Session(relay, read_recording(files[0]), trans, op, clock, events, log_text, rc, summary)


def signed_rig(tmp: Path) -> tuple[str, list, bytes]:
    """A rig with MAVLink 2 signing on both ends: (config text to add, simulator args, the key)."""
    key = bytes(range(7, 39))
    path = tmp / "rig.key"
    path.write_bytes(key)
    os.chmod(path, 0o600)
    return (f'[signing]\nkey_file = "{path}"\nallow_unsigned = ["HEARTBEAT"]\n', ["--key-file", str(path)], key)


NO_ARM = [d for d in DEFAULT if not d["buttons"]]   # the default movement without the patient's ARM press


def cli_arm(ctx, port: int | None = None) -> subprocess.Popen:
    """`python -m armbridge.cli arm` (the real operator tool, its own process) toward the daemon's operator
    link; its start time counts as an arm request on the operator wire."""
    from tests.e2e import ARMBRIDGE
    port = port or ctx.operator.addr[1]
    ctx.operator.arm_requests.append(time.time_ns())
    p = subprocess.Popen(ARMBRIDGE + ["arm", "--to", f"udp://127.0.0.1:{port}", "--timeout", "3"],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    ctx.cli = p
    return p


FLOOD_SCRIPT = r"""
import socket, sys, time
port, seconds, rate = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
frames = [bytes.fromhex(h) for h in sys.argv[4:]]
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
t0 = time.monotonic()
end = t0 + seconds
n = 0
while time.monotonic() < end:
    for f in frames:
        try:
            s.sendto(f, ("127.0.0.1", port))
        except OSError:
            pass
        n += 1
    if rate > 0:   # paced: n datagrams by n / rate seconds
        ahead = n / rate - (time.monotonic() - t0)
        if ahead > 0.002:
            time.sleep(ahead)
print(n, flush=True)
"""


def udp_flood(port: int, seconds: float, frames: list[bytes], rate: float = 0.0) -> subprocess.Popen:
    """A separate process sending `frames` round-robin to 127.0.0.1:port as fast as it can (or at `rate`
    datagrams/s) for `seconds` (its own process: a thread would fight the in-process daemon for the GIL,
    which no real attacker does). Prints the number of datagrams sent."""
    import sys
    return subprocess.Popen([sys.executable, "-c", FLOOD_SCRIPT, str(port), str(seconds), str(rate)]
                            + [f.hex() for f in frames],
                            stdout=subprocess.PIPE, text=True)
