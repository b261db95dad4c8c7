"""The running daemon's wiring and loop: class Daemon.

Daemon opens the links, wires the devices (motor controller, transducer board), the synergy level, the
safety supervisor and the recorder, and runs the loop: read -> supervise -> step -> set-point ->
record, one tick per ARM_JOINT_STATE (docs/daemon.md "One tick"). Every rule it applies lives in its
own module beside it (safety, monitor, authority, inputs); the messages it records are built by
armbridge.publish; `armbridge run` is armbridge.daemon.cli.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from armbridge import __version__, publish, topics
from armbridge.config import Config, validate_for_run
from armbridge.daemon import scheduling
from armbridge.daemon.authority import command_source, trusted
from armbridge.daemon.clock import Clock
from armbridge.daemon.inputs import InputAssembler
from armbridge.recorder import Sink
from armbridge.daemon.monitor import (FRESH, RESTART, DriveGuard, JointPlausibility, PlausibilityLimits,
                                   SetpointEcho, StreamFreshness, describe, instant_neutral)
from armbridge.daemon.operator import host_heartbeat
from armbridge.daemon.safety import Observation, State, Supervisor, Transition
from armbridge.daemon.summary import DaemonSummary
from armbridge.daemon.systemd import SdNotify
from armbridge.drivers import armlink
from armbridge.drivers.dialect import JOINT_SLOTS
from armbridge.drivers.link import RateLimitedLog
from armbridge.drivers.calibration_check import WAITING, CalibrationCheck
from armbridge.drivers.motor_controller import command_long
from armbridge.drivers.names import HOST, MOTOR_CONTROLLER as CONTROLLER, TRANSDUCER_BOARD as TRANSDUCER

log = logging.getLogger("armbridge.daemon")

_ZERO6 = (0.0,) * 6
SUPERVISE_PERIOD_NS = 5_000_000  # between ticks: a silent link is noticed within 5 ms of its deadline
#: Frames taken from a non-control link per loop turn: a flood on one link cannot hold the tick off
#: (what it does not take waits in the OS buffer, where the kernel drops it when full).
OTHER_LINK_FRAMES_PER_TURN = 8
#: after the shutdown disable: read the controller's answer (its ACK, the states still on the way) for at
#: most this long, so the recording ends with the arm seen disabled and holds every frame that reached
#: the host before it went (read only: nothing in it is acted on)
SHUTDOWN_DRAIN_S = 0.1
_FAULT_BITS = {
    armlink.ARM_FAULT_WATCHDOG: "set-point watchdog",
    armlink.ARM_FAULT_ESTOP: "e-stop",
    armlink.ARM_FAULT_FIRMWARE: "firmware fault",
    armlink.ARM_FAULT_ENCODER: "encoder fault",
    armlink.ARM_FAULT_STALL: "joint stalled",
    armlink.ARM_FAULT_SETPOINT_REJECTED: "set-point rejected by the controller",
    armlink.ARM_FAULT_CONTACT: "contact with the environment",
}
_JOINT_FAULT_BITS = {
    armlink.ARM_JOINT_FLAGS_ENCODER_FAULT: "encoder fault",
    armlink.ARM_JOINT_FLAGS_STALLED: "stalled",
    armlink.ARM_JOINT_FLAGS_CONTACT: "contact",
}
#: joint flags that describe a healthy joint (or one the controller already stops by itself, which its
#: status fault bit reports): not faults of their own. tests/test_daemon_safety.py checks that every flag
#: of the dialect is in exactly one of the two maps, so a new bit cannot be ignored by omission.
_JOINT_STATUS_BITS = {
    armlink.ARM_JOINT_FLAGS_ENABLED: "enabled",
    armlink.ARM_JOINT_FLAGS_LIMIT_LOW: "at its low limit",
    armlink.ARM_JOINT_FLAGS_LIMIT_HIGH: "at its high limit",
    armlink.ARM_JOINT_FLAGS_TORQUE_SATURATED: "torque saturated",
    armlink.ARM_JOINT_FLAGS_WATCHDOG: "watchdog stop (ARM_FAULT_WATCHDOG faults)",
}
_CONTROLLER_STATE_NAMES = {getattr(armlink, n): n[len("ARM_CONTROLLER_STATE_"):]
                           for n in dir(armlink) if n.startswith("ARM_CONTROLLER_STATE_") and
                           isinstance(getattr(armlink, n), int) and not n.endswith("_ENUM_END")}


def _is_stop(msg) -> bool:
    """A command that asks the rig to stop: ARM_DISARM with any param1 but exactly 1 (arm), or
    DO_FLIGHTTERMINATION with param1 set (NaN included)."""
    if msg.command == armlink.MAV_CMD_COMPONENT_ARM_DISARM:
        return msg.param1 != 1.0
    if msg.command == armlink.MAV_CMD_DO_FLIGHTTERMINATION:
        return not msg.param1 < 0.5
    return False


class Daemon:
    """Wires links, devices, the synergy level, the supervisor and the recorder."""

    def __init__(self, config: Config, link_urls: list[str], *, operator_url: str = "",
                 record: bool | None = None, out_dir: str | Path | None = None, prefix: str | None = None,
                 rerun: str | None = None, clock: Clock | None = None, foxglove: str | None = None,
                 foxglove_rate_hz: float = 30.0, metadata: dict[str, dict[str, str]] | None = None,
                 scene: dict | None = None, recorder: str = "process"):
        from armbridge import synergy
        from armbridge.drivers.link import open_link
        from armbridge.drivers.motor_controller import EncoderCalibration, MotorController
        from armbridge.drivers.transducer_board import TransducerBoard

        self.config = config
        # every deadline and age on the monotonic clock; the wall clock is read once, as a label
        self.clock = clock or Clock()
        self.syn = synergy
        self.syn_config = config.synergy
        self.syn_state = synergy.SynergyState.initial()
        self.scheme_state = synergy.SchemeState.initial()
        self._scheme_request: str | None = None
        self.scheme_changes: list[tuple[str, bool, str]] = []  # (scheme, applied, why), in order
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
                                         signing=plan.signing, name=name, clock_ns=self.clock.host_ns,
                                         heartbeat=self._heartbeat)
        self.operator = None
        if plan.operator_url:
            # signed like every other link: commands authenticate by their signature (armbridge.daemon.authority)
            self.operator = open_link(plan.operator_url, source_system=HOST[0], source_component=HOST[1],
                                      signing=plan.signing, heartbeat=self._heartbeat, name="operator",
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
        fresh = dict(max_jump_s=dc.device_time_jump_s, restart_frames=dc.stream_restart_frames,
                     drift_ppm=dc.device_clock_drift_ppm)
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

        # the scene the simulator runs (armbridge.firmware_sim.scene.Scene.to_dict), handed over by whoever
        # started it (armbridge evaluate --scene): recorded as /scene, its metadata record and /scene/cup
        self.scene = scene
        if scene is not None:
            metadata = {**(metadata or {}), topics.METADATA_SCENE: {"scene": json.dumps(scene)}}
        self.recorder: Sink | None = None
        self._flush_period_ns = 0
        if self.record:
            from armbridge.recorder import FLUSH_PERIOD_NS, ProcessRecorder, RecorderConfig, ThreadRecorder
            if recorder not in ("process", "thread"):
                raise ValueError(f"recorder must be 'process' or 'thread', got {recorder!r}")
            self._flush_period_ns = FLUSH_PERIOD_NS
            # "thread" (armbridge evaluate, lockstep): no child process to start per run; the writing then
            # shares the loop's GIL, which only a real-time run must avoid
            self.recorder = (ProcessRecorder if recorder == "process" else ThreadRecorder)(
                RecorderConfig(out_dir=Path(out_dir or rec_cfg.dir), prefix=prefix,
                               rotate_bytes=rec_cfg.rotate_bytes, rotate_seconds=rec_cfg.rotate_seconds,
                               queue_size=rec_cfg.queue_size, min_free_bytes=rec_cfg.min_free_bytes,
                               process_priority="idle" if rec_cfg.process_priority == "auto"
                               else rec_cfg.process_priority),  # auto: decided in run()
                # `metadata`: further records the caller adds (armbridge evaluate: the trial it runs)
                metadata={**publish.metadata(config, self.clock.utc_label()), **(metadata or {})},
                attachments=publish.attachments(config),
                on_error=self._on_recorder_error)
            # one place records every frame of every link: the link itself (its tap sees each accepted
            # frame in and each written frame out, its own HEARTBEATs included); no call site can forget
            for name, link in list(self.links.items()) + ([("operator", self.operator)] if self.operator else []):
                link.add_tap(self.recorder.tap(name))
        self._recorder_failed = ""
        self._operator_drops = 0   # datagrams the OS dropped on the operator link, as last seen
        self.live_view = None
        if rerun:
            from armbridge.liveview import LiveView
            self.live_view = LiveView(rerun, self.syn_config.geometry)
        if foxglove:
            # one hook: every typed topic the loop records also reaches the live server's bounded feed
            # (armbridge.live: one deque append per message, served from its own thread)
            from armbridge.live.feed import Tee
            from armbridge.live.foxglove_server import FoxgloveLive
            self.recorder = Tee(self.recorder, FoxgloveLive(foxglove, rate_hz=foxglove_rate_hz))

        # per-tick memory
        self._seq = 0
        self.inputs = InputAssembler()
        self._last_cmd = _ZERO6
        self._last_supervise_ns = 0
        self._peers_at_ns = -(1 << 62)
        self._peers_cached = (False, "not started")
        self._last_wrist: tuple[float, float, float] | None = None
        self._buttons_prev = 0
        self._stop_held = False
        self._controller_state = None
        self._controller_fault_flags = 0
        self._input_fault = ""
        self._neutral = False
        self._sample_neutral = False   # the latest fresh sample's own values at neutral (no filter)
        self._mode = None
        self._stop_request = ""
        self._arm_acks: list = []  # (link, command, sender) of arm requests awaiting their verdict
        self._last_stats_ns = 0
        self._last_tf_ns = -(1 << 62)  # device time (ns) of the last /tf: the first state writes one
        self._scene_written = False
        self._last_out = None
        self._t0_ns = 0
        self._notify = SdNotify()
        self._cmdlog = RateLimitedLog(log)  # one line per kind of refusal per 5 s: a flood cannot flood the log

    # -- public ----------------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop.set()

    def rotate(self) -> None:
        self._rotate.set()

    def request_arm(self, source: str) -> None:
        """An arm request from `source` (button, command, cli), judged at the next supervision if
        `[daemon] sources` allows it. Callers establish the source; commands get theirs from
        armbridge.daemon.authority, never from the command itself."""
        if source in self.config.daemon.sources:
            self.supervisor.request_arm(source)
        else:
            log.warning("arm request from %s ignored: source not allowed by [daemon] sources", source)

    def request_scheme(self, scheme: str) -> None:
        """Switch the control scheme (`[synergy] scheme`: armbridge.synergy.schemes) at the next tick, if the
        daemon is DISARMED then; otherwise the request is refused (logged, in `scheme_changes`): what
        the signals mean never changes under a patient who is moving the arm, nor under a FAULT that a
        re-arm would leave straight into ACTIVE. ValueError for an unknown scheme."""
        if scheme not in self.syn.SCHEMES:
            raise ValueError(f"unknown scheme {scheme!r} (choose from {', '.join(self.syn.SCHEMES)})")
        self._scheme_request = scheme

    def _apply_scheme_request(self) -> None:
        # on the control thread, at a tick: the state it is judged in is the state the next step runs in
        scheme, self._scheme_request = self._scheme_request, None
        state = self.supervisor.state
        if state is not State.DISARMED:
            why = f"refused: {state.value} (the scheme changes only while DISARMED)"
            log.warning("scheme change to %s %s", scheme, why)
            self.scheme_changes.append((scheme, False, why))
            return
        from dataclasses import replace
        self.syn_config = replace(self.syn_config, scheme=scheme)
        self.syn_state = self.syn.SynergyState.initial()
        self.scheme_state = self.syn.SchemeState.initial()
        log.info("control scheme: %s", scheme)
        self.scheme_changes.append((scheme, True, "applied while DISARMED"))

    def run(self, duration_s: float | None = None) -> DaemonSummary:
        """Run until stop(), a signal, or `duration_s` elapses. Always ends safe and recorded."""
        self.syn.warmup()
        scheduling.quiet_interpreter()
        opened = []
        sched = None
        try:
            for link in self.links.values():
                link.open()
                opened.append(link)
            if self.operator:
                self.operator.open()
                opened.append(self.operator)
            dc = self.config.daemon
            sched = scheduling.realtime(dc.realtime_priority, lock_memory=dc.lock_memory, cpus=dc.cpus)
            if self.recorder:
                if self.config.recording.process_priority == "auto":
                    # a SCHED_FIFO loop cannot be held off by the recorder, which must then keep up under
                    # a CPU load (SCHED_IDLE gets no CPU on a busy machine: its backlog fills, it drops)
                    self.recorder.config.process_priority = "normal" if sched.priority else "idle"
                if sched.cpus is not None and not self.recorder.config.cpus:
                    # started from the pinned control thread, the recorder would inherit its CPUs and
                    # compress its chunks beside the loop: it gets the others
                    self.recorder.config.cpus = scheduling.other_cpus(sched)
                self.recorder.start()
            self._t0_ns = self.clock.host_ns()
            self._notify.send("READY=1", f"STATUS=armbridge {__version__}: {self.supervisor.state.value}")
            self._loop(duration_s)
        finally:
            self._shutdown(opened)
            if sched is not None:
                scheduling.restore(sched)  # the thread outlives the loop (a test, an embedding process)
        return self.summary

    # -- the loop --------------------------------------------------------------------------------
    def _loop(self, duration_s: float | None) -> None:
        end_ns = None if duration_s is None else self._t0_ns + int(duration_s * 1e9)
        others = [l for n, l in self.links.items() if l is not self.arm_link]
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
                if getattr(self.operator, "os_drops", 0) != self._operator_drops:
                    self._on_operator_drops(self.operator.os_drops)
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
            self._notify.watchdog(now, self.supervisor.state.value)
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

    def _heartbeat(self):
        """The HEARTBEAT every link of the daemon sends once a second: its safety state (ARM_HOST_STATE),
        read by whichever thread sends it (one enum attribute)."""
        return host_heartbeat(self.supervisor.state.value)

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
        mid = rx.msg.get_msgId()
        if mid in (armlink.MAVLINK_MSG_ID_COMMAND_LONG, armlink.MAVLINK_MSG_ID_COMMAND_INT):
            self._handle_command(rx, self.operator)
        elif mid == armlink.MAVLINK_MSG_ID_SET_MODE and not rx.msg.base_mode & armlink.MAV_MODE_FLAG_SAFETY_ARMED:
            # a ground station's mode change that clears the armed flag: a disarm, whatever it is addressed to
            self._operator_stop(rx, self.operator, armlink.MAVLINK_MSG_ID_SET_MODE, "SET_MODE without the armed flag",
                                armlink.MAV_RESULT_ACCEPTED)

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
        the link it came on and its sender's ids (armbridge.daemon.authority), never a field it carries. A disarm is
        obeyed from any sender (stop wins; docs/daemon.md says why) and is never rate-limited; an arm
        request only from an operator whose source [daemon] sources allows, within the link's command
        rate. Refusals are counted and logged; the reply goes only on links configured for commands (on a
        device link it would take the set-points' bandwidth), and only within the rate."""
        msg = rx.msg
        stop = _is_stop(msg)
        if (msg.target_system, msg.target_component) not in (HOST, (HOST[0], 0), (0, 0)) and not (
                stop and link is self.operator):
            return   # on the operator link a stop is obeyed whatever it is addressed to (stop wins)
        if stop:
            exact = msg.command == armlink.MAV_CMD_DO_FLIGHTTERMINATION or msg.param1 == 0.0
            # 0 disarms; any other value (2, -1, 1.0000001, NaN) is no arm request either: stop wins over a
            # malformed one, and its ACK is DENIED, so that a tool that meant to arm does not read "armed"
            self._operator_stop(rx, link, msg.command, "disarm" if exact else f"ARM_DISARM param1 {msg.param1!r}",
                                armlink.MAV_RESULT_ACCEPTED if exact else armlink.MAV_RESULT_DENIED)
            return
        sender = (msg.get_srcSystem(), msg.get_srcComponent())
        source, why = command_source(self.config.commands, link.name, sender)
        who = f"{sender[0]}/{sender[1]} on the {link.name} link"
        if not self._command_allowed(link.name, rx.t_ns):
            return
        elif msg.command != armlink.MAV_CMD_COMPONENT_ARM_DISARM:
            result = armlink.MAV_RESULT_UNSUPPORTED if source else armlink.MAV_RESULT_DENIED
        elif source in self.config.daemon.sources:
            self.supervisor.request_arm(source)
            # the ACK carries the verdict: sent by _supervise once the request has been judged, so a tool
            # never reads ACCEPTED for an arm the daemon then refuses (a stop in the same observation wins)
            if link is self.operator or link.name in self.config.commands.links:
                self._arm_acks.append((link, msg.command, sender))
            return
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

    def _operator_stop(self, rx, link, command: int, what: str, result: int) -> None:
        """A stop request (a disarm in any form a ground station sends it): obeyed from any sender and never
        rate-limited (stop wins; docs/daemon.md says why); only its ACK is within the link's command rate."""
        msg = rx.msg
        sender = (msg.get_srcSystem(), msg.get_srcComponent())
        source, why = command_source(self.config.commands, link.name, sender)
        who = f"{sender[0]}/{sender[1]} on the {link.name} link"
        self._stop_request = "operator command" if source else f"stop from {who}"
        if not self._command_allowed(link.name, rx.t_ns):
            return
        if source is None:
            self._cmdlog(logging.WARNING, "stop", "%s from %s obeyed although it may not arm (%s)", what, who, why)
        elif result != armlink.MAV_RESULT_ACCEPTED:
            self._cmdlog(logging.WARNING, "stop", "%s from %s: neither 0 (disarm) nor 1 (arm), obeyed as a disarm "
                         "(ACK DENIED)", what, who)
        if link is self.operator or link.name in self.config.commands.links:
            link.send(armlink.MAVLink_command_ack_message(command, result, 0, 0, *sender))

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
        self._input_fault = (self.plausibility.check(js.position_rad, js.velocity_rad_s, js.flags, js.time_ns,
                                                     self._last_cmd)
                             or self.setpoint_echo.check(js.setpoint_seq, self._seq))

        self._supervise()
        active = self.supervisor.state is State.ACTIVE and self.drive.want is True
        if not active:
            self.plausibility.reset_window()
        sample = self.inputs.sample
        inputs = self.inputs.on_state(self.syn, js, t_rx, active)
        if self._scheme_request is not None:
            self._apply_scheme_request()
        out, self.syn_state, self.scheme_state = self.syn.step_scheme(self.syn_config, self.syn_state,
                                                                      self.scheme_state, inputs)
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
        mode = publish.movement_name(out.mode)
        if self._mode is not None and mode != self._mode:
            sm.mode_changes += 1
        self._mode = mode
        wrist = self.syn.wrist_point(q, self.syn_config.geometry)
        if self._last_wrist is not None:
            sm.wrist_path_m += math.dist(wrist, self._last_wrist)
        self._last_wrist = wrist
        self._last_out = out
        if self.recorder:
            self._record_tick(js, sample, out, vel, active, t_rx, t_tx, late)
        if self.live_view is not None:
            self.live_view.offer(t_rx, q, out)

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
                          calibration=self.calibration.verdict() if self.calibration is not None else "",
                          recording=f"recording failed: {self._recorder_failed}" if self._recorder_failed else "")
        self._stop_request = ""
        for t in self.supervisor.update(obs):
            self._on_transition(t)
        self._sync_enable(now_ns)
        if self._arm_acks:
            self._ack_arm_requests()

    def _ack_arm_requests(self) -> None:
        """COMMAND_ACK for the arm requests the last update() judged: ACCEPTED if the rig is ACTIVE now,
        TEMPORARILY_REJECTED if it refused (the reason went out as STATUSTEXT and on /bridge/state)."""
        result = (armlink.MAV_RESULT_ACCEPTED if self.supervisor.state is State.ACTIVE
                  else armlink.MAV_RESULT_TEMPORARILY_REJECTED)
        acks, self._arm_acks = self._arm_acks, []
        for link, command, sender in acks:
            try:
                link.send(armlink.MAVLink_command_ack_message(command, result, 0, 0, *sender))
            except Exception as err:  # a reply that cannot be sent is logged, not a crash
                log.error("COMMAND_ACK to %s/%s failed: %s", sender[0], sender[1], err)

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

    def _on_operator_drops(self, drops: int) -> None:
        """The OS dropped datagrams on the operator link (its buffer was full: a flood). An operator's disarm
        may have been one of them, and stop wins: while ACTIVE, that is a FAULT (re-arming is explicit)."""
        # the link logs the drops itself (rate-limited: under a flood they grow every turn)
        new, self._operator_drops = drops - self._operator_drops, drops
        if new > 0 and self.supervisor.state is State.ACTIVE:
            self._fault_now(f"operator link flooded: the OS dropped {new} datagram(s), an operator's "
                            f"disarm may be among them")

    def _fault_now(self, reason: str) -> None:
        now_ns = self.clock.host_ns()
        for t in self.supervisor.force_fault(reason, now_ns):
            self._on_transition(t)
        self._sync_enable(now_ns)

    def _sync_enable(self, now_ns: int) -> None:
        """Enable/disable commands from armbridge.daemon.monitor.DriveGuard: disable at start-up and on every disarm
        or fault, repeated until the controller confirms it; disable then enable on arming (a latched
        controller fault is cleared by disable)."""
        for cmd in self.drive.update(self.supervisor.want_enabled, now_ns):
            self._send_command(1.0 if cmd == "enable" else 0.0)

    def _drain_at_shutdown(self) -> None:
        """Read the arm link (its taps record every frame) until the controller acknowledges the disable
        or SHUTDOWN_DRAIN_S pass."""
        end = time.monotonic() + SHUTDOWN_DRAIN_S
        try:
            while (left := end - time.monotonic()) > 0:
                rx = self.arm_link.recv(timeout=min(left, 0.02))
                if rx is None:
                    continue
                m = rx.msg
                if (m.get_msgId() == armlink.MAVLINK_MSG_ID_COMMAND_ACK
                        and m.command == armlink.MAV_CMD_COMPONENT_ARM_DISARM
                        and (m.get_srcSystem(), m.get_srcComponent()) == CONTROLLER):
                    return
        except Exception as err:  # a link gone at shutdown: what was read is recorded, nothing to add
            log.info("reading the controller's answer at shutdown: %s", err)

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
            self.recorder.write(topics.BRIDGE_STATE, t.now_ns, publish.bridge_state(t), critical=True)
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
    def _record_tick(self, js, sample, out, vel, active, t_rx, t_tx, late) -> None:
        rec = self.recorder
        if self._recorder_failed:
            self._fault_now(f"recording failed: {self._recorder_failed}")
        for topic, t_ns, msg, publish_ns in publish.tick_messages(
                js, sample, out, seq=self._seq, velocity=vel, active=active, t_rx_ns=t_rx, t_tx_ns=t_tx,
                late=late):
            rec.write(topic, t_ns, msg, publish_time_ns=publish_ns)
        rate = self.config.daemon.tf_rate_hz
        # decimated on the device's clock, not the host's: a lockstep evaluation runs many times faster
        # than real time, and its recordings would otherwise hold fewer poses the faster the machine (14
        # instead of > 20 in a feeding trial on a quiet one). A clock that went back (a reboot) starts over.
        t_dev = js.time_ns
        if rate > 0 and (t_dev - self._last_tf_ns >= 1e9 / rate or t_dev < self._last_tf_ns):
            self._last_tf_ns = t_dev
            rec.write(topics.TF, t_rx, publish.frame_transforms(js.position_rad[:5], self.syn_config.geometry,
                                                                t_rx))
            if self.scene is not None:
                if not self._scene_written:
                    self._scene_written = True
                    rec.write(topics.SCENE, t_rx, publish.scene_update(self.scene, t_rx))
                rec.write(topics.SCENE_CUP, t_rx, publish.scene_cup(js.position_rad[:5], t_rx))

    def _write_stats(self, now_ns: int) -> None:
        rec = self.recorder
        dropped = rec.stats.dropped if rec else 0
        for name, link in list(self.links.items()) + ([("operator", self.operator)] if self.operator else []):
            d = publish.link_stats(name, link.is_up(), link.stats, dropped_by_recorder=dropped,
                                   stale_rejects=self._stale_by_link.get(name, 0),
                                   rate_limited=self._rate_limited.get(name, 0))
            if rec:
                rec.write(topics.LINK_STATS, now_ns, d)
        if rec and self._recorder_failed:
            self._fault_now(f"recording failed: {self._recorder_failed}")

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
                self._drain_at_shutdown()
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
    """True if a controller ARM_JOINT_STATE that would be fresh (armbridge.daemon.monitor.StreamFreshness.peek,
    against the state in hand) is among `queued` (frames of the same read, not yet handled): the daemon
    then skips the state in hand. A repeated, older or implausibly "newer" frame queued behind it does
    not count. armbridge.offline.replay applies the same rule to a recording."""
    for q in queued:
        m = q.msg
        if m.get_msgId() == armlink.MAVLINK_MSG_ID_ARM_JOINT_STATE and \
                (m.get_srcSystem(), m.get_srcComponent()) == CONTROLLER and \
                fresh.peek(m.seq, m.time_usec * 1000, q.t_ns):
            return True
    return False
