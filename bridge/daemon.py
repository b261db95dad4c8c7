"""The bridge daemon: read -> update -> write, one tick per joint-state frame, with the safety state.

    armbridge run --link URL [--link URL] [--config rig.toml] [--operator URL] [--out DIR]

Each ARM_JOINT_STATE frame triggers one synergy step and one ARM_SETPOINT that carries the sequence
number and device time of the state it answers. The set-point is zero unless the safety supervisor is
ACTIVE. Every frame in and out goes to the recorder (raw bytes, host times in ns, the link's read id)
from one place: the recorder is each link's tap (drivers.link.Link.add_tap), registered once per link,
so the link's own HEARTBEATs are recorded like every other frame; plus the typed topics of
logs/README.md. The control loop never waits on disk: the recorder runs in its own process
(bridge.recorder_process); the loop only appends encoded records to a buffer that it hands to a
non-blocking pipe once per loop turn.
"""

from __future__ import annotations

import argparse
import functools
import gc
import json
import logging
import math
import os
import signal
import socket
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from bridge import __version__, topics
from bridge.authority import command_source, trusted
from bridge.clock import Clock
from bridge.config import Config, ConfigError, load_config, to_toml, validate_for_run
from bridge.inputs import InputAssembler
from bridge.monitor import (FRESH, RESTART, DriveGuard, JointPlausibility, PlausibilityLimits, SetpointEcho,
                            StreamFreshness, describe, instant_neutral)
from bridge.safety import Observation, State, Supervisor, Transition
from drivers import armlink
from drivers.dialect import JOINT_SLOTS, dialect_hash
from drivers.link import RateLimitedLog
from drivers.calibration_check import WAITING, CalibrationCheck
from drivers.motor_controller import command_long

log = logging.getLogger("armbridge.daemon")

_ZERO6 = (0.0,) * 6
SUPERVISE_PERIOD_NS = 5_000_000  # between ticks: a silent link is noticed within 5 ms of its deadline
#: Frames taken from a non-control link per loop turn: a flood on one link cannot hold the tick off
#: (what it does not take waits in the OS buffer, where the kernel drops it when full).
OTHER_LINK_FRAMES_PER_TURN = 8
CONTROLLER = (1, 1)
TRANSDUCER = (1, 158)
HOST = (1, 191)
SELECTOR_NAMES = {0: "STOP", 1: "TANGENTIAL", 2: "TRANSLATORY", 3: "FIXED_HAND"}
_FAULT_BITS = {
    armlink.ARM_FAULT_WATCHDOG: "set-point watchdog",
    armlink.ARM_FAULT_ESTOP: "e-stop",
    armlink.ARM_FAULT_FIRMWARE: "firmware fault",
    armlink.ARM_FAULT_ENCODER: "encoder fault",
    armlink.ARM_FAULT_STALL: "joint stalled",
}
_JOINT_FAULT_BITS = {
    armlink.ARM_JOINT_FLAGS_ENCODER_FAULT: "encoder fault",
    armlink.ARM_JOINT_FLAGS_STALLED: "stalled",
}
_CONTROLLER_STATE_NAMES = {getattr(armlink, n): n[len("ARM_CONTROLLER_STATE_"):]
                           for n in dir(armlink) if n.startswith("ARM_CONTROLLER_STATE_") and
                           isinstance(getattr(armlink, n), int) and not n.endswith("_ENUM_END")}


@dataclass
class DaemonSummary:
    """What a run did, for the demo's summary and for tests."""

    duration_s: float = 0.0
    ticks: int = 0
    active_ticks: int = 0
    latency: "LatencyHistogram" = field(default_factory=lambda: LatencyHistogram())
    late_ticks: int = 0
    coalesced_states: int = 0  # joint states skipped because a newer one was already queued
    stale_rejects: dict = field(default_factory=dict)  # stream -> {verdict: count} (bridge.monitor)
    rate_limited: int = 0      # operator commands dropped by the per-link rate limit
    wrist_path_m: float = 0.0
    mode_changes: int = 0
    transitions: list = field(default_factory=list)  # (state, previous, event, reason)
    faults: list = field(default_factory=list)       # reasons
    recording: list = field(default_factory=list)    # paths
    recorder_dropped: int = 0
    recorder_high_water: int = 0
    recorder_error: str | None = None
    final_state: str = ""
    commands_refused: int = 0    # COMMAND_LONGs to the daemon refused (not an operator, source not allowed)
    unsigned_ignored: int = 0    # unsigned frames let through for liveness while signing is on: drove nothing

    def latency_percentiles_us(self) -> tuple[float, float, float]:
        h = self.latency
        return (h.percentile_us(50), h.percentile_us(99), h.max_ns / 1e3 if h.count else math.nan)


class LatencyHistogram:
    """Receive -> send latencies in 1 µs bins up to 50 ms (and an overflow bin): constant memory over a
    run of any length, percentiles exact to the bin (the recording keeps every tick's exact value)."""

    BINS = 50_000

    def __init__(self):
        self.counts = np.zeros(self.BINS + 1, dtype=np.int64)
        self.count = 0
        self.max_ns = 0

    def add(self, latency_ns: int) -> None:
        b = latency_ns // 1000
        self.counts[b if 0 <= b < self.BINS else self.BINS] += 1
        self.count += 1
        if latency_ns > self.max_ns:
            self.max_ns = latency_ns

    def percentile_us(self, p: float) -> float:
        if not self.count:
            return math.nan
        rank = int(math.ceil(p / 100.0 * self.count))
        b = int(np.searchsorted(np.cumsum(self.counts), max(rank, 1)))
        return float(b) + 0.5 if b < self.BINS else self.max_ns / 1e3


