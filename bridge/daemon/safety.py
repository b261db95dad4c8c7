"""The daemon's safety state machine, pure: observations in, transitions out.

    DISCONNECTED --peers' heartbeats fresh, joint state arriving, drive confirmed disabled--> DISARMED
    DISARMED --arm request, inputs at neutral for the hold and in the request's own sample, no stop
               pressed or requested, no fault--> ACTIVE
    ACTIVE --stale state/transducer, link down, firmware fault, bad input, limit--> FAULT
    ACTIVE --patient stop / operator disarm--> DISARMED
    FAULT --operator re-arm (same checks as arming)--> ACTIVE     (never by itself)
    DISARMED --peers lost--> DISCONNECTED

The arm moves only in ACTIVE. The daemon turns `want_enabled` into enable/disable commands and sends
zero set-points in every other state. Stop wins: a stop (patient button, held or pressed, e-stop,
operator disarm) in the same observation as an arm request refuses the request, in every state. Kept
free of I/O and clocks so every path is testable alone (times are the daemon's monotonic host ns).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from armbridge.config import DaemonConfig


class State(str, enum.Enum):
    DISCONNECTED = "DISCONNECTED"
    DISARMED = "DISARMED"
    ACTIVE = "ACTIVE"
    FAULT = "FAULT"


@dataclass(frozen=True)
class Observation:
    """What the daemon knows at one instant (host clock, ns)."""

    now_ns: int
    peers_up: bool                 # the motor controller's (and transducer board's) heartbeats are fresh
    peers_reason: str = ""         # which peer is missing, when not peers_up
    state_age_s: float | None = None       # since the last joint state; None: never
    transducer_age_s: float | None = None  # since the last transducer sample; None: never
    controller_enabled: bool = False
    controller_fault: str = ""     # latched controller fault, e-stop or watchdog, "" when none
    input_fault: str = ""          # non-finite input, limit violation, ... "" when none
    neutral: bool = False          # transducer inputs at neutral now
    stop_request: str = ""         # patient stop / operator disarm source, "" when none
    stop_held: bool = False        # the patient's STOP button is held in the latest sample
    drive_disabled: bool = True    # the controller has confirmed it is disabled (after our disable)
    drive_alarm: str = ""          # a disable the controller has not confirmed in time, "" when none
    calibration: str = ""          # why the controller's encoder calibration is not confirmed, "" when it is
    recording: str = ""            # why the session is not being recorded (it failed), "" while it is


@dataclass(frozen=True)
class Transition:
    state: State
    previous: State
    event: str        # "transition" | "fault" | "arm_refused"
    reason: str
    now_ns: int


@dataclass
class Supervisor:
    config: DaemonConfig
    state: State = State.DISCONNECTED
    reason: str = "starting"
    neutral_since_ns: int | None = None
    active_since_ns: int | None = None
    _pending_arm: str = ""
    faults: list = field(default_factory=list)  # every Transition into FAULT, in order
    _alarm: str = ""

    @property
    def want_enabled(self) -> bool:
        return self.state is State.ACTIVE

    def request_arm(self, source: str) -> None:
        """An explicit arm request (button press, COMMAND_LONG, CLI); judged at the next update()."""
        self._pending_arm = source

    def update(self, obs: Observation) -> list[Transition]:
        out: list[Transition] = []
        if obs.neutral:
            if self.neutral_since_ns is None:
                self.neutral_since_ns = obs.now_ns
        else:
            self.neutral_since_ns = None
        arm, self._pending_arm = self._pending_arm, ""
        stop = obs.stop_request or ("patient stop button held" if obs.stop_held else "")
        if arm and stop and self.state is not State.ACTIVE:
            # stop wins over arm in every state and every ordering within one observation
            out.append(Transition(self.state, self.state, "arm_refused",
                                  f"arm request ({arm}) refused: {stop}", obs.now_ns))
            arm = ""
        if obs.drive_alarm != self._alarm:
            self._alarm = obs.drive_alarm
            if obs.drive_alarm:
                self.reason = obs.drive_alarm
                out.append(Transition(self.state, self.state, "alarm", obs.drive_alarm, obs.now_ns))

        if self.state is State.DISCONNECTED:
            if obs.peers_up and self._fresh(obs.state_age_s, self.config.stale_state_s) and obs.drive_disabled:
                self._go(State.DISARMED, "transition", "links up, peers heard", obs, out)
            elif arm:
                out.append(Transition(State.DISCONNECTED, State.DISCONNECTED, "arm_refused",
                                      f"arm request ({arm}) refused: not connected", obs.now_ns))
        elif self.state is State.DISARMED:
            if not obs.peers_up:
                self._go(State.DISCONNECTED, "transition", obs.peers_reason or "peers lost", obs, out)
            elif arm:
                refusal = self._arm_refusal(obs)
                if refusal:
                    out.append(Transition(self.state, self.state, "arm_refused",
                                          f"arm request ({arm}) refused: {refusal}", obs.now_ns))
                else:
                    self._go(State.ACTIVE, "transition", f"armed by {arm}", obs, out)
        elif self.state is State.ACTIVE:
            fault = self._active_fault(obs)
            if fault:
                self._go(State.FAULT, "fault", fault, obs, out)
            elif stop:
                self._go(State.DISARMED, "transition", f"disarmed by {stop}", obs, out)
        elif self.state is State.FAULT:
            if arm:
                refusal = self._arm_refusal(obs)
                if refusal:
                    out.append(Transition(self.state, self.state, "arm_refused",
                                          f"re-arm request ({arm}) refused: {refusal}", obs.now_ns))
                else:
                    self._go(State.ACTIVE, "transition", f"re-armed by {arm} after fault", obs, out)
        return out

    def force_fault(self, reason: str, now_ns: int) -> list[Transition]:
        """A fault found outside the observation (disk full, internal error): FAULT from any state."""
        if self.state is State.FAULT:
            return []
        out: list[Transition] = []
        self._go(State.FAULT, "fault", reason, Observation(now_ns=now_ns, peers_up=False), out)
        return out

    def disarm(self, reason: str, now_ns: int) -> list[Transition]:
        """ACTIVE -> DISARMED for a reason outside the observation (the daemon stopping)."""
        if self.state is not State.ACTIVE:
            return []
        out: list[Transition] = []
        self._go(State.DISARMED, "transition", reason, Observation(now_ns=now_ns, peers_up=False), out)
        return out

    # -- helpers ---------------------------------------------------------------------------------
    @staticmethod
    def _fresh(age: float | None, limit: float) -> bool:
        return age is not None and age <= limit

    def _arm_refusal(self, obs: Observation) -> str:
        c = self.config
        if obs.recording:  # nothing moves unrecorded: a failed recording does not resume by itself
            return obs.recording
        if not obs.peers_up:
            return obs.peers_reason or "peers not heard"
        if not self._fresh(obs.state_age_s, c.stale_state_s):
            return "no fresh joint state"
        if not self._fresh(obs.transducer_age_s, c.stale_transducer_s):
            return "no fresh transducer data"
        if obs.calibration:
            return obs.calibration
        if obs.controller_fault:
            return f"controller fault: {obs.controller_fault}"
        if obs.input_fault:
            return obs.input_fault
        if obs.drive_alarm:
            return obs.drive_alarm
        if self.neutral_since_ns is None:
            return "transducer inputs not at neutral"
        held = (obs.now_ns - self.neutral_since_ns) / 1e9
        if held < c.arm_neutral_hold_s:
            return f"transducer inputs at neutral for {held:.2f} s < {c.arm_neutral_hold_s:.2f} s"
        return ""

    def _active_fault(self, obs: Observation) -> str:
        c = self.config
        if obs.recording:
            return obs.recording
        if not obs.peers_up:
            return f"link down: {obs.peers_reason or 'peers lost'}"
        if obs.state_age_s is None or obs.state_age_s > c.stale_state_s:
            return f"stale joint state ({_ms(obs.state_age_s)} > {c.stale_state_s * 1e3:.0f} ms)"
        if obs.transducer_age_s is None or obs.transducer_age_s > c.stale_transducer_s:
            return f"stale transducer data ({_ms(obs.transducer_age_s)} > {c.stale_transducer_s * 1e3:.0f} ms)"
        if obs.calibration:  # a controller that rebooted or now reports another calibration
            return obs.calibration
        if obs.controller_fault:
            return f"controller fault: {obs.controller_fault}"
        if obs.input_fault:
            return obs.input_fault
        if (not obs.controller_enabled and self.active_since_ns is not None
                and obs.now_ns - self.active_since_ns > c.enable_timeout_s * 1e9):
            return f"controller not enabled {c.enable_timeout_s:.2f} s after arming"
        return ""

    def _go(self, new: State, event: str, reason: str, obs: Observation, out: list) -> None:
        t = Transition(new, self.state, event, reason, obs.now_ns)
        self.state, self.reason = new, reason
        self.active_since_ns = obs.now_ns if new is State.ACTIVE else None
        if new is State.FAULT:
            self.faults.append(t)
        out.append(t)


def _ms(age: float | None) -> str:
    return "never" if age is None else f"{age * 1e3:.0f} ms"
