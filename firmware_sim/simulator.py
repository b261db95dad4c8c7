"""The simulator: motor controller + transducer board behind one paced link, real-time or lockstep.

Outgoing path of every frame: pack (per-component MAVLink sequence) -> link faults (drop, corrupt; only
once streaming) -> added latency (a delay line) -> bounded transmit queue -> token bucket at the line
rate -> transport. When the output exceeds the line rate the queue fills up (at most `tx_queue_s` of line
time) and then NEW frames are dropped and counted in `stats["tx_overflow_frames"]`; a frame already
queued is never cut. Input is read at most at the line rate too (the rest stays in the OS buffer).

Streaming gate: until the host has sent one valid frame (any message with a good CRC) only HEARTBEAT
goes out, at 1 Hz; pyserial flushes its input on open, so anything earlier would be lost. The gate
closes again on a new PTY (reconnect), a new TCP client or a new UDP peer.

Real-time mode: device time follows the monotonic clock; one stream period at a time, the regulator and
plant run REG_HZ/STREAM_HZ internal steps. A real controller never falls behind; this process can (the
OS let something else run). When it wakes more than a period late it does not catch up in a burst of
stale states (which the host would have to skip, and which would be counted against the host): the
periods it slept through run silently (regulators, plant, encoders; no frames) and one state goes out,
device time moving on with the clock. Each such stall is counted (`timing_status()["stalls"]`, and
stats["overruns"] for one longer than 0.2 s), with how late each state went out (`tick_late_us`).

Lockstep mode: device time (integer us) advances one stream period per ARM_SETPOINT received, or after
`lockstep_timeout_s` of wall time without one (so a dead host still sees the watchdog). It stays at 0
until the host is first heard, then the first state frame goes out at t = 0. Output pacing, latency,
heartbeats, status and the scenario all run on device time, input is not paced (the host's own pace is
what drives time), so the same seed and the same host give bit-identical output. While the link is
disconnected (fault), lockstep time advances at the wall-clock pace.
"""

from __future__ import annotations

import logging
import math
import os
import select
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field

from armbridge.drivers import armlink as al
from armbridge.drivers.names import MOTOR_CONTROLLER, TRANSDUCER_BOARD
from armbridge.firmware_sim import controller as ctl
from armbridge.firmware_sim import dynamics as dyn
from armbridge.firmware_sim import signing as sig
from armbridge.firmware_sim import wire
from armbridge.firmware_sim.controller import MotorController
from armbridge.firmware_sim.faults import FaultInjector
from armbridge.firmware_sim.params import ParamTable
from armbridge.firmware_sim.rig import RigProfile, get_rig_profile
from armbridge.firmware_sim.scenarios import Scenario, get_scenario
from armbridge.firmware_sim.scene import Scene
from armbridge.firmware_sim.transducer import TransducerBoard
from armbridge.firmware_sim.transport import TokenBucket, Transport, make_transport

log = logging.getLogger(__name__)

#: Default initial pose q = (gamma_s, beta_s, alpha_s, gamma_e, gamma_w), rad: arm bent (gamma_e = 1.6,
#: far from the straight-arm singularity gamma_e = 0), wrist a little below the shoulder, hand in the
#: arm plane, away from every joint limit.
DEFAULT_POSE = (0.0, 0.3, 0.0, 1.6, 0.0)