class Daemon:
    """Wires links, devices, the synergy level, the supervisor and the recorder."""

    def __init__(self, config: Config, link_urls: list[str], *, operator_url: str = "",
                 record: bool | None = None, out_dir: str | Path | None = None, prefix: str | None = None,
                 rerun: str | None = None, clock: Clock | None = None):
        from bridge import synergy
        from drivers.link import open_link
        from drivers.motor_controller import EncoderCalibration, MotorController
        from drivers.transducer_board import TransducerBoard

        self.config = config
        # every deadline and age on the monotonic clock; the wall clock is read once, as a label
        self.clock = clock or Clock()
        self.syn = synergy
        self.syn_config = config.synergy
        self.syn_state = synergy.SynergyState.initial()
        self.supervisor = Supervisor(config.daemon)
        self.summary = DaemonSummary()
        self._stop = threading.Event()
        self._rotate = threading.Event()

        # the same checks as `run --check-config`, before anything opens
        rec_cfg = config.recording
        self.record = rec_cfg.enabled if record is None else record
        plan = validate_for_run(config, link_urls, operator_url,
                                out_dir=(out_dir or rec_cfg.dir) if self.record else None)
        for w in plan.warnings:
            log.warning("%s", w)
        self._signing = plan.signing
        self.links = {}
        for name, url in plan.links:
            self.links[name] = open_link(url, source_system=HOST[0], source_component=HOST[1],
                                         signing=plan.signing, name=name, clock_ns=self.clock.host_ns)
        self.operator = None
        if plan.operator_url:
            # signed like every other link: commands authenticate by their signature (bridge.authority)
            self.operator = open_link(plan.operator_url, source_system=HOST[0], source_component=HOST[1],
                                      signing=plan.signing, heartbeat=True, name="operator",
                                      clock_ns=self.clock.host_ns)
        self.arm_link = self.links["arm"]
        cal = [EncoderCalibration(**asdict(config.encoders[n])) for n in JOINT_SLOTS]
        dc = config.daemon
        lims = config.synergy.geometry.limits.by_slot()
        self.plausibility = JointPlausibility(PlausibilityLimits(
            pos_lo=tuple(lim.pos_min for lim in lims[:5]), pos_hi=tuple(lim.pos_max for lim in lims[:5]),
            vel_max=tuple(lim.vel_max for lim in lims), position_tolerance_rad=dc.position_tolerance_rad,
            velocity_factor=dc.velocity_tolerance_factor, direction_window_s=dc.direction_window_s,
            direction_min_rad=dc.direction_min_rad), fault_bits=_JOINT_FAULT_BITS)
        fresh = dict(max_jump_s=dc.device_time_jump_s, restart_frames=dc.stream_restart_frames)
        self.fresh_state = StreamFreshness("joint state", persist_s=dc.stale_state_s, **fresh)
        self.fresh_sample = StreamFreshness("transducer", persist_s=dc.stale_transducer_s, **fresh)
        self.drive = DriveGuard(confirm_s=dc.disable_confirm_s)
        self.setpoint_echo = SetpointEcho()
        mapping = config.synergy.mapping
        self._neutral_channels = (mapping.channel_u1, mapping.channel_u2, mapping.channel_u3)
        self._neutral_cals = mapping.channels()
        self._cmd_budget: dict[str, list] = {}  # link -> [tokens, last refill ns]
        self._stale_by_link: dict[str, int] = {}
        self._rate_limited: dict[str, int] = {}
        self.motor = MotorController(self.arm_link, cal, target=CONTROLLER)
        # The controller's own encoder calibration (its ENC_* parameters) is read back and must agree
        # with [encoders] before arming (drivers/calibration_check.py, docs/interfaces.md).
        self.calibration = CalibrationCheck(cal) if config.daemon.check_calibration else None
        self._cal_poll_ns = self._cal_request_ns = self._cal_reconnects = 0
        self._cal_logged: str | None = None
        if self.calibration is None:
            log.warning("[daemon] check_calibration = false: the controller's encoder calibration is NOT "
                        "checked against [encoders]; a joint may move against its command")
        self.board = TransducerBoard(self.arm_link, source=TRANSDUCER)

        self.recorder = None
        if self.record:
            from bridge.recorder import RecorderConfig
            from bridge.recorder_process import FLUSH_PERIOD_NS, ProcessRecorder
            self._flush_period_ns = FLUSH_PERIOD_NS
            self.recorder = ProcessRecorder(
                RecorderConfig(out_dir=Path(out_dir or rec_cfg.dir), prefix=prefix,
                               rotate_bytes=rec_cfg.rotate_bytes, rotate_seconds=rec_cfg.rotate_seconds,
                               queue_size=rec_cfg.queue_size, min_free_bytes=rec_cfg.min_free_bytes,
                               process_priority=rec_cfg.process_priority),
                metadata=self._metadata(),
                attachments={topics.ATTACHMENT_CONFIG: (topics.ATTACHMENT_CONFIG_MEDIA_TYPE,
                                                        to_toml(config).encode())},
                on_error=self._on_recorder_error)
            # one place records every frame of every link: the link itself (its tap sees each accepted
            # frame in and each written frame out, its own HEARTBEATs included); no call site can forget
            for name, link in list(self.links.items()) + ([("operator", self.operator)] if self.operator else []):
                link.add_tap(functools.partial(self.recorder.write_raw, name))
        self._recorder_failed = ""
        self.live_view = None
        if rerun:
            from bridge.liveview import LiveView
            self.live_view = LiveView(rerun, self.syn_config.geometry)

        # per-tick memory
        self._seq = 0
        self.inputs = InputAssembler()
        self._last_cmd = _ZERO6
        self._last_supervise_ns = 0
        self._peers_at_ns = -(1 << 62)
        self._peers_cached = (False, "not started")
        self._last_wrist: np.ndarray | None = None
        self._buttons_prev = 0
        self._stop_held = False
        self._controller_state = None
        self._controller_fault_flags = 0
        self._input_fault = ""
        self._neutral = False
        self._sample_neutral = False   # the latest fresh sample's own values at neutral (no filter)
        self._mode = None
        self._stop_request = ""
        self._last_stats_ns = 0
        self._last_tf_ns = 0
        self._last_out = None
        self._t0_ns = 0
        self._notify = _SdNotify()
        self._cmdlog = RateLimitedLog(log)  # one line per kind of refusal per 5 s: a flood cannot flood the log

    # -- public ----------------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop.set()

    def rotate(self) -> None:
        self._rotate.set()

    def request_arm(self, source: str) -> None:
        """An arm request from `source` (button, command, cli), judged at the next supervision if
        `[daemon] sources` allows it. Callers establish the source; commands get theirs from
        bridge.authority, never from the command itself."""
        if source in self.config.daemon.sources:
            self.supervisor.request_arm(source)
        else:
            log.warning("arm request from %s ignored: source not allowed by [daemon] sources", source)

    def run(self, duration_s: float | None = None) -> DaemonSummary:
        """Run until stop(), a signal, or `duration_s` elapses. Always ends safe and recorded."""
        if hasattr(self.syn, "warmup"):
            self.syn.warmup()
        # other threads (the recorder's status reader, the live view) may want the GIL: a short switch
        # interval bounds how long they can hold the loop off (5 ms by default)
        sys.setswitchinterval(0.0005)
        # everything alive now (modules, config, compiled kernel) never becomes garbage: move it out of
        # the collector's sight so the collections that do run during the loop stay short
        gc.collect()
        gc.freeze()
        opened = []
        try:
            for link in self.links.values():
                link.open()
                opened.append(link)
            if self.operator:
                self.operator.open()
                opened.append(self.operator)
            if self.recorder:
                self.recorder.start()
            self._t0_ns = self.clock.host_ns()
            self._realtime(self.config.daemon.realtime_priority)
            self._notify.send("READY=1", f"STATUS=armbridge {__version__}: {self.supervisor.state.value}")
            self._loop(duration_s)
        finally:
            self._shutdown(opened)
        return self.summary

    @staticmethod
    def _realtime(priority: int) -> None:
        """Run this (the control) thread under SCHED_FIFO at `priority`, as ros2_control's update loop
        does: a frame that arrives while another process holds the CPU is then served at once instead of
        after that process's time slice. SCHED_RESET_ON_FORK: threads and processes started from here
        (the recorder's, the live view's) get normal scheduling. The loop sleeps between frames, and the
        kernel's RT throttling (sched_rt_runtime_us) still bounds it if it ever spun."""
        if priority <= 0:
            return
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0),
                                  os.sched_param(priority))
        except (OSError, AttributeError) as err:
            log.warning("[daemon] realtime_priority = %d: cannot switch the control loop to SCHED_FIFO (%s); "
                        "running with normal scheduling (needs root or CAP_SYS_NICE, e.g. systemd's "
                        "CPUSchedulingPolicy=fifo or AmbientCapabilities=CAP_SYS_NICE)", priority, err)
            return
        log.info("control loop runs SCHED_FIFO, priority %d", priority)

    # -- the loop --------------------------------------------------------------------------------
    def _loop(self, duration_s: float | None) -> None:
        end_ns = None if duration_s is None else self._t0_ns + int(duration_s * 1e9)
        others = [l for n, l in self.links.items() if l is not self.arm_link]
        watchdog_period_ns = self._notify.watchdog_period_ns
        next_watchdog_ns = 0
        arm = self.arm_link
        while not self._stop.is_set():
            rx = arm.recv(timeout=0.005)
            if rx is not None:
                self._handle(rx, "arm")
                # the rest of the same read, but bounded: a flood of frames cannot starve the loop
                for _ in range(4 * OTHER_LINK_FRAMES_PER_TURN):
                    if not arm.pending:
                        break
                    self._handle(arm.recv(timeout=0), "arm")
            # bounded work per turn on every other link (a flood waits in its OS buffer, not in the loop)
            for other in others:
                for _ in range(OTHER_LINK_FRAMES_PER_TURN):
                    if (orx := other.recv(timeout=0)) is None:
                        break
                    self._handle(orx, other.name)
            if self.operator is not None:
                for _ in range(OTHER_LINK_FRAMES_PER_TURN):
                    if (orx := self.operator.recv(timeout=0)) is None:
                        break
                    self._handle_operator(orx)
            now = self.clock.host_ns()
            if self.calibration is not None and now >= self._cal_poll_ns:
                self._poll_calibration(now)
            # supervise even when no state arrives (a silent link must still fault); ticks supervise
            # themselves, so between them at most every SUPERVISE_PERIOD_NS
            if now - self._last_supervise_ns >= SUPERVISE_PERIOD_NS:
                self._supervise()
            if self._rotate.is_set():
                self._rotate.clear()
                if self.recorder:
                    self.recorder.rotate()
            if now - self._last_stats_ns >= self.config.daemon.stats_period_s * 1e9:
                self._last_stats_ns = now
                self._write_stats(now)
            if self.recorder:
                self.recorder.flush(self._flush_period_ns)  # at most one pipe write() per 2 ms
            if watchdog_period_ns and now >= next_watchdog_ns:
                next_watchdog_ns = now + watchdog_period_ns
                self._notify.send("WATCHDOG=1", f"STATUS={self.supervisor.state.value}")
            if end_ns is not None and now >= end_ns:
                break

    def _handle(self, rx, link_name: str) -> None:
        msg = rx.msg
        if not trusted(self._signing is not None, rx.signed):
            # unsigned while signing is on (a HEARTBEAT, allow_unsigned): the link counted it for liveness
            # (is_up); it drives nothing here, e.g. not the controller's enabled state
            self.summary.unsigned_ignored += 1
            return
        mid = msg.get_msgId()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if mid == armlink.MAVLINK_MSG_ID_ARM_JOINT_STATE and src == CONTROLLER:
            verdict = self.fresh_state.judge(msg.seq, msg.time_usec * 1000, rx.t_ns)
            if verdict != FRESH and not self._on_unfresh(self.fresh_state, verdict, msg.seq, rx.t_ns, link_name):
                return
            if link_name == "arm" and self.arm_link.pending and stop_queued(self.arm_link.queued(), self._signing is not None):
                # stop wins: a STOP later in the same read counts before this state's tick
                self._stop_held = True
                self._stop_request = self._stop_request or "patient stop button"
            if link_name == "arm" and self.arm_link.pending and \
                    newer_state_queued(self.arm_link.queued(), self.fresh_state):
                # Several states came in one read (the controller or this loop was held up): act on
                # the newest only, as a servo loop must; the stale ones are recorded raw, and counted.
                self.summary.coalesced_states += 1
                return
            self._tick(rx)
        elif mid == armlink.MAVLINK_MSG_ID_ARM_TRANSDUCER and src == TRANSDUCER:
            self._on_sample(rx, link_name)
        elif mid == armlink.MAVLINK_MSG_ID_ARM_CONTROLLER_STATUS and src == CONTROLLER:
            self._controller_state = msg.state
            self._controller_fault_flags = msg.fault_flags
            self._on_drive_report(msg.state, rx.t_ns)
            if self.calibration is not None:
                self.calibration.on_device_time(msg.time_usec)  # backwards: it rebooted, read again
        elif mid == armlink.MAVLINK_MSG_ID_PARAM_VALUE and src == CONTROLLER and self.calibration is not None:
            self.calibration.on_param_value(msg)
        elif mid == armlink.MAVLINK_MSG_ID_HEARTBEAT and src == CONTROLLER:
            self._on_drive_report(msg.custom_mode, rx.t_ns)
        elif mid == armlink.MAVLINK_MSG_ID_COMMAND_LONG:
            self._handle_command(rx, self.links[link_name])
        elif mid == armlink.MAVLINK_MSG_ID_STATUSTEXT:
            log.info("%s/%s says: %s", *src, msg.text)

    def _on_drive_report(self, state: int, now_ns: int) -> None:
        self.drive.on_report(state == armlink.ARM_CONTROLLER_STATE_ENABLED,
                             _CONTROLLER_STATE_NAMES.get(state, str(state)), now_ns)

    def _on_unfresh(self, stream: StreamFreshness, verdict: str, seq: int, now_ns: int, link_name: str) -> bool:
        """A sample that is not fresh by content: counted and logged, never acted on. A restarted stream
        (RESTART) is acted on, but is a fault while ACTIVE: the device rebooted or someone else speaks for
        it. Returns whether to use the sample."""
        counts = self.summary.stale_rejects.setdefault(stream.name, {})
        counts[verdict] = counts.get(verdict, 0) + 1
        if verdict != RESTART:
            self._stale_by_link[link_name] = self._stale_by_link.get(link_name, 0) + 1
        text = describe(stream.name, verdict, seq, stream.last_seq)
        n = sum(counts.values())
        if n <= 10 or n % 1000 == 0:
            log.warning("%s (%d not fresh so far)", text, n)
        if verdict == RESTART:
            if self.supervisor.state is State.ACTIVE:
                self._fault_now(text)
            return True
        persistent = stream.persistent_s(now_ns)
        if persistent >= stream.persist_s and self.supervisor.state is State.ACTIVE:
            self._fault_now(f"{stream.name}: frames not fresh for {persistent:.2f} s ({text}): a second "
                            "sender with the device's ids, or a relay replaying old frames?")
        return False

    def _handle_operator(self, rx) -> None:
        if not trusted(self._signing is not None, rx.signed):
            self.summary.unsigned_ignored += 1
            return
        if rx.msg.get_msgId() == armlink.MAVLINK_MSG_ID_COMMAND_LONG:
            self._handle_command(rx, self.operator)

    def _command_allowed(self, link_name: str, now_ns: int) -> bool:
        """A token bucket per link: `operator_command_rate_hz` commands per second, as many in a burst."""
        rate = self.config.daemon.operator_command_rate_hz
        b = self._cmd_budget.get(link_name)
        if b is None:
            b = self._cmd_budget[link_name] = [rate, now_ns]
        b[0] = min(rate, b[0] + (now_ns - b[1]) * 1e-9 * rate)
        b[1] = now_ns
        if b[0] >= 1.0:
            b[0] -= 1.0
            return True
        self.summary.rate_limited += 1
        self._rate_limited[link_name] = self._rate_limited.get(link_name, 0) + 1
        return False

    def _handle_command(self, rx, link) -> None:
        """A COMMAND_LONG to the daemon, from a trusted frame (signed when signing is on). Its authority is
        the link it came on and its sender's ids (bridge.authority), never a field it carries. A disarm is
        obeyed from any sender (stop wins; docs/daemon.md says why) and is never rate-limited; an arm
        request only from an operator whose source [daemon] sources allows, within the link's command
        rate. Refusals are counted and logged; the reply goes only on links configured for commands (on a
        device link it would take the set-points' bandwidth), and only within the rate."""
        msg = rx.msg
        if (msg.target_system, msg.target_component) not in (HOST, (HOST[0], 0), (0, 0)):
            return
        sender = (msg.get_srcSystem(), msg.get_srcComponent())
        source, why = command_source(self.config.commands, link.name, sender)
        who = f"{sender[0]}/{sender[1]} on the {link.name} link"
        if msg.command == armlink.MAV_CMD_COMPONENT_ARM_DISARM and msg.param1 != 1.0:
            # 0 disarms; any other value (2, -1, NaN) is no arm request either: stop wins over a malformed one
            self._stop_request = "operator command" if source else f"stop from {who}"
            if not self._command_allowed(link.name, rx.t_ns):
                return
            if source is None:
                self._cmdlog(logging.WARNING, "stop", "disarm from %s obeyed although it may not arm (%s)",
                             who, why)
            result = armlink.MAV_RESULT_ACCEPTED
        elif not self._command_allowed(link.name, rx.t_ns):
            return
        elif msg.command != armlink.MAV_CMD_COMPONENT_ARM_DISARM:
            result = armlink.MAV_RESULT_UNSUPPORTED if source else armlink.MAV_RESULT_DENIED
        elif source in self.config.daemon.sources:
            self.supervisor.request_arm(source)
            result = armlink.MAV_RESULT_ACCEPTED  # accepted for evaluation; /bridge/state tells
        else:
            why = why or f"arm source {source!r} not allowed by [daemon] sources"
            result = armlink.MAV_RESULT_DENIED
        if result == armlink.MAV_RESULT_DENIED:
            self.summary.commands_refused += 1
            self._cmdlog(logging.WARNING, f"refused:{link.name}", "command %d from %s refused: %s",
                         msg.command, who, why)
        if link is self.operator or link.name in self.config.commands.links:
            ack = armlink.MAVLink_command_ack_message(msg.command, result, 0, 0, *sender)
            link.send(ack)

    def _on_sample(self, rx, link_name: str) -> None:
        msg = rx.msg
        s = self.board.decode_sample(msg)
        # stop wins over everything: a STOP bit counts even in a sample that is not fresh
        stop_held = bool(s.buttons & armlink.ARM_BUTTONS_STOP)
        if stop_held:
            self._stop_held = True
            if not self._buttons_prev & armlink.ARM_BUTTONS_STOP:
                self._stop_request = "patient stop button"
        verdict = self.fresh_sample.judge(s.seq, s.time_ns, rx.t_ns)
        if verdict != FRESH and not self._on_unfresh(self.fresh_sample, verdict, s.seq, rx.t_ns, link_name):
            return
        self.inputs.on_sample(s, rx.t_ns)
        self._stop_held = stop_held
        self._sample_neutral = instant_neutral([float(c) for c in s.channels], self._neutral_channels,
                                               self._neutral_cals, self.config.daemon.neutral_tolerance)
        pressed = s.buttons & ~self._buttons_prev
        self._buttons_prev = s.buttons
        if pressed & armlink.ARM_BUTTONS_ARM:
            self.request_arm("button")
            # judged now, on the very sample that carries the press (with its STOP bit, its values)
            self._supervise()

    def _tick(self, rx) -> None:
        js = self.motor.decode_state(rx.msg)
        t_rx = rx.t_ns
        q = js.position_rad[:5]
        qdot = js.velocity_rad_s[:5]
        s4 = js.position_rad[5]
        self._input_fault = (self.plausibility.check(js.position_rad, js.velocity_rad_s, js.flags, js.time_ns,
                                                     self._last_cmd)
                             or self.setpoint_echo.check(js.setpoint_seq, self._seq))

        self._supervise()
        active = self.supervisor.state is State.ACTIVE and self.drive.want is True
        if not active:
            self.plausibility.reset_window()
        sample = self.inputs.sample
        inputs = self.inputs.on_state(self.syn, js, t_rx, active)
        out, self.syn_state = self.syn.step(self.syn_config, self.syn_state, inputs)
        tol = self.config.daemon.neutral_tolerance
        self._neutral = out.signal_valid and all(abs(u) <= tol for u in out.u)
        vel = out.qdot_cmd if active else _ZERO6
        if not all(math.isfinite(v) for v in vel):  # never send a non-finite set-point
            vel = _ZERO6
            self._fault_now("synergy produced a non-finite set-point")
            active = False
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        sent = self.motor.send_setpoints(vel, seq=self._seq, state_seq=js.seq,
                                         state_time_usec=rx.msg.time_usec)
        self._last_cmd = vel
        t_tx = sent.t_ns
        latency = t_tx - t_rx
        sm = self.summary
        sm.ticks += 1
        sm.active_ticks += active
        sm.latency.add(latency)
        late = latency > self.config.daemon.late_deadline_s * 1e9
        sm.late_ticks += late
        mode = out.mode.name if hasattr(out.mode, "name") else str(out.mode)
        if self._mode is not None and mode != self._mode:
            sm.mode_changes += 1
        self._mode = mode
        wrist = None
        if hasattr(self.syn, "forward_kinematics"):
            wrist = self._wrist(q)
            if self._last_wrist is not None:
                sm.wrist_path_m += math.dist(wrist, self._last_wrist)
            self._last_wrist = wrist
        self._last_out = out
        if self.recorder:
            self._record_tick(rx, js, q, qdot, s4, sample, out, vel, active, sent, latency, late, mode)
        if self.live_view is not None:
            self.live_view.offer(t_rx, q, out)

    def _wrist(self, q) -> tuple[float, float, float]:
        """Wrist position (A.1), scalar math: cheaper than the vectorised FK for one sample."""
        g = self.syn_config.geometry
        gs, bs, ge = q[0], q[1], q[3]
        big_r = 2 * g.a + 2 * g.l * math.cos(ge / 2)
        rho = g.a + math.cos(bs) * big_r
        return (math.cos(gs) * rho, math.sin(gs) * rho, -math.sin(bs) * big_r)

    def _controller_fault(self) -> str:
        flags = self._controller_fault_flags
        if self._controller_state in (armlink.ARM_CONTROLLER_STATE_ESTOP, armlink.ARM_CONTROLLER_STATE_FAULT) \
                and not flags:
            return "controller in " + ("ESTOP" if self._controller_state == armlink.ARM_CONTROLLER_STATE_ESTOP
                                       else "FAULT")
        return ", ".join(what for bit, what in _FAULT_BITS.items() if flags & bit)

    def _peers(self, now_ns: int) -> tuple[bool, str]:
        # heartbeats come at 1 Hz against a timeout of seconds: re-evaluated every 20 ms, not per tick
        if now_ns - self._peers_at_ns < 20_000_000:
            return self._peers_cached
        self._peers_at_ns = now_ns
        self._peers_cached = self._peers_now()
        return self._peers_cached

    def _peers_now(self) -> tuple[bool, str]:
        timeout = self.config.daemon.heartbeat_timeout_s
        missing = []
        for who, name in ((CONTROLLER, "motor controller"), (TRANSDUCER, "transducer board")):
            if not any(l.is_up(max_age_s=timeout, peer=who) for l in self.links.values()):
                missing.append(name)
        return (not missing, ("no heartbeat from " + " and ".join(missing)) if missing else "")

    def _supervise(self) -> None:
        # decisions are stamped when they are made (not with the receive time of the frame that caused
        # them): a transition recorded before a set-point that was sent ahead of it would misstate both
        now_ns = self.clock.host_ns()
        self._last_supervise_ns = now_ns
        up, why = self._peers(now_ns)
        self._sync_enable(now_ns)  # drive reports first: the observation sees the confirmed state
        drive = self.drive
        obs = Observation(now_ns=now_ns, peers_up=up, peers_reason=why,
                          state_age_s=self.fresh_state.age_s(now_ns),
                          transducer_age_s=self.fresh_sample.age_s(now_ns),
                          controller_enabled=drive.confirmed_enabled,
                          controller_fault=self._controller_fault(), input_fault=self._input_fault,
                          neutral=self._neutral and self._sample_neutral, stop_request=self._stop_request,
                          stop_held=self._stop_held, drive_disabled=drive.confirmed_disabled,
                          drive_alarm=drive.alarm,
                          calibration=self.calibration.verdict() if self.calibration is not None else "")
        self._stop_request = ""
        for t in self.supervisor.update(obs):
            self._on_transition(t)
        self._sync_enable(now_ns)

    def _poll_calibration(self, now_ns: int) -> None:
        """Every 0.1 s: a reconnected arm link may be a rebooted (or another) controller: read again.
        While not confirmed, ask for the missing ENC_* parameters every 0.5 s. Log each new verdict."""
        cal = self.calibration
        self._cal_poll_ns = now_ns + 100_000_000
        reconnects = self.arm_link.stats.reconnects
        if reconnects != self._cal_reconnects:
            self._cal_reconnects = reconnects
            cal.reset()
        verdict = cal.verdict()
        shown = WAITING if verdict.startswith(WAITING) else verdict
        if shown != self._cal_logged:
            self._cal_logged = shown
            if verdict:
                log.log(logging.INFO if shown == WAITING else logging.WARNING, "%s", verdict)
            else:
                log.info("controller calibration confirmed: its ENC_* parameters agree with [encoders]")
        if verdict and now_ns >= self._cal_request_ns:
            self._cal_request_ns = now_ns + 500_000_000
            for m in cal.requests(CONTROLLER):
                self.arm_link.send(m)

    def _fault_now(self, reason: str) -> None:
        now_ns = self.clock.host_ns()
        for t in self.supervisor.force_fault(reason, now_ns):
            self._on_transition(t)
        self._sync_enable(now_ns)

    def _sync_enable(self, now_ns: int) -> None:
        """Enable/disable commands from bridge.monitor.DriveGuard: disable at start-up and on every disarm
        or fault, repeated until the controller confirms it; disable then enable on arming (a latched
        controller fault is cleared by disable)."""
        for cmd in self.drive.update(self.supervisor.want_enabled, now_ns):
            self._send_command(1.0 if cmd == "enable" else 0.0)

    def _send_command(self, enable: float) -> None:
        """MAV_CMD_COMPONENT_ARM_DISARM to the motor controller (param1 1 enable, 0 disable)."""
        try:
            self.arm_link.send(command_long(armlink.MAV_CMD_COMPONENT_ARM_DISARM, enable, CONTROLLER))
        except Exception as err:  # a command that cannot be sent is logged, not a crash
            log.error("enable=%g command failed: %s", enable, err)

    def _on_transition(self, t: Transition) -> None:
        sm = self.summary
        sm.transitions.append((t.state.value, t.previous.value, t.event, t.reason))
        level = {"fault": logging.WARNING, "arm_refused": logging.WARNING, "alarm": logging.ERROR}.get(
            t.event, logging.INFO)
        log.log(level, "%s -> %s (%s): %s", t.previous.value, t.state.value, t.event, t.reason)
        if t.event == "fault":
            sm.faults.append(t.reason)
        if self.recorder:
            # the reserved lane: a transition is never dropped, whatever the backlog (a flood, a slow disk)
            self.recorder.write("/bridge/state", t.now_ns, {
                "state": t.state.value, "previous": t.previous.value, "event": t.event, "reason": t.reason},
                critical=True)
        self._notify.send(f"STATUS={t.state.value}: {t.reason}")
        if self.operator is not None:  # operator tools see the verdict (STATUSTEXT carries 50 chars)
            sev = armlink.MAV_SEVERITY_WARNING if t.event != "transition" else armlink.MAV_SEVERITY_INFO
            text = f"{t.state.value}: {t.reason}"[:50]
            try:
                self.operator.send(armlink.MAVLink_statustext_message(sev, text.encode()))
            except Exception as err:
                log.debug("operator STATUSTEXT failed: %s", err)

    def _on_recorder_error(self, err: Exception) -> None:
        # called on the recorder's status thread: only flag it; the loop brings the arm to a safe stop
        self._recorder_failed = str(err)
        log.error("recording stopped: %s", err)

    # -- recording -------------------------------------------------------------------------------
    def _record_tick(self, rx, js, q, qdot, s4, sample, out, vel, active, sent, latency, late, mode):
        rec = self.recorder
        t_rx = rx.t_ns
        if self._recorder_failed:
            self._fault_now(f"recording failed: {self._recorder_failed}")
        dev = js.time_ns
        rec.write("/arm/joint_state", t_rx, {
            "seq": js.seq, "t_device": topics.seconds_nanos(dev), "position": list(q), "velocity": list(qdot),
            "s4_position": s4, "s4_velocity": float(js.velocity_rad_s[5]),
            "flags": list(js.flags), "setpoint_seq": js.setpoint_seq}, publish_time_ns=_stamp(dev, t_rx))
        rec.write("/arm/setpoint", sent.t_ns, {
            "seq": self._seq, "state_seq": js.seq, "velocity": list(vel), "zero": not active})
        if sample is not None:
            rec.write("/patient/signals", t_rx, {
                "seq": sample.seq, "t_device": topics.seconds_nanos(sample.time_ns), "raw": list(sample.channels),
                "u": [float(x) for x in out.u], "v_w": float(out.v_w), "phi": float(out.phi),
                "theta": float(out.theta), "buttons": sample.buttons,
                "selector": SELECTOR_NAMES.get(sample.selector, str(sample.selector)),
                "valid": bool(out.signal_valid), "reason": "" if out.signal_valid else out.reason},
                publish_time_ns=_stamp(sample.time_ns, t_rx))
        mem = out.memory or {}
        ref = out.references or {}
        rec.write("/synergy/status", t_rx, {
            "mode": mode,
            "memory": {k: _num(mem.get(k)) for k in ("phi", "theta", "alpha_s", "gamma_w")},
            "references": {k: _num(ref.get(k)) for k in ("alpha_s", "gamma_w")},
            "wrist_velocity": [float(x) for x in out.wrist_velocity], "scale": float(out.scale),
            "limit": out.limit, "reason": out.reason})
        rec.write("/bridge/timing", sent.t_ns, {
            "state_seq": js.seq, "t_rx": topics.seconds_nanos(t_rx), "t_tx": topics.seconds_nanos(sent.t_ns),
            "latency_ns": latency, "late": bool(late)})
        rate = self.config.daemon.tf_rate_hz
        if rate > 0 and t_rx - self._last_tf_ns >= 1e9 / rate:
            self._last_tf_ns = t_rx
            rec.write("/tf", t_rx, _frame_transforms(self.syn, np.asarray(q), self.syn_config.geometry, t_rx))

    def _write_stats(self, now_ns: int) -> None:
        rec = self.recorder
        dropped = rec.stats.dropped if rec else 0
        for name, link in list(self.links.items()) + ([("operator", self.operator)] if self.operator else []):
            st = link.stats
            d = {"link": name, "up": bool(link.is_up()), "bytes_in": st.bytes_in, "bytes_out": st.bytes_out,
                 "frames_in": st.frames_in, "frames_out": st.frames_out, "crc_errors": st.crc_errors,
                 "seq_gaps": st.seq_gaps, "signature_rejects": st.signature_rejects,
                 "reconnects": st.reconnects, "dropped_by_recorder": dropped,
                 "stale_rejects": self._stale_by_link.get(name, 0), "rate_limited": self._rate_limited.get(name, 0),
                 "arrival": st.arrival}
            if rec:
                rec.write("/link/stats", now_ns, d)
        if rec and self._recorder_failed:
            self._fault_now(f"recording failed: {self._recorder_failed}")

    def _metadata(self) -> dict:
        cfg = self.config
        geo = cfg.synergy.geometry
        limits = cfg.synergy.geometry.limits
        return {
            "armbridge": {"version": __version__, "dialect_hash": dialect_hash(),
                          "started_utc": self.clock.utc_label(),
                          "config_toml": to_toml(cfg), "config_source": cfg.source,
                          "calibration": json.dumps(_jsonable(getattr(cfg.synergy, "mapping", None)))},
            "geometry": {"a": repr(float(geo.a)), "l": repr(float(geo.l)),
                         "limits": json.dumps(_jsonable(limits))},
        }

    # -- shutdown --------------------------------------------------------------------------------
    def _shutdown(self, opened) -> None:
        """Zero set-points, disable, close links and the recording. Never raises."""
        self._notify.send("STOPPING=1")
        try:
            if self.arm_link in opened:
                for _ in range(3):
                    self._seq = (self._seq + 1) & 0xFFFFFFFF
                    try:
                        self.motor.send_setpoints(np.zeros(6), seq=self._seq, state_seq=0, state_time_usec=0)
                    except Exception as err:
                        log.warning("zero set-point at shutdown failed: %s", err)
                self._send_command(0.0)
            for t in self.supervisor.disarm("daemon stopping", self.clock.host_ns()):
                self._on_transition(t)
        finally:
            for link in opened:
                try:
                    link.close()
                except Exception as err:
                    log.warning("closing %s: %s", getattr(link, "name", link), err)
            if self.live_view is not None:
                self.live_view.close()
            sm = self.summary
            sm.duration_s = (self.clock.host_ns() - self._t0_ns) / 1e9 if self._t0_ns else 0.0
            sm.final_state = self.supervisor.state.value
            if self.recorder:
                try:
                    self.recorder.close()
                except Exception as err:
                    log.error("closing the recording: %s", err)
                st = self.recorder.stats
                sm.recording = [str(p) for p in st.files]
                sm.recorder_dropped = st.dropped
                sm.recorder_high_water = st.queue_high_water
                sm.recorder_error = st.error


