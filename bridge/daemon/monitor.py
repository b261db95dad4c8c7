"""The daemon's input and encoder checks, pure: observations in, verdicts out (no clock, no I/O).

Beside `armbridge.daemon.safety` (the state machine) this module judges what comes in, so every rule can be
unit-tested without processes; the daemon feeds it decoded frames with its own monotonic host times.

- `StreamFreshness`: is a sample new? Judged by its content (seq and device time), never by its arrival:
  a relay re-sending the last frame byte for byte, replaying old frames, or a device whose clock runs
  backwards or jumps must not look fresh. Rejected samples are counted by kind; the age of the newest
  fresh sample (`age_s`) is what the supervisor's staleness deadlines see.
- `JointPlausibility`: every field of a joint state that a decision uses: finite, position within its
  limits, velocity within a plausible multiple of its limit, fault flags, a stuck encoder, and motion
  against the command (a sign or gear error between host and controller).
- `DriveGuard`: the enable state of the motor controller is confirmed, not assumed: disable is repeated
  until the controller reports it, and an unconfirmed disable raises an alarm.
- `instant_neutral`: the arming check on the very sample that carries the request.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

from armbridge.drivers import armlink  # the dialect's constants only

SLOT_NAMES = ("S1", "S2", "S3", "E", "W", "S4")
_U32 = 1 << 32

# verdicts of StreamFreshness.judge
FRESH = ""
REPEAT = "repeat"                  # the same seq again (a frozen or re-sent frame)
SEQ_BACK = "seq_back"              # seq went backwards (replay, reorder, a second sender)
TIME_FROZEN = "time_frozen"        # seq advanced, device time did not
TIME_BACK = "time_back"            # device time went backwards
TIME_JUMP = "time_jump"            # device time ran ahead of the host's clock
RESTART = "restart"                # a new, self-consistent stream replaced the old one (device reboot)
ANOMALIES = (REPEAT, SEQ_BACK, TIME_FROZEN, TIME_BACK, TIME_JUMP)


@dataclass
class StreamFreshness:
    """Freshness of one device stream (ARM_JOINT_STATE or ARM_TRANSDUCER) by content.

    A sample is fresh only if its seq advanced (mod 2**32, by less than half the range) and its device
    time moved forward, to no later than `max_jump_s` after its arrival on the host clock. The host-device
    clock offset is tracked as the smallest latency seen (the largest device-minus-host time), allowed
    to decay by `drift_ppm` so a device clock running slow is not taken for growing delay. The age of
    the newest fresh sample is measured from when its device time says it was taken, mapped onto the
    host clock by that offset: a relay that starts holding frames back makes the data older, not fresh.

    After anomalies, `restart_frames` consecutive samples that are consistent among themselves (a
    rebooted device counting from 0, a clock reset) are accepted as a new stream: the verdict RESTART,
    which the daemon treats as a fault while ACTIVE. Nothing else re-baselines the stream.
    """

    name: str
    max_jump_s: float = 0.05
    drift_ppm: float = 200.0
    restart_frames: int = 5
    persist_s: float = 0.1             # anomalies recurring for this long are a fault of their own
    counts: dict = field(default_factory=lambda: {k: 0 for k in (*ANOMALIES, RESTART, "fresh")})
    last_seq: int | None = None
    last_dev_ns: int | None = None
    last_fresh_host_ns: int | None = None
    _offset_ns: int | None = None      # max over samples of (device - host) time, decaying slowly
    _offset_host_ns: int = 0
    _cand: list = field(default_factory=list)   # (seq, dev_ns, host_ns) of a candidate new stream
    _run_start_ns: int | None = None   # first anomaly of the current run (no persist_s-long clean gap)
    _last_anomaly_ns: int | None = None

    def judge(self, seq: int, dev_ns: int, host_ns: int) -> str:
        """The verdict on one sample (FRESH, RESTART or an anomaly); counts it."""
        verdict = self._judge(int(seq), int(dev_ns), int(host_ns))
        self.counts["fresh" if verdict == FRESH else verdict] += 1
        if verdict != FRESH:
            if self._last_anomaly_ns is None or host_ns - self._last_anomaly_ns > self.persist_s * 1e9:
                self._run_start_ns = host_ns
            self._last_anomaly_ns = host_ns
        return verdict

    def peek(self, seq: int, dev_ns: int, host_ns: int) -> bool:
        """Would this sample be fresh now? (No state change, nothing counted.) The daemon skips a joint
        state for a newer one queued behind it only if that one would be fresh: a forged "newer" frame
        (seq ahead, device time years ahead) must not suppress the real one."""
        if self.last_seq is None:
            return True
        return self._anomaly(int(seq), int(dev_ns), int(host_ns), self.last_seq, self.last_dev_ns,
                             self.last_fresh_host_ns, self._offset_ns) == FRESH

    def persistent_s(self, now_host_ns: int) -> float:
        """How long anomalies have kept recurring (no clean gap of persist_s between them), 0 if they
        stopped: a second sender with the same ids, or a relay mixing old frames into the live ones,
        leaves the stream fresh now and then; the daemon faults when this passes the staleness bound."""
        last = self._last_anomaly_ns
        if last is None or now_host_ns - last > self.persist_s * 1e9:
            return 0.0
        return (last - self._run_start_ns) / 1e9

    def _judge(self, seq: int, dev_ns: int, host_ns: int) -> str:
        if self.last_seq is None:
            self._accept(seq, dev_ns, host_ns, reset_offset=True)
            return FRESH
        verdict = self._anomaly(seq, dev_ns, host_ns, self.last_seq, self.last_dev_ns, self.last_fresh_host_ns,
                                self._offset_ns)
        if verdict == FRESH:
            self._cand.clear()
            self._accept(seq, dev_ns, host_ns)
            return FRESH
        # a candidate new stream: consistent with its own previous sample, whatever the old stream says
        if self._cand:
            cs, cd, ch = self._cand[-1]
            if self._anomaly(seq, dev_ns, host_ns, cs, cd, ch) != FRESH:
                self._cand.clear()
        self._cand.append((seq, dev_ns, host_ns))
        if len(self._cand) >= self.restart_frames:
            self._cand.clear()
            self._accept(seq, dev_ns, host_ns, reset_offset=True)
            return RESTART
        return verdict

    def _anomaly(self, seq, dev_ns, host_ns, prev_seq, prev_dev, prev_host, offset_ns=None) -> str:
        d = (seq - prev_seq) % _U32
        if d == 0:
            return REPEAT
        if d >= _U32 // 2:
            return SEQ_BACK
        if dev_ns == prev_dev:
            return TIME_FROZEN
        if dev_ns < prev_dev:
            return TIME_BACK
        if offset_ns is None:
            # a candidate stream has no history: device time may not advance further than host time did
            # since its previous sample, plus max_jump_s
            ahead = (dev_ns - prev_dev) - (host_ns - prev_host)
        else:
            # the established stream: the sample may not claim to have been taken more than max_jump_s
            # after it arrived, on the smallest latency seen so far (the offset; a device clock running
            # fast by up to drift_ppm since then is allowed for). Not judged against the previous
            # sample alone: that one may have arrived late (a host or relay stall), and a prompt sample
            # after a device-side gap would then look like a jump, and every one after it, until the
            # stream "restarted" and faulted a healthy rig.
            ahead = (dev_ns - host_ns) - offset_ns - int((host_ns - self._offset_host_ns) * self.drift_ppm * 1e-6)
        if ahead > self.max_jump_s * 1e9:
            return TIME_JUMP
        return FRESH

    def _offset_now(self, host_ns: int) -> int | None:
        if self._offset_ns is None:
            return None
        return self._offset_ns - int((host_ns - self._offset_host_ns) * self.drift_ppm * 1e-6)

    def _accept(self, seq: int, dev_ns: int, host_ns: int, reset_offset: bool = False) -> None:
        o = dev_ns - host_ns
        cur = None if reset_offset else self._offset_now(host_ns)
        self._offset_ns = o if cur is None or o > cur else cur
        self._offset_host_ns = host_ns
        self.last_seq, self.last_dev_ns, self.last_fresh_host_ns = seq, dev_ns, host_ns

    def age_s(self, now_host_ns: int) -> float | None:
        """Seconds since the newest fresh sample was taken (device time on the host clock); None: never."""
        if self.last_dev_ns is None:
            return None
        taken = self.last_dev_ns - self._offset_now(now_host_ns)
        # never younger than its arrival says (the offset estimate only ever adds age)
        return max(now_host_ns - taken, now_host_ns - self.last_fresh_host_ns) / 1e9

    @property
    def rejected(self) -> int:
        return sum(self.counts[k] for k in ANOMALIES)


def describe(stream: str, verdict: str, seq: int, last_seq: int | None) -> str:
    """A log/record line for a rejected or restarted sample."""
    what = {REPEAT: "repeated (same seq)", SEQ_BACK: "seq went backwards", TIME_FROZEN: "device time frozen",
            TIME_BACK: "device time went backwards", TIME_JUMP: "device time jumped ahead of the host clock",
            RESTART: "stream restarted (new seq/device-time baseline)"}[verdict]
    return f"{stream} {what}: seq {seq} after {last_seq}"


# -- joint-state plausibility -----------------------------------------------------------------------------

@dataclass(frozen=True)
class PlausibilityLimits:
    """What a plausible joint state looks like (rad, rad/s, s), per slot S1 S2 S3 E W (+ S4 for velocity)."""

    pos_lo: tuple
    pos_hi: tuple
    vel_max: tuple                 # the configured velocity limits, 6 slots
    position_tolerance_rad: float = 0.02
    velocity_factor: float = 2.0   # |measured velocity| beyond factor * vel_max + velocity_margin: implausible
    velocity_margin_rad_s: float = 0.5
    direction_window_s: float = 0.15   # commanded and measured displacement compared over this device time
    direction_min_rad: float = 0.02    # ... once the commanded displacement exceeds this
    stuck_min_rad_s: float = 0.05      # a set-point above this must move the encoder ...
    stuck_s: float = 0.2               # ... within this much device time


LIMIT_LOW_HIGH = armlink.ARM_JOINT_FLAGS_LIMIT_LOW | armlink.ARM_JOINT_FLAGS_LIMIT_HIGH


@dataclass
class JointPlausibility:
    """Checks one joint state at a time against its limits and the commands that preceded it.

    `check(position, velocity, flags, t_dev_ns, command)` returns "" or the reason for a FAULT (the first
    found, naming the joint). `command` is the set-point (rad/s, 6 slots) in force since the previous
    state; the direction check integrates it over device time and compares it with the measured
    displacement over `direction_window_s`: a joint that moves the opposite way by more than half of
    what was commanded has a sign (or gear) mismatch between host and controller, or a broken drive.
    """

    limits: PlausibilityLimits
    fault_bits: dict = field(default_factory=dict)    # joint flag bit -> description
    _prev_pos: tuple | None = None
    _prev_t: int | None = None
    _still_since: list = field(default_factory=lambda: [None] * 5)
    _win_t0: int | None = None
    _win_pos0: tuple | None = None
    _win_cmd: list = field(default_factory=lambda: [0.0] * 5)

    def reset_window(self) -> None:
        """Forget the direction window (commands stopped: not ACTIVE)."""
        self._win_t0 = None
        self._win_cmd = [0.0] * 5

    def check(self, position: Sequence[float], velocity: Sequence[float], flags: Sequence[int],
              t_dev_ns: int, command: Sequence[float]) -> str:
        lim = self.limits
        fin = math.isfinite
        if not (all(fin(x) for x in position) and all(fin(x) for x in velocity)):
            return "non-finite joint state"
        reason = ""
        for j in range(5):
            if position[j] < lim.pos_lo[j] - lim.position_tolerance_rad or \
                    position[j] > lim.pos_hi[j] + lim.position_tolerance_rad:
                reason = (f"limit violation: {SLOT_NAMES[j]} at {position[j]:.3f} rad outside "
                          f"[{lim.pos_lo[j]:.3f}, {lim.pos_hi[j]:.3f}]")
                break
        if not reason:
            for j in range(len(velocity)):
                bound = lim.velocity_factor * lim.vel_max[j] + lim.velocity_margin_rad_s
                if abs(velocity[j]) > bound:
                    reason = (f"{SLOT_NAMES[j]} measured velocity {velocity[j]:.3g} rad/s is implausible "
                              f"(limit {lim.vel_max[j]:.2f} rad/s): encoder or decoding fault")
                    break
        if not reason:
            for j, fl in enumerate(flags):
                for bit, what in self.fault_bits.items():
                    if fl & bit:
                        reason = f"{SLOT_NAMES[j]} {what}"
                        break
                if reason:
                    break
        prev_pos, prev_t = self._prev_pos, self._prev_t
        self._prev_pos, self._prev_t = tuple(position[:5]), t_dev_ns
        if prev_pos is None or prev_t is None or t_dev_ns <= prev_t:
            return reason
        stuck = self._stuck(position, flags, t_dev_ns, command, prev_pos)
        direction = self._direction(position, t_dev_ns, command, prev_t, prev_pos)
        return reason or stuck or direction

    def _stuck(self, position, flags, t, command, prev) -> str:
        """A joint commanded to move whose reading does not change for stuck_s of device time, away from
        its limits, has a stuck encoder (or a broken drive): a frozen reading would let the arm move blind."""
        lim = self.limits
        reason = ""
        for j in range(5):
            moving = abs(command[j]) > lim.stuck_min_rad_s and not (flags[j] & LIMIT_LOW_HIGH)
            if moving and position[j] == prev[j]:
                since = self._still_since[j]
                if since is None:
                    self._still_since[j] = t
                elif t - since >= lim.stuck_s * 1e9 and not reason:
                    reason = (f"{SLOT_NAMES[j]} encoder stuck: commanded {command[j]:.3f} rad/s, reading "
                              f"unchanged for {(t - since) / 1e9:.2f} s")
            else:
                self._still_since[j] = None
        return reason

    def _direction(self, position, t, command, prev_t, prev_pos) -> str:
        lim = self.limits
        dt = (t - prev_t) / 1e9
        if self._win_t0 is None:
            self._win_t0, self._win_pos0 = prev_t, prev_pos
            self._win_cmd = [0.0] * 5
        for j in range(5):
            self._win_cmd[j] += command[j] * dt
        if t - self._win_t0 < lim.direction_window_s * 1e9:
            return ""
        reason = ""
        for j in range(5):
            want = self._win_cmd[j]
            got = position[j] - self._win_pos0[j]
            if abs(want) >= lim.direction_min_rad and want * got < 0 and abs(got) > 0.5 * abs(want):
                reason = (f"{SLOT_NAMES[j]} moves against its command: sign? (commanded {want:+.3f} rad, "
                          f"moved {got:+.3f} rad in {(t - self._win_t0) / 1e9:.2f} s)")
                break
        self._win_t0, self._win_pos0 = t, tuple(position[:5])
        self._win_cmd = [0.0] * 5
        return reason


# -- drive enable -------------------------------------------------------------------------------------

@dataclass
class DriveGuard:
    """The controller's enable state, confirmed from its reports (ARM_CONTROLLER_STATUS, HEARTBEAT).

    `update(want_enabled, now_ns)` returns the commands to send now: "enable" (preceded by a "disable"
    that clears a latched fault) once per arming, "disable" at start-up, on every disarm/fault, and again
    every `repeat_s` until a report newer than the first disable says the controller is not enabled, and
    whenever a report says ENABLED while the host wants it disabled. `alarm` names an unconfirmed disable
    past `confirm_s` (the daemon keeps sending zeros and says so loudly); "" once confirmed.
    """

    confirm_s: float = 0.5
    repeat_s: float = 0.1
    want: bool | None = None
    reported_enabled: bool | None = None   # None: no report yet
    report_ns: int | None = None
    disable_since_ns: int | None = None    # first disable of the current round, None when confirmed
    enable_sent_ns: int | None = None
    last_disable_ns: int | None = None
    alarm: str = ""
    reported_state: str = "unknown"

    def on_report(self, enabled: bool, state_name: str, now_ns: int) -> None:
        self.reported_enabled, self.reported_state, self.report_ns = enabled, state_name, now_ns

    @property
    def confirmed_disabled(self) -> bool:
        return self.want is False and self.disable_since_ns is None and self.reported_enabled is False

    @property
    def confirmed_enabled(self) -> bool:
        """Enabled by a report that came after this arming's enable command (an older one proves nothing)."""
        return (self.want is True and self.reported_enabled is True and self.report_ns is not None
                and self.enable_sent_ns is not None and self.report_ns > self.enable_sent_ns)

    def update(self, want_enabled: bool, now_ns: int) -> list[str]:
        cmds: list[str] = []
        if want_enabled:
            if self.want is not True:
                cmds += ["disable", "enable"]
                self.disable_since_ns = None
                self.enable_sent_ns = now_ns
                self.alarm = ""
            self.want = True
            return cmds
        if self.want is not False:
            self.want = False
            self.disable_since_ns = self.last_disable_ns = now_ns
            return ["disable"]
        if self.disable_since_ns is not None:
            if self.report_ns is not None and self.report_ns > self.disable_since_ns \
                    and self.reported_enabled is False:
                self.disable_since_ns = None
                self.alarm = ""
                return cmds
        elif self.reported_enabled:
            # enabled behind the host's back (another sender, a controller that ignored the disable)
            self.disable_since_ns = now_ns
        if self.disable_since_ns is None:
            return cmds
        if now_ns - self.last_disable_ns >= self.repeat_s * 1e9:
            self.last_disable_ns = now_ns
            cmds.append("disable")
        waited = (now_ns - self.disable_since_ns) / 1e9
        if waited >= self.confirm_s and not self.alarm:
            said = {None: "has not reported"}.get(self.reported_enabled, f"reports {self.reported_state}")
            self.alarm = (f"controller not confirmed disabled {waited:.2f} s after disable ({said}); "
                          "zero set-points continue: check the drive, use the hardware e-stop")
        return cmds