@dataclass
class SimConfig:
    """Everything the simulator needs; the fault fields only set the FLT_* parameters' initial values."""

    transport: str = "pty"                 # pty | udp | tcp
    link_path: str | None = None           # pty: stable symlink to the slave, re-created on reconnect
    port: int = 0                          # udp/tcp: 0 = ephemeral
    baud: int = 921600                     # 8N1 line rate; 0 = unpaced
    rate_hz: float = 500.0                 # ARM_JOINT_STATE rate (STREAM_HZ)
    transducer_rate_hz: float | None = None  # ARM_TRANSDUCER rate (TRANS_HZ); None = the state rate
    regulator_hz: float = 1000.0           # internal regulator/plant rate (REG_HZ), 1000..2000
    watchdog_ms: float = 50.0
    lockstep: bool = False
    lockstep_timeout_s: float = 0.2
    lockstep_spin_s: float = 0.0          # lockstep: poll this long for the set-point before sleeping
    seed: int = 0
    scenario: str | Scenario = "demo"      # built-in name, CSV/JSON path, or a Scenario
    initial_pose: tuple[float, ...] = DEFAULT_POSE
    s4_actuated: bool = False
    # the plant behind the regulators: "builtin" (firmware_sim/plant.py, the fast default) or "mujoco"
    # (firmware_sim/mujoco_plant.py, the arm as one multibody; needs the armbridge[mujoco] extra)
    plant: str = "builtin"
    scene: bool | Scene = False            # mujoco: table, cup in the hand, mouth, targets (True: scene.Scene()); contacts reported
    render_dir: str | None = None          # mujoco: offscreen PNG frames into this folder (mujoco_render.py)
    render_fps: float = 10.0               # frames per second of device time
    # the rig's encoders (armbridge.firmware_sim.rig): a built-in name (plain, bench-rig), a TOML file or a RigProfile
    rig_profile: str | RigProfile = "plain"
    # the controller's own calibration where it differs from the rig (a mis-flashed controller):
    # ENC_<CPR|GEAR|SIGN|ZERO>_<slot> -> value (--flash NAME=VALUE)
    flash: dict[str, float] = field(default_factory=dict)
    enc_params: bool = True                # report ENC_* (False: firmware that predates them, --no-enc-params)
    noise_std: float = 0.003               # white noise on u (normalised units)
    tremor_amp: float | None = None        # normalised units; None = the scenario's
    tremor_hz: float | None = None
    tx_queue_s: float = 0.05               # transmit queue bound, seconds of line time
    # a USB-serial adapter between the UART and the host (firmware_sim/usb_serial.py; real time only):
    # None, "ftdi" (held until packet_bytes or the latency timer) or "cdc" (delivered in USB frames)
    adapter: str | None = None
    latency_timer_ms: float = 16.0
    ftdi_packet_bytes: int = 62
    usb_frame_us: float = 1000.0
    # fault switches (initial values of FLT_*)
    drop_rate: float = 0.0
    corrupt_rate: float = 0.0
    latency_ms: float = 0.0
    disconnect_at_s: float = -1.0
    disconnect_for_s: float = 1.0
    enc_stuck: int = -1
    enc_jump: int = -1
    stall_joint: int = -1
    firmware_fault: bool = False
    garbage_bytes: int = 0
    garbage_at_s: float = -1.0             # one-shot burst of garbage_bytes at this device time (s)
    params: dict[str, float] = field(default_factory=dict)  # any parameter by name, applied last
    # (t_s, NAME, value): set parameter NAME at scenario time t_s (s since the first state streamed to
    # the host), as a ground station's PARAM_SET would; turns any fault switch on or off mid-run
    # (--at T:NAME=VALUE)
    schedule: tuple = ()
    # MAVLink 2 signing (firmware_sim/signing.py): with a 32-byte key every frame sent is signed (both
    # components, link_id 0) and every frame received must be correctly signed, except the types named in
    # signing_allow_unsigned (never ARM_SETPOINT, COMMAND_LONG, PARAM_SET). None = no signing.
    signing_key: bytes | None = None
    signing_allow_unsigned: frozenset = sig.DEFAULT_ALLOW_UNSIGNED
    # the simulated patient (armbridge.firmware_sim.patient) instead of the scenario's script: a TrialSpec
    # (its initial_pose replaces initial_pose) and optionally its PatientParams
    patient: object = None
    patient_params: object = None

    def param_overrides(self) -> dict[str, float]:
        p = {
            "STREAM_HZ": self.rate_hz, "REG_HZ": self.regulator_hz, "WD_TIMEOUT_MS": self.watchdog_ms,
            "TRANS_HZ": self.transducer_rate_hz or 0.0,
            "FLT_DROP": self.drop_rate, "FLT_CORRUPT": self.corrupt_rate, "FLT_LATENCY_MS": self.latency_ms,
            "FLT_DISC_T": self.disconnect_at_s, "FLT_DISC_D": self.disconnect_for_s,
            "FLT_ENC_STUCK": self.enc_stuck, "FLT_ENC_JUMP": self.enc_jump, "FLT_STALL": self.stall_joint,
            "FLT_FW": 1.0 if self.firmware_fault else 0.0,
        }
        p.update(self.params)
        return p