def _stamp(device_ns: int, host_ns: int) -> int:
    """MCAP publish time: the device time when it fits an MCAP timestamp, else the host time (a device
    time of 2**64 ns or more, forged or broken, must not cost the record: the value stays in its JSON)."""
    return device_ns if 0 <= device_ns < 1 << 63 else host_ns


def _num(x):
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _jsonable(obj):
    import dataclasses
    import enum
    if obj is None:
        return None
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return obj.name
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return _num(obj)
    if isinstance(obj, (np.integer, int, bool, str)):
        return obj.item() if isinstance(obj, np.generic) else obj
    return str(obj)


def stop_queued(queued, signing_on: bool) -> bool:
    """True if a trusted transducer sample with the STOP button is among `queued` (the rest of the same
    read)."""
    for q in queued:
        m = q.msg
        if m.get_msgId() == armlink.MAVLINK_MSG_ID_ARM_TRANSDUCER and m.buttons & armlink.ARM_BUTTONS_STOP \
                and (m.get_srcSystem(), m.get_srcComponent()) == TRANSDUCER and trusted(signing_on, q.signed):
            return True
    return False


def newer_state_queued(queued, fresh: StreamFreshness) -> bool:
    """True if a controller ARM_JOINT_STATE that would be fresh (bridge.monitor.StreamFreshness.peek,
    against the state in hand) is among `queued` (frames of the same read, not yet handled): the daemon
    then skips the state in hand. A repeated, older or implausibly "newer" frame queued behind it does
    not count. bridge.replay applies the same rule to a recording."""
    for q in queued:
        m = q.msg
        if m.get_msgId() == armlink.MAVLINK_MSG_ID_ARM_JOINT_STATE and \
                (m.get_srcSystem(), m.get_srcComponent()) == CONTROLLER and \
                fresh.peek(m.seq, m.time_usec * 1000, q.t_ns):
            return True
    return False