def instant_neutral(raw_channels: Sequence[float], channels: Sequence[int], calibrations, tolerance: float) -> bool:
    """True if the sample's own raw values, mapped without the low-pass, put u1..u3 within `tolerance`
    of neutral: an arm request is judged on the very sample that carries it, not on a filtered past."""
    for ch in channels:
        raw = raw_channels[ch]
        cal = calibrations[ch]
        if not math.isfinite(raw) or raw < cal.valid_min or raw > cal.valid_max:
            return False
        d = raw - cal.neutral
        ad = abs(d)
        u = 0.0 if ad <= cal.deadband else (ad - cal.deadband) / (cal.full_scale - cal.deadband) * abs(cal.gain)
        if min(u, cal.saturation) > tolerance:
            return False
    return True


@dataclass
class SetpointEcho:
    """ARM_JOINT_STATE.setpoint_seq says which set-point the controller applied. The daemon's seqs count
    up from 1, so once the controller has echoed one of ours, an echo ahead of the last seq the daemon
    sent is one it never sent: another sender drives the arm (a second host, a relay injecting
    set-points). Before that, an echo ahead is the previous daemon's and proves nothing. (A forger that
    picks seqs behind ours is not caught here: on a rig, signing is what keeps third parties out.)"""

    confirmed: bool = False

    def check(self, echoed: int, last_sent: int) -> str:
        if last_sent <= 0 or echoed == 0:
            return ""
        ahead = (int(echoed) - int(last_sent)) % _U32
        if not 0 < ahead < _U32 // 2:
            self.confirmed = True
            return ""
        if not self.confirmed:
            return ""
        return (f"the controller applied set-point seq {echoed}, which this daemon never sent (last sent "
                f"{last_sent}): another sender is driving the arm")