def _adapter(cfg: SimConfig):
    """The USB-serial adapter the config names (None: bytes reach the host as the UART pacing writes them)."""
    if cfg.adapter is None:
        return None
    from armbridge.firmware_sim.usb_serial import Adapter
    if cfg.lockstep:
        raise ValueError("a USB-serial adapter (--adapter) needs real-time mode, not --lockstep")
    if cfg.adapter not in ("ftdi", "cdc"):
        raise ValueError(f"unknown USB-serial adapter {cfg.adapter!r} (ftdi, cdc)")
    if not 1.0 <= cfg.latency_timer_ms <= 255.0:  # FTDI's own range
        raise ValueError(f"latency timer must be within 1..255 ms, got {cfg.latency_timer_ms!r}")
    if not 1 <= cfg.ftdi_packet_bytes <= 4096:
        raise ValueError(f"FTDI packet must be within 1..4096 bytes, got {cfg.ftdi_packet_bytes!r}")
    if not 125.0 <= cfg.usb_frame_us <= 10000.0:
        raise ValueError(f"USB frame must be within 125..10000 us, got {cfg.usb_frame_us!r}")
    return Adapter(cfg.adapter, cfg.latency_timer_ms / 1e3, int(cfg.ftdi_packet_bytes), cfg.usb_frame_us / 1e6)