def _frame_transforms(syn, q, geometry, t_ns) -> dict:
    """The arm as a foxglove.FrameTransforms chain world -> s1 -> ... -> hand, from forward kinematics
    (one vectorised pass: relative poses of all 7 frames, one quaternion conversion)."""
    pos, rot = syn.frames(q, geometry)
    parent_r = np.concatenate([np.eye(3)[None], rot[:-1]])
    parent_p = np.concatenate([np.zeros((1, 3)), pos[:-1]])
    rel_r = np.einsum("nji,njk->nik", parent_r, rot)          # parent^T @ child
    rel_p = np.einsum("nji,nj->ni", parent_r, pos - parent_p)  # parent^T @ (child - parent)
    quats = syn.rotation_to_quaternion(rel_r).tolist()
    rel_p = rel_p.tolist()
    stamp = {"sec": int(t_ns // 1_000_000_000), "nsec": int(t_ns % 1_000_000_000)}
    names = ("world",) + tuple(syn.FRAME_NAMES)
    return {"transforms": [
        {"timestamp": stamp, "parent_frame_id": names[i], "child_frame_id": names[i + 1],
         "translation": {"x": p[0], "y": p[1], "z": p[2]},
         "rotation": {"x": qq[0], "y": qq[1], "z": qq[2], "w": qq[3]}}
        for i, (p, qq) in enumerate(zip(rel_p, quats))]}


class _SdNotify:
    """sd_notify(3) without a dependency: a datagram to $NOTIFY_SOCKET when systemd gave us one."""

    def __init__(self):
        self.addr = os.environ.get("NOTIFY_SOCKET", "")
        if self.addr.startswith("@"):
            self.addr = "\0" + self.addr[1:]
        usec = os.environ.get("WATCHDOG_USEC", "")
        # ping at half the watchdog period, as sd_watchdog_enabled(3) advises
        self.watchdog_period_ns = int(usec) * 500 if usec.isdigit() and self.addr else 0
        self.sock = None
        if self.addr:
            try:
                self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            except OSError as err:
                log.warning("sd_notify unavailable: %s", err)

    def send(self, *lines: str) -> None:
        if self.sock is None:
            return
        try:
            self.sock.sendto("\n".join(lines).encode(), self.addr)
        except OSError as err:
            log.debug("sd_notify failed: %s", err)


# -- CLI ------------------------------------------------------------------------------------------
def setup_logging(level: str) -> None:
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO), stream=sys.stderr,
                        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s")


def build_parser(prog: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--link", action="append", default=[], metavar="URL",
                    help="link URL (first: motor controller; second: transducer board if separate); "
                         "overrides [links] in the config")
    ap.add_argument("--config", metavar="FILE", help="TOML config (default: built-in simulator defaults)")
    ap.add_argument("--operator", metavar="URL", help="operator command link, e.g. udp://127.0.0.1:14560?listen=1")
    ap.add_argument("--out", metavar="DIR", help="recording folder (default: [recording] dir, logs/)")
    ap.add_argument("--no-record", action="store_true", help="do not record")
    ap.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    ap.add_argument("--rerun", metavar="ADDR", help="stream a decimated live view to a Rerun viewer")
    ap.add_argument("--check-config", action="store_true", help="validate the config and exit")
    ap.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    return ap


def _out_dir(config: Config, args) -> str | None:
    """The recording folder `run` will use, or None when it records nothing."""
    if args.no_record or not config.recording.enabled:
        return None
    return args.out or config.recording.dir


def install_signal_handlers(daemon: Daemon) -> None:
    def _stop(signum, frame):
        log.info("signal %s: stopping", signal.Signals(signum).name)
        daemon.stop()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    if hasattr(signal, "SIGHUP"):
        signal.signal(signal.SIGHUP, lambda s, f: daemon.rotate())


def cli(argv: list[str], prog: str = "armbridge run") -> int:
    args = build_parser(prog).parse_args(argv)
    setup_logging(args.log_level)
    try:
        config = load_config(args.config)
    except ConfigError as err:
        print(f"{prog}: {err}", file=sys.stderr)
        return 2
    urls = args.link or [u for u in (config.links.arm, config.links.transducer) if u]
    operator_url = args.operator or config.links.operator
    if args.check_config:
        # the very checks Daemon() makes before it opens anything (bridge.config.validate_for_run)
        try:
            plan = validate_for_run(config, urls, operator_url, out_dir=_out_dir(config, args))
        except ConfigError as err:
            print(f"{prog}: {err}", file=sys.stderr)
            return 2
        for w in plan.warnings:
            print(f"{config.source}: warning: {w}")
        print(f"{config.source}: OK")
        return 0
    try:
        daemon = Daemon(config, urls, operator_url=operator_url,
                        record=False if args.no_record else None, out_dir=args.out, rerun=args.rerun)
    except Exception as err:  # bad URL, unreadable key file, ...: a clear error, no traceback
        print(f"{prog}: {err}", file=sys.stderr)
        return 2
    install_signal_handlers(daemon)
    from bridge.recorder import RecorderError
    try:
        summary = daemon.run(duration_s=args.duration)
    except RecorderError as err:  # the folder went bad between the check and the start: links are closed
        print(f"{prog}: recording could not start: {err}", file=sys.stderr)
        return 2
    for path in summary.recording:
        print(f"recording: {path}")
    if summary.recording:
        print(f"recorder: {summary.recorder_dropped} dropped, queue high water {summary.recorder_high_water}")
    print(f"ticks: {summary.ticks}, late {summary.late_ticks}, coalesced {summary.coalesced_states} "
          f"(stale joint states skipped: a newer one had arrived in the same read)")
    print(f"commands refused: {summary.commands_refused}, unsigned frames ignored: {summary.unsigned_ignored}")
    return 0