class Simulator:
    def __init__(self, config: SimConfig | None = None):
        self.config = cfg = config or SimConfig()
        if len(cfg.initial_pose) != 5 or not all(math.isfinite(x) for x in cfg.initial_pose):
            raise ValueError(f"initial_pose must be 5 finite angles (rad), got {cfg.initial_pose!r}")
        if not 0.0 <= cfg.lockstep_spin_s <= 0.01:  # NaN fails too
            raise ValueError(f"lockstep_spin_s must be within 0..0.01 s, got {cfg.lockstep_spin_s!r}")
        self.rig = (cfg.rig_profile if isinstance(cfg.rig_profile, RigProfile)
                    else get_rig_profile(cfg.rig_profile)).check()
        flashed = self.rig.with_overrides(cfg.flash)
        self.params = ParamTable(cfg.param_overrides(), calibration=flashed.joints if cfg.enc_params else None)
        self.faults = FaultInjector(self.params, cfg.seed)
        self.scenario = cfg.scenario if isinstance(cfg.scenario, Scenario) else get_scenario(cfg.scenario)
        if cfg.render_dir is not None:
            if cfg.plant != "mujoco":
                raise ValueError("--render needs the MuJoCo plant (--plant mujoco)")
            if not 0.1 <= cfg.render_fps <= 100.0:  # NaN fails too
                raise ValueError(f"render_fps must be within 0.1..100, got {cfg.render_fps!r}")
            from armbridge.firmware_sim import mujoco_render
            mujoco_render.prepare_gl()  # before mujoco is imported
        pose = cfg.initial_pose if cfg.patient is None else tuple(cfg.patient.initial_pose)
        self.controller = MotorController(self.params, self.faults, list(pose),
                                          s4_actuated=cfg.s4_actuated, encoders=self.rig.joints,
                                          calibration=flashed.joints, plant=cfg.plant,
                                          scene=cfg.scene)
        self.frames = None  # mujoco_render.FrameWriter with render_dir
        if cfg.render_dir is not None:
            self.frames = mujoco_render.FrameWriter(self.controller.dynamics, cfg.render_dir, cfg.render_fps)
        if cfg.patient is None:
            self.board = TransducerBoard(self.scenario, cfg.seed, cfg.noise_std, cfg.tremor_amp, cfg.tremor_hz)
        else:
            from armbridge.firmware_sim.patient import PatientBoard
            self.board = PatientBoard(cfg.patient, cfg.seed, self.controller, cfg.patient_params)
        self.transport: Transport = make_transport(cfg.transport, cfg.link_path, cfg.port, _adapter(cfg))
        self._mav_ctl = al.MAVLink(None, *MOTOR_CONTROLLER)
        self._mav_trd = al.MAVLink(None, *TRANSDUCER_BOARD)
        self._parser = wire.parser()  # decodes without a key: self.verifier checks signatures
        self.verifier: sig.SignatureVerifier | None = None
        if cfg.signing_key is not None:
            self.verifier = sig.SignatureVerifier(cfg.signing_key, cfg.signing_allow_unsigned)
            sig.configure_outgoing(self._mav_ctl, cfg.signing_key)
            sig.configure_outgoing(self._mav_trd, cfg.signing_key)
        self.stats: Counter[str] = Counter()
        burst = max(512.0, cfg.baud / 10.0 * 0.005)
        self._out = TokenBucket(cfg.baud, burst)
        self._in = TokenBucket(cfg.baud, burst)
        self._txq: deque[bytes] = deque()
        self._txq_bytes = 0
        self._txq_cap = max(1024, int(cfg.baud / 10.0 * cfg.tx_queue_s)) if cfg.baud > 0 else 1 << 22
        self._delay: deque[tuple[float, bytes]] = deque()
        self._coalesce = cfg.transport != "udp"  # UDP: one frame per datagram
        self._t_us = 0
        self._gate = False
        self._gate_gen = -1
        self._scenario_t0_us: int | None = None
        self._next_hb = 0.0
        self._next_status_us = 0
        self._status_key = None
        self._tick_index = 0
        self._up = False
        self._reconnect_at: float | None = None
        self._garbage_at = cfg.garbage_at_s if cfg.garbage_bytes > 0 else -1.0
        self._schedule = sorted((float(t), str(n), float(v)) for t, n, v in cfg.schedule)
        for _, name, _ in self._schedule:
            if name not in self.params.names():
                raise ValueError(f"--at: unknown parameter {name!r}")
        self._wall0 = 0.0
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        self.on_state = None  # optional callback(msg) for each ARM_JOINT_STATE generated (tests, bench)
        # real time: how late each state went out (µs, 100 µs bins) and the stalls (periods slept through)
        self._late_hist: Counter[int] = Counter()
        self._late_max_us = 0.0
        # how long each turn of the real-time loop worked before it slept (µs, 100 µs bins): a turn that
        # works longer than a period holds the state it stamped, which a host then sees as late
        self._work_hist: Counter[int] = Counter()
        self._work_max_us = 0.0
        self._stalls = 0
        self._stall_periods = 0
        self._stall_max_periods = 0

    # -- public ---------------------------------------------------------------------------------------
    @property
    def device_path(self) -> str:
        return self.transport.device

    @property
    def fault_counts(self) -> dict[str, int]:
        return dict(self.faults.counts)

    @property
    def time_s(self) -> float:
        """Device time, s."""
        return self._t_us / 1e6

    def timing_status(self) -> dict:
        """The loop as this controller saw it: per period whether the answer to the previous state was in
        force (`answers`: armbridge.firmware_sim.controller.AnswerTiming), and the simulator's own lateness: stalls
        (wakes more than a period late; the periods slept through ran silently) and how late each state
        went out after its due time (real time only)."""
        def pct(hist: Counter, p: float):
            n = sum(hist.values())
            if not n:
                return None
            need, acc = p / 100.0 * n, 0
            for b in sorted(hist):
                acc += hist[b]
                if acc >= need:
                    return (b + 1) * 100.0  # upper edge of the bin
            return None

        def figures(hist: Counter, max_us: float, count: str) -> dict:
            return {"p50": pct(hist, 50), "p99": pct(hist, 99), "p999": pct(hist, 99.9), "max": max_us,
                    count: sum(hist.values())}

        return {"answers": self.controller.answers.summary(), "watchdog_trips": self.controller.watchdog_trips,
                "stalls": self._stalls, "stall_periods": self._stall_periods,
                "stall_max_periods": self._stall_max_periods,
                "tick_late_us": figures(self._late_hist, self._late_max_us, "ticks"),
                "work_us": figures(self._work_hist, self._work_max_us, "turns")}

    def open(self) -> str:
        """Open the transport; returns the device (PTY path, symlink, or udp://, tcp:// address)."""
        dyn.warmup()  # before the device exists for a host to open: no compile inside the first period
        if self.config.plant == "mujoco":
            from armbridge.firmware_sim import mujoco_plant
            mujoco_plant.warmup()
        self.transport.open()
        self._up = True
        self._wall0 = time.monotonic()
        return self.device_path

    def start(self) -> str:
        """Open and run the loop in a background thread; returns the device path."""
        if self.config.lockstep_spin_s > 0:
            # a spinning thread would hold the GIL its host thread needs: spin only in a process of its own
            raise ValueError("lockstep_spin_s needs the simulator in its own process (armbridge sim), "
                             "not in a thread")
        if not self._up:
            self.open()
        self._thread = threading.Thread(target=self._run_guarded, name="firmware-sim", daemon=True)
        self._thread.start()
        return self.device_path

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._up:
            self.transport.close()
            self._up = False

    def __enter__(self) -> Simulator:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def run(self) -> None:
        """Run the loop in the calling thread until stop() (the CLI's main loop)."""
        if not self._up:
            self.open()
        if self.config.lockstep:
            self._run_lockstep()
        else:
            self._run_realtime()

    def request_stop(self) -> None:
        self._stop.set()

    # -- loop pieces ----------------------------------------------------------------------------------
    def _run_guarded(self) -> None:
        try:
            self.run()
        except BaseException as err:  # keep it visible to the test/CLI instead of dying silently
            self.error = err
            log.exception("simulator loop died")

    def _now(self) -> float:
        """The clock pacing, latency and timed faults run on: device time in lockstep, else wall time."""
        if self.config.lockstep:
            return self._t_us / 1e6
        return time.monotonic() - self._wall0

    _period_version = -1

    def _period(self) -> tuple[int, float, int]:
        """(period_us, period_s, internal steps per period), cached until a parameter changes."""
        if self.params.version != self._period_version:
            self._period_version = self.params.version
            hz = self.params["STREAM_HZ"]
            period_us = max(1, int(round(1e6 / hz)))
            period_s = period_us / 1e6
            n_sub = max(1, int(round(self.params["REG_HZ"] * period_s)))
            trans_hz = self.params["TRANS_HZ"]
            self._trans_every = 1 if trans_hz <= 0 else max(1, int(round(hz / trans_hz)))
            self._status_us = int(1e6 / self.params["STATUS_HZ"])
            self._period_cache = (period_us, period_s, n_sub)
        return self._period_cache

    def _send(self, mav, msg, faults: bool = True) -> None:
        if self.verifier is not None:
            # pymavlink adds 1 per frame; keep the signing clock at or after wall time (also in lockstep),
            # so the host never sees this stream as a minute in the past after a restart.
            mav.signing.timestamp = max(mav.signing.timestamp, sig.timestamp_now())
        frame = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        self.stats["frames_generated"] += 1
        if not self._up:  # no line: the bytes go nowhere
            self.faults.count("frames_lost_in_disconnect")
            return
        if not self.faults.link_faults:  # the common case, checked once
            self._enqueue(frame)
            return
        if faults and self._gate:
            frame = self.faults.outgoing(frame)
            if frame is None:
                return
        lat = self.faults.latency_s
        if lat > 0.0 and self._gate:
            self._delay.append((self._now() + lat, frame))
            self.faults.count("delayed_frames")
        else:
            self._enqueue(frame)

    def _enqueue(self, frame: bytes) -> None:
        if self._txq_bytes + len(frame) > self._txq_cap:
            self.stats["tx_overflow_frames"] += 1
            if self.stats["tx_overflow_frames"] in (1, 100, 10000):
                log.warning("transmit queue full (line rate exceeded): %d frames dropped",
                            self.stats["tx_overflow_frames"])
            return
        self._txq.append(frame)
        self._txq_bytes += len(frame)

    def _flush(self, now: float) -> float:
        """Write what the line allows; returns seconds until the next frame can go (inf if none)."""
        while self._delay and self._delay[0][0] <= now:
            self._enqueue(self._delay.popleft()[1])
        if not self._up:
            return math.inf
        out, txq = self._out, self._txq
        while txq:
            # Gather the whole frames the line allows now into one write (a PTY write costs ~25 us).
            budget = out.available(now)
            if self._coalesce and self._txq_bytes <= budget:  # the usual case: the whole queue fits
                chunk = b"".join(txq)
                w = self.transport.write(chunk)
                if w == len(chunk):
                    out.take(w)
                    self.stats["tx_bytes"] += w
                    self.stats["tx_frames"] += len(txq)
                    self._txq_bytes = 0
                    txq.clear()
                    break
                if w <= 0:
                    return 0.002  # OS buffer full (host not reading): retry soon
                self._account_partial(w)
                return 0.0005
            n_frames, size = 0, 0
            for f in txq:
                if size + len(f) > budget or (n_frames and not self._coalesce):
                    break
                size += len(f)
                n_frames += 1
            if n_frames == 0:
                return out.wait_for(len(txq[0]), now)
            chunk = bytes(txq[0]) if n_frames == 1 else b"".join(txq[i] for i in range(n_frames))
            w = self.transport.write(chunk)
            if w <= 0:
                return 0.002  # OS buffer full (host not reading): retry soon
            if self._account_partial(w):
                return 0.0005
        if self._delay:
            return max(0.0, self._delay[0][0] - now)
        return math.inf

    def _account_partial(self, w: int) -> bool:
        """Take `w` written bytes off the head of the queue; True if a frame was only partly written."""
        self._out.take(w)
        self.stats["tx_bytes"] += w
        self._txq_bytes -= w
        txq = self._txq
        while w > 0:
            head = txq[0]
            if w >= len(head):
                w -= len(head)
                txq.popleft()
                self.stats["tx_frames"] += 1
            else:
                txq[0] = head[w:]  # a partial write: the rest goes first next time
                return True
        return False

    def _read(self, now: float, paced: bool) -> list:
        if not self._up:
            return []
        n = 4096
        if paced and not self._in.unpaced:
            n = min(n, self._in.available(now))
            if n <= 0:
                return []
        data = self.transport.read(n)
        if not data:
            self._check_gen()
            return []
        if paced:
            self._in.take(len(data))
        return self._ingest(data)

    def _ingest(self, data: bytes) -> list:
        """Decode bytes read from the link: the frames that pass the codec (and the signing policy)."""
        self.stats["rx_bytes"] += len(data)
        self._check_gen()
        try:
            msgs = self._parser.parse_buffer(data) or []
        except Exception as err:  # a codec corner case must not take the firmware down
            self.stats["rx_bad"] += 1
            log.warning("undecodable input (%s): %d bytes discarded", err, len(data))
            self._parser = wire.parser()
            return []
        good = []
        verifier = self.verifier
        for m in msgs:
            if wire.rejected(m):
                self.stats["rx_bad"] += 1
                continue
            if verifier is not None:
                verdict = verifier.check(m.get_msgbuf())
                if verdict != sig.ACCEPTED:
                    self._signature_reject(m, verdict)
                    continue
            self.stats["rx_frames"] += 1
            good.append(m)
        if good and not self._gate:
            self._open_gate(good[0])
        return good

    def _signature_reject(self, m, verdict: str) -> None:
        """Count (and log, sparsely) a frame the signing policy refused; it never reaches the firmware."""
        key = f"sig_rejects_{verdict}"
        self.stats[key] += 1
        t = m.get_type()
        if t == "ARM_SETPOINT":
            self.controller.count_rejected_setpoint()
        n = self.stats[key]
        if n in (1, 10, 100, 1000, 10000) or n % 100000 == 0:
            log.warning("%s from (%d, %d) rejected: %s (%d so far)", t, m.get_srcSystem(),
                        m.get_srcComponent(), verdict.replace("_", " "), n)

    def _check_gen(self) -> None:
        gen = self.transport.peer_generation
        if gen != self._gate_gen:
            self._gate_gen = gen
            if self._gate:
                log.info("new peer: waiting for the host before streaming again")
            self._gate = False

    def _open_gate(self, first) -> None:
        self._gate = True
        self._next_hb = self._t_us / 1e6 if self.config.lockstep else self._now()
        log.info("host heard at t=%.3f s: streaming (first frame %s from %d/%d)", self._t_us / 1e6,
                 first.get_type(), first.get_srcSystem(), first.get_srcComponent())

    def _dispatch(self, msgs: list, lockstep: bool, now_us: int | None = None) -> int:
        """Hand messages to the controller (received at device time now_us, default the current period's);
        in lockstep, advance one period per set-point."""
        advanced = 0
        for m in msgs:
            setpoint = m.get_type() == "ARM_SETPOINT"
            if setpoint:
                self.stats["setpoints"] += 1
            try:
                replies = self.controller.handle(m, self._t_us if now_us is None else now_us)
            except Exception:  # hostile field values: log and count, keep running
                self.stats["rx_rejected"] += 1
                log.exception("message %s rejected", m.get_type())
                replies = []
            for reply in replies:
                self._send(self._mav_ctl, reply)
            self._maybe_status(force=False)
            if lockstep and setpoint:
                self._tick()
                self._flush(self._now())
                advanced += 1
        return advanced

    def _maybe_status(self, force: bool) -> None:
        key = self.controller.status_key()
        if self._gate and (force or key != self._status_key):
            self._status_key = key
            self._send(self._mav_ctl, self.controller.status(self._t_us))

    def _heartbeats(self, now: float) -> None:
        if now >= self._next_hb:
            self._next_hb = max(self._next_hb + 1.0, now - 0.5)
            self._send(self._mav_ctl, self.controller.heartbeat(), faults=False)
            self._send(self._mav_trd, self.board.heartbeat(), faults=False)

    def _timed_faults(self, now_s: float) -> None:
        p, f = self.params, self.faults
        if self._up and 0.0 <= p["FLT_DISC_T"] <= now_s:
            d = p["FLT_DISC_D"]
            p.force("FLT_DISC_T", -1.0)
            lost = len(self._txq) + len(self._delay)
            self._txq.clear()
            self._delay.clear()
            self._txq_bytes = 0
            self.transport.close()
            self._up = False
            self._gate = False
            self._reconnect_at = now_s + d
            f.count("disconnects")
            f.count("frames_lost_in_disconnect", lost)
            log.warning("link disconnected at t=%.3f s for %.3f s", now_s, d)
        if not self._up and self._reconnect_at is not None and now_s >= self._reconnect_at:
            self._reconnect_at = None
            self.transport.open()
            self._up = True
            self._check_gen()
            log.warning("link back at t=%.3f s: %s", now_s, self.device_path)
        n = int(p["FLT_GARBAGE"])
        if n > 0:
            p.force("FLT_GARBAGE", 0.0)
            self._enqueue(f.garbage(n))
        if 0.0 <= self._garbage_at <= now_s:
            self._garbage_at = -1.0
            self._enqueue(f.garbage(self.config.garbage_bytes))

    def _tick(self) -> None:
        """One stream period: regulators + plant, then the period's frames (once streaming)."""
        period_us, period_s, n_sub = self._period()
        self._t_us += period_us
        t_us = self._t_us
        c = self.controller
        c.advance(t_us, period_s, n_sub)
        if self.frames is not None:
            self.frames.maybe_write(t_us)
        self.stats["ticks"] += 1
        self._tick_index += 1
        if not self._gate:
            c.encoders.sample(c.plant.q, period_s)  # keep the velocity estimate current
            return
        state = c.joint_state(t_us, period_s)
        self._send(self._mav_ctl, state)
        if self.on_state is not None:
            self.on_state(state)
        if self._scenario_t0_us is None:
            # scenario time 0 is the first state streamed to the host, not the moment it was heard: a
            # stall between the two (this process held up) must not run the patient's script ahead
            self._scenario_t0_us = t_us
        if self._schedule:
            t_sched = (t_us - (self._scenario_t0_us or 0)) / 1e6
            while self._schedule and self._schedule[0][0] <= t_sched:
                _, name, value = self._schedule.pop(0)
                self.params.set(name, value)
                self.faults.count("scheduled_param_sets")
                log.warning("t=%.3f s (scenario): %s = %g (scheduled)", t_sched, name, value)
        if self._tick_index % self._trans_every == 0:
            t_scn = (t_us - (self._scenario_t0_us or 0)) / 1e6
            self._send(self._mav_trd, self.board.sample(t_scn, t_us))
        # A parameter list is trickled only while the transmit queue has room: like firmware, it waits
        # for the line instead of losing a PARAM_VALUE to the overflow (the stream frames come first).
        for pv in c.pending_params(0 if self._txq_bytes > self._txq_cap // 2 else ctl.PARAMS_PER_PERIOD):
            self._send(self._mav_ctl, pv)
        if t_us >= self._next_status_us:
            self._next_status_us = t_us + self._status_us
            self._maybe_status(force=True)
        else:
            self._maybe_status(force=False)
        if self.config.lockstep:
            self._heartbeats(t_us / 1e6)

    # -- real time ------------------------------------------------------------------------------------
    def _run_realtime(self) -> None:
        self._pump = getattr(self.transport, "pump", None)  # a USB-serial adapter's release (usb_serial)
        self._wall0 = time.monotonic()
        self._ready.set()
        while not self._stop.is_set():
            now = self._now()
            woke = time.perf_counter()
            self._timed_faults(now)
            period_us, period_s, n_sub = self._period()
            missed = int((now - self._t_us / 1e6) / period_s) - 1  # periods slept through, beyond the due one
            streaming = self._gate  # a stall counts only if the host was already waiting for states
            msgs = self._read(now, paced=True)
            if msgs:
                # after a stall, what the host sent meanwhile counts as received now: the stall is this
                # process's, not the host's, so it must not run the watchdog down
                self._dispatch(msgs, lockstep=False,
                               now_us=self._t_us + missed * period_us if missed > 0 else None)
            if missed > 0:
                self._stall(missed, period_us, period_s, n_sub, streaming)
            due = (self._t_us + period_us) / 1e6
            if now >= due:
                if self._gate:
                    late_us = (now - due) * 1e6
                    self._late_hist[int(late_us // 100)] += 1
                    if late_us > self._late_max_us:
                        self._late_max_us = late_us
                self._tick()
            self._heartbeats(now)
            wait_tx = self._flush(now)
            if self._pump is not None and self._up:
                wait_tx = min(wait_tx, self._pump())  # the adapter's next release
            wait = min((self._t_us + period_us) / 1e6 - now, wait_tx, 0.05)
            fds = self.transport.fds() if self._up else []
            if fds and not self._in.unpaced and self._in.available(now) < 64:
                fds = []
                wait = min(wait, self._in.wait_for(64, now))
            if self._gate:  # streaming: a host is waiting for the states
                work_us = (time.perf_counter() - woke) * 1e6
                self._work_hist[int(work_us // 100)] += 1
                if work_us > self._work_max_us:
                    self._work_max_us = work_us
            if wait > 0:
                if fds:
                    select.select(fds, [], [], wait)
                else:
                    time.sleep(wait)

    def _stall(self, missed: int, period_us: int, period_s: float, n_sub: int, streaming: bool) -> None:
        """Woken `missed` periods after the due one: run them silently (no burst of stale states)."""
        if missed * period_s > 0.2:
            self.stats["overruns"] += 1
        if streaming:  # counted while streaming: before the host is heard nobody waits for a state
            self._stalls += 1
            self._stall_periods += missed
            self._stall_max_periods = max(self._stall_max_periods, missed)
        if streaming and (self._stalls in (1, 10, 100, 1000) or self._stalls % 10000 == 0):
            log.warning("simulator held up: %d period(s) skipped instead of sent in a burst (%d stalls so "
                        "far, longest %d periods; run it with --realtime-priority)", missed, self._stalls,
                        self._stall_max_periods)
        c = self.controller
        for _ in range(missed):
            self._t_us += period_us
            c.silent_period(self._t_us, period_s, n_sub)
            self.stats["ticks"] += 1
            self.stats["silent_periods"] += 1
            self._tick_index += 1

    # -- lockstep -------------------------------------------------------------------------------------
    def _run_lockstep(self) -> None:
        self._ready.set()
        self._wall_hb = time.monotonic()
        self._last_advance = time.monotonic()
        while not self._stop.is_set():
            self._lockstep_once()

    def _lockstep_once(self) -> None:
        """One pass of the lockstep loop: wait (at most 50 ms) for input, act on it."""
        self._timed_faults(self._now())
        if not self._up:  # disconnected: device time runs at the wall-clock pace
            _, period_s, _ = self._period()
            time.sleep(period_s)
            self._tick()
            self._last_advance = time.monotonic()
            return
        if not self._gate:
            w = time.monotonic()
            if w >= self._wall_hb:
                self._wall_hb = w + 1.0
                self._send(self._mav_ctl, self.controller.heartbeat(), faults=False)
                self._send(self._mav_trd, self.board.heartbeat(), faults=False)
            self._flush(self._now())
            fds = self.transport.fds()
            if fds:
                select.select(fds, [], [], 0.05)
            msgs = self._read(self._now(), paced=False)
            if self._gate:  # the host is there: first state frame at the current device time
                self._first_frame()
                self._last_advance = time.monotonic()
            if msgs and self._dispatch(msgs, lockstep=True):
                self._last_advance = time.monotonic()
            self._flush(self._now())  # replies (acks, params) go out now, not with the next tick
            return
        timeout = self._last_advance + self.config.lockstep_timeout_s - time.monotonic()
        if timeout > 0:
            msgs = self._spin(self.config.lockstep_spin_s) if self.config.lockstep_spin_s > 0 else None
            if msgs is None:
                # Waits are capped so stop() is honoured promptly whatever the lockstep timeout.
                fds = self.transport.fds()
                wait = min(timeout, 0.05)
                r = select.select(fds, [], [], wait)[0] if fds else time.sleep(wait)
                if not r:
                    return
                msgs = self._read(self._now(), paced=False)
            if msgs and self._dispatch(msgs, lockstep=True):
                self._last_advance = time.monotonic()
            self._flush(self._now())
            return
        self.stats["lockstep_timeouts"] += 1
        self._tick()
        self._flush(self._now())
        self._last_advance = time.monotonic()

    def _spin(self, spin_s: float) -> list | None:
        """Poll the link without sleeping for up to spin_s (a host answering within that is served
        without two scheduler wake-ups per period); the frames read, or None to go and wait in select."""
        read, clock, yield_cpu = self.transport.read, time.perf_counter, os.sched_yield
        t_end = clock() + spin_s
        while True:
            data = read(4096)
            if data:
                return self._ingest(data)
            if clock() >= t_end:
                return None
            yield_cpu()  # a polite spin: whatever else is runnable (the host, a kworker) goes first

    def _first_frame(self) -> None:
        c = self.controller
        _, period_s, _ = self._period()
        if self._scenario_t0_us is None:
            self._scenario_t0_us = self._t_us
        state = c.joint_state(self._t_us, period_s)
        self._send(self._mav_ctl, state)
        if self.on_state is not None:
            self.on_state(state)
        self._send(self._mav_trd, self.board.sample(0.0, self._t_us))
        self._maybe_status(force=True)
        self._flush(self._now())
