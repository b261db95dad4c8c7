"""The simulated patient: a person with three residual motions doing a task with the arm.

It replaces the transducer board's script (armbridge.firmware_sim.transducer): it sees the simulated hand (the
plant's true joint angles, through its own forward kinematics below), late by a reaction delay and with
perceptual noise; it plans toward the target in intermittent corrective sub-movements; and it produces
u1, u2, u3, the selector and the buttons through the board's raw channels (raw = 32768 + u * 16384), so
the host's calibration, deadband and filters apply. Each signal comes from a source (u1 the shoulder,
u2 and u3 the head) with its own noise and resolution, after a physiological tremor and a limited
bandwidth. Everything random comes from one numpy Generator seeded from the simulator seed:
deterministic per seed.

The task is a `TrialSpec` (plain data, built by the host's `armbridge evaluate` and recorded with the
trial): targets in the arm's body frame (Oxyz)_0 with a position tolerance and optionally a hand
direction and its tolerance, a dwell, a timeout per target, and what the patient knows of the device
(the host's signal mapping, the sequential scheme's joint groups and speeds). The experimenter's rule
(`TaskMonitor`: a target is acquired when the hand stays inside its tolerances for the dwell; a target
not acquired within the timeout is failed; the next target appears at once) runs here on the true pose,
so the patient knows when to go on; the host recomputes it from the recording
(armbridge.offline.evaluation), which is what the figures come from.

How it drives each scheme (the host's armbridge.synergy.schemes):
- synergy: TAC, as the paper's movement types intend: first orient (TANGENTIAL: the hand turns to the
  wrist velocity, so the wrist runs along the target's hand direction as far as the hand has to turn,
  blend_per_m), then carry the hand to the target in TRANSLATORY (it keeps that world direction); off
  again by 0.9 x the tolerance: orient again. Stopped by the hand's range (the wrist gets nowhere for a
  second) the other way round: TRANSLATORY to a point `approach_m` back from the target along its
  direction, then TANGENTIAL along it into the target, slowly at the end; a hand still off by more than
  0.9 x the tolerance there: back out a few centimetres (TRANSLATORY) and in again.
  Feeding and Fitts in TRANSLATORY.
  The wrist velocity is asked for directly: (phi, theta) = the direction, u1 = the speed.
- c0: the same wrist-velocity commands; the hand is fixed to the arm, so its direction is whatever the
  arm's pose makes it (the patient has no way to steer it).
- sequential: one joint group at a time (u2, u3 drive its joints), the selector stepped cyclically to
  the next group. Within a group the patient moves the joints so as to reduce what it sees wrong (a
  Gauss-Newton step on the perceived pose: position error over its tolerance, direction error over
  its tolerance, and in feeding the cup's tilt); it moves on to the next group when another group
  would help clearly more, waiting out the switch dwell.

It presses ARM at neutral once the rig streams, and again if the controller is not enabled soon after;
after the last target it relaxes to neutral, selects STOP and presses the STOP button.

Parameters (`PatientParams`), each with its source or marked as an assumption:
- reaction_s 0.2 s: simple visual reaction time, ~0.2 s (Welford 1980; Jensen 2006).
- correction_s 0.15 s (+-30 % jitter): intermittent corrective sub-movements at ~2-7 Hz under visual
  feedback (Miall, Weir & Stein 1993, "Intermittency in human manual tracking tasks"; Doeringer & Hogan 1998).
- bandwidth_hz 3 Hz: voluntary (cortical) control of a limb below ~2-5 Hz (Neilson 1972 tracking
  bandwidth; assumption for residual head and shoulder motion).
- tremor 0.01 at 9 Hz: physiological tremor is 8-12 Hz with a small amplitude (Elble 1996); the size
  in normalised units is an assumption.
- perception: position sigma 4 mm, hand direction sigma 2 deg, joint angle sigma 0.01 rad: assumptions
  (vision of the own hand at arm's length is good to a few mm; van Beers, Sittig & Denier van der Gon 1999
  report visual localisation errors of a few mm).
- sources: shoulder (u1) noise sigma 0.010, resolution 1/32; head (u2, u3) sigma 0.004, resolution 1/128.
  The paper's point that the head is finer than the shoulder sets the order; the numbers are assumptions.
- gains: speed = 2.0/s x distance (a sub-movement covers the seen error in ~0.5 s; assumption), the
  patient uses at most 0.9 of full scale (assumption).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass, field

import numpy as np

from armbridge.drivers.names import MovementType
from armbridge.firmware_sim.controller import ENABLED
from armbridge.firmware_sim.transducer import TransducerBoard

STOP, TANGENTIAL, TRANSLATORY, FIXED_HAND = (MovementType.STOP, MovementType.TANGENTIAL,
                                           MovementType.TRANSLATORY, MovementType.FIXED_HAND)
ARM_BUTTON, STOP_BUTTON = 1, 2
SCHEMES = ("synergy", "sequential", "c0")
TASKS = ("tac", "feeding", "fitts")
UP = (0.0, 0.0, 1.0)


# ---- the arm, as the patient's own model (the host's armbridge.synergy.geometry; a test checks equality) ----
def wrist_point(q, a: float, l: float) -> tuple[float, float, float]:  # noqa: E741
    """Wrist position (m) in (Oxyz)_0 for q = (gamma_s, beta_s, alpha_s, gamma_e, gamma_w) (rad)."""
    big_r = 2 * a + 2 * l * math.cos(q[3] / 2)
    rho = a + math.cos(q[1]) * big_r
    return math.cos(q[0]) * rho, math.sin(q[0]) * rho, -math.sin(q[1]) * big_r


def hand_direction(q) -> tuple[float, float, float]:
    """Unit vector along the hand in (Oxyz)_0 (the chain R_z(gs) R_y(bs) R_x(al) R_z(ge/2 + gw) x)."""
    gs, bs, al, ge, gw = q[0], q[1], q[2], q[3], q[4]
    g = ge / 2 + gw
    x1, y1, z1 = math.cos(g), math.cos(al) * math.sin(g), math.sin(al) * math.sin(g)
    xb = math.cos(bs) * x1 + math.sin(bs) * z1
    zb = -math.sin(bs) * x1 + math.cos(bs) * z1
    return math.cos(gs) * xb - math.sin(gs) * y1, math.sin(gs) * xb + math.cos(gs) * y1, zb


def direction_angles(v) -> tuple[float, float]:
    """(phi, theta) of v with the paper's convention v ~ (cos phi cos theta, sin phi cos theta, -sin theta)."""
    n = math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)
    return math.atan2(v[1], v[0]), math.asin(max(-1.0, min(1.0, -v[2] / n)))


def angle_between(u, v) -> float:
    """Angle (rad) between two vectors."""
    d = sum(a * b for a, b in zip(u, v))
    nu = math.sqrt(sum(a * a for a in u))
    nv = math.sqrt(sum(b * b for b in v))
    return math.acos(max(-1.0, min(1.0, d / (nu * nv))))


def _sub(a, b):
    return tuple(x - y for x, y in zip(a, b))


def _norm(a) -> float:
    return math.sqrt(sum(x * x for x in a))


# ---- the task -------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Target:
    """One target: the wrist within `position_tol_m` of `position_m`, and (if `direction` is given) the
    hand within `direction_tol_rad` of `direction` (a unit vector in (Oxyz)_0)."""

    position_m: tuple
    position_tol_m: float
    direction: tuple | None = None
    direction_tol_rad: float = math.pi


@dataclass(frozen=True)
class TrialSpec:
    """One trial, as plain data (`to_dict` / `from_dict` round-trip through JSON)."""

    task: str                      # tac | feeding | fitts
    scheme: str                    # synergy | sequential | c0 (what the host runs; the patient is trained on it)
    targets: tuple                 # Target, reached in order
    initial_pose: tuple            # q0, rad (the simulator starts the plant there)
    go_s: float = 1.0              # the first target appears this long after the rig is armed (the controller enabled), s
    dwell_s: float = 0.5           # inside the tolerances this long acquires a target, s
    timeout_s: float = 15.0        # a target not acquired this long after it appeared is failed, s
    level: bool = False            # feeding: keep the cup (on the hand's axis) vertical
    geometry: tuple = (0.05, 0.30)  # a, l (m)
    # what the patient knows of the device (the host's config): the signal mapping ...
    v_max: float = 0.15
    v_w_rest: float = 0.012
    phi_center: float = 0.0
    phi_range: float = math.pi / 2
    theta_center: float = 0.0
    theta_range: float = math.pi / 2
    # ... and the sequential scheme: joint slots per selector value 1, 2, 3 (driven by u2, u3), the joint
    # rate at |u| = 1 per slot (rad/s) and the dwell after a switch (s)
    groups: tuple = ((0, 1), (3,), (2, 4))
    joint_rate: tuple = (0.3, 0.3, 0.45, 0.45, 0.6, 0.3)
    switch_dwell_s: float = 0.5
    blend_per_m: float = 20.0     # the synergy level's hand turns toward C1 by this per metre of wrist travel

    def __post_init__(self):
        if self.task not in TASKS:
            raise ValueError(f"task must be one of {', '.join(TASKS)}, got {self.task!r}")
        if self.scheme not in SCHEMES:
            raise ValueError(f"scheme must be one of {', '.join(SCHEMES)}, got {self.scheme!r}")
        if not self.targets:
            raise ValueError("a trial needs at least one target")
        if len(self.initial_pose) != 5:
            raise ValueError("initial_pose must be 5 angles (rad)")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["targets"] = [asdict(t) for t in self.targets]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrialSpec":
        d = dict(d)
        d["targets"] = tuple(Target(position_m=tuple(t["position_m"]), position_tol_m=float(t["position_tol_m"]),
                                    direction=None if t.get("direction") is None else tuple(t["direction"]),
                                    direction_tol_rad=float(t.get("direction_tol_rad", math.pi)))
                             for t in d["targets"])
        for k in ("initial_pose", "geometry", "joint_rate"):
            d[k] = tuple(d[k])
        d["groups"] = tuple(tuple(g) for g in d["groups"])
        return cls(**d)


def inside(target: Target, p, h) -> bool:
    """The experimenter's test: wrist p within the position tolerance and hand h within the direction's."""
    if _norm(_sub(p, target.position_m)) > target.position_tol_m:
        return False
    return target.direction is None or angle_between(h, target.direction) <= target.direction_tol_rad


class TaskMonitor:
    """The experimenter: which target is shown, and when it is acquired or failed (true pose)."""

    def __init__(self, spec: TrialSpec):
        self.spec = spec
        self.index = 0                  # the target shown (len(targets): the trial is over)
        self.onset_s = math.inf         # start(): go_s after the rig is armed
        self._enter_s: float | None = None
        self.results: list[tuple[bool, float]] = []   # (acquired, time it was resolved)
        self.inside_now = False         # what the display shows: the hand is inside the target

    @property
    def done(self) -> bool:
        return self.index >= len(self.spec.targets)

    @property
    def shown(self) -> bool:
        return not self.done

    def start(self, armed_s: float) -> None:
        """The rig was armed at `armed_s`: the first target appears go_s later."""
        if self.onset_s == math.inf:
            self.onset_s = armed_s + self.spec.go_s

    def update(self, t_s: float, q) -> None:
        if self.done or t_s < self.onset_s:
            return
        a, l = self.spec.geometry
        tgt = self.spec.targets[self.index]
        self.inside_now = inside(tgt, wrist_point(q, a, l), hand_direction(q))
        if self.inside_now:
            if self._enter_s is None:
                self._enter_s = t_s
            if t_s - self._enter_s >= self.spec.dwell_s - 1e-9:
                self._next(True, t_s)
                return
        else:
            self._enter_s = None
        if t_s - self.onset_s >= self.spec.timeout_s - 1e-9:
            self._next(False, t_s)

    def _next(self, ok: bool, t_s: float) -> None:
        self.inside_now = False
        self.results.append((ok, t_s))
        self.index += 1
        self.onset_s = t_s
        self._enter_s = None


# ---- the person ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Source:
    """One residual motion as the transducer sees it: white noise (normalised units, sigma) and resolution
    (the smallest step the person can hold, normalised units)."""

    noise_std: float
    resolution: float


@dataclass(frozen=True)
class PatientParams:
    """The patient model's parameters (sources in the module docstring)."""

    reaction_s: float = 0.2
    correction_s: float = 0.15
    correction_jitter: float = 0.3
    bandwidth_hz: float = 3.0
    tremor_amp: float = 0.01
    tremor_hz: float = 9.0
    position_noise_m: float = 0.004
    direction_noise_rad: float = math.radians(2.0)
    joint_noise_rad: float = 0.01
    shoulder: Source = field(default_factory=lambda: Source(0.010, 1.0 / 32))   # u1
    head: Source = field(default_factory=lambda: Source(0.004, 1.0 / 128))      # u2, u3
    speed_gain_per_s: float = 2.0
    u_max: float = 0.9
    approach_m: float = 0.10         # TAC, synergy: straight run into the target along its direction
    docking_speed_m_s: float = 0.05  # ... at most this fast
    arm_at_s: float = 0.5            # first ARM press (the rig streams from t = 0)
    press_s: float = 0.15
    arm_retry_s: float = 0.35        # not enabled this long after a press: press again
    select_s: float = 0.25           # moving the selector by one position
    stop_after_s: float = 0.3        # after the last target: relax, then STOP
    inside_margin: float = 0.6       # the patient stops correcting inside this fraction of a tolerance
    # feeding, sequential (assumptions; the cup spills past ~14 deg): carry with the shoulder or elbow
    # until the cup leans this far, then re-level with the hand group to within level_done_rad
    level_keep_rad: float = math.radians(6.0)
    level_done_rad: float = math.radians(1.5)

    def with_(self, **kw) -> "PatientParams":
        d = {f: getattr(self, f) for f in self.__dataclass_fields__}
        d.update(kw)
        return PatientParams(**d)


class Patient:
    """The patient's decisions, one call per transducer sample: (u1, u2, u3) wanted, selector, buttons.
    `step` takes the true pose; what the patient sees of it is delayed and noisy."""

    def __init__(self, spec: TrialSpec, params: PatientParams, rng: np.random.Generator):
        self.spec, self.p, self.rng = spec, params, rng
        self.monitor = TaskMonitor(spec)
        self._seen: deque = deque()      # (t, q) history for the reaction delay
        self._next_plan_s = 0.0
        self.u_cmd = (0.0, 0.0, 0.0)     # wanted (before bandwidth, tremor, noise)
        self.selector = int(STOP)
        self._selector_goal = int(STOP)
        self._selector_at = 0.0          # when the selector can next move
        self._switched_at = -1e9         # when the selector last moved (sequential dwell)
        self.buttons = 0
        self._press_until = -1.0
        self._press_bit = 0
        self._next_press_s = params.arm_at_s
        self.enabled_at: float | None = None
        self._phase = "orient"           # TAC synergy: orient -> translate; stuck: via -> final (-> back)
        self._phase_target = -1
        self._finished_at: float | None = None
        self._stopped = False
        self.switches = 0
        self.fallbacks = 0               # TAC synergy: orient-then-translate stuck, the run-in way taken
        self._progress: deque = deque()  # (t, perceived wrist) at plans: is the wrist getting anywhere?
        self._unstick_until = -1.0
        self._back_to = 0.0
        self._relevel = False            # feeding, sequential: re-levelling the cup with the hand group

    # -- perception ----------------------------------------------------------------------------------
    def _perceived_q(self, t_s: float, q) -> tuple:
        self._seen.append((t_s, tuple(q[:5]), self.monitor.inside_now, self.monitor.index))
        due = t_s - self.p.reaction_s
        while len(self._seen) > 1 and self._seen[1][0] <= due:
            self._seen.popleft()
        return self._seen[0][1]

    def _perceive(self, q_seen):
        a, l = self.spec.geometry
        rng, p = self.rng, self.p
        pos = tuple(x + e for x, e in zip(wrist_point(q_seen, a, l), rng.normal(0.0, p.position_noise_m, 3)))
        h = [x + e for x, e in zip(hand_direction(q_seen), rng.normal(0.0, p.direction_noise_rad / math.sqrt(2), 3))]
        n = _norm(h)
        return pos, tuple(x / n for x in h)

    # -- one sample --------------------------------------------------------------------------------------
    def step(self, t_s: float, q, enabled: bool) -> None:
        self.monitor.update(t_s, q)
        q_seen = self._perceived_q(t_s, q)
        if enabled and self.enabled_at is None:
            self.enabled_at = t_s
            self.monitor.start(t_s)
        self._buttons(t_s, enabled)
        if self.enabled_at is None or self._stopped:
            self.u_cmd = (0.0, 0.0, 0.0)
            return
        if self.monitor.done:
            self._finish(t_s)
            return
        self._choose_mode(t_s)
        self._move_selector(t_s)
        # a target is seen a reaction time after it appears; plans are remade every correction_s
        if t_s < self.monitor.onset_s + self.p.reaction_s:
            if self.monitor.index == 0:
                self.u_cmd = (0.0, 0.0, 0.0)
            return
        if t_s < self._next_plan_s:
            return
        jitter = 1.0 + self.p.correction_jitter * (2.0 * self.rng.random() - 1.0)
        self._next_plan_s = t_s + self.p.correction_s * jitter
        if self.selector != self._selector_goal or t_s - self._switched_at < self._dwell():
            self.u_cmd = (0.0, 0.0, 0.0)  # nothing moves while the selector is being moved / the dwell runs
            return
        tgt = self.spec.targets[self.monitor.index]
        _, _, shown_inside, shown_index = self._seen[0]
        if shown_inside and shown_index == self.monitor.index:
            # the display shows the hand inside the target (as the TAC's target changes colour): hold still
            self.u_cmd = (0.0, 0.0, 0.0)
            return
        if self.spec.scheme == "sequential":
            self._plan_joints(tgt, q_seen)
        else:
            pos, h = self._perceive(q_seen)
            self._plan_wrist(tgt, pos, h)

    def _dwell(self) -> float:
        return self.spec.switch_dwell_s if self.spec.scheme == "sequential" else 0.0

    def _buttons(self, t_s: float, enabled: bool) -> None:
        if t_s < self._press_until:
            self.buttons = self._press_bit
            return
        self.buttons = 0
        if self.enabled_at is None and not self._stopped and t_s >= self._next_press_s:
            # ARM at neutral (u_cmd is zero until armed); pressed again if the rig did not come up
            self._press(t_s, ARM_BUTTON)
            self._next_press_s = t_s + self.p.press_s + self.p.arm_retry_s

    def _press(self, t_s: float, bit: int) -> None:
        self._press_bit = bit
        self._press_until = t_s + self.p.press_s
        self.buttons = bit

    def _finish(self, t_s: float) -> None:
        self.u_cmd = (0.0, 0.0, 0.0)
        if self._finished_at is None:
            self._finished_at = t_s
        if t_s - self._finished_at >= self.p.stop_after_s:
            self._selector_goal = int(STOP)
            self.selector = int(STOP)
            self._press(t_s, STOP_BUTTON)
            self._stopped = True

    # -- the selector ------------------------------------------------------------------------------------
    def _choose_mode(self, t_s: float) -> None:
        s = self.spec
        if s.scheme == "c0":
            goal = int(FIXED_HAND)   # any moving type: the host runs C0 with the hand fixed
        elif s.scheme == "synergy":
            # the run into a TAC target in TANGENTIAL (the hand turns to the wrist velocity), getting to
            # its start, backing out and carrying in TRANSLATORY (the hand keeps its world direction); stuck (the hand at the end of
            # its range stops the wrist: orientation_limit) while carrying, on in FIXED_HAND for a while
            if t_s < self._unstick_until:
                goal = int(FIXED_HAND)
            else:
                goal = int(TANGENTIAL if s.task == "tac" and self._phase in ("orient", "final") else TRANSLATORY)
        else:
            if self.selector == int(STOP):
                goal = 1
            else:
                return  # sequential: _plan_joints decides
        self._selector_goal = goal

    def _move_selector(self, t_s: float) -> None:
        if self.selector == self._selector_goal or t_s < self._selector_at:
            return
        if self.spec.scheme == "sequential" and self.selector != int(STOP):
            self.selector = self.selector % 3 + 1   # cyclic: 1 -> 2 -> 3 -> 1, one position per move
        else:
            self.selector = self._selector_goal
        self.switches += 1
        self._switched_at = t_s
        self._selector_at = t_s + self.p.select_s
        self.u_cmd = (0.0, 0.0, 0.0)

    # -- wrist-velocity schemes (synergy, c0) --------------------------------------------------------------
    def _stuck(self, t_s: float, pos) -> bool:
        """Asking for motion for a second and the wrist has moved less than 5 mm: something stops it."""
        self._progress.append((t_s, pos))
        while self._progress and self._progress[0][0] < t_s - 1.0:
            self._progress.popleft()
        first_t, first_p = self._progress[0]
        if t_s - first_t < 0.9 or _norm(_sub(pos, first_p)) > 0.005:
            return False
        self._progress.clear()
        return True

    def _plan_wrist(self, tgt: Target, pos, h) -> None:
        p, s = self.p, self.spec
        m = p.inside_margin
        if s.scheme == "synergy" and self.u_cmd[0] > 0 and self._stuck(self._next_plan_s, pos):
            if self._phase in ("orient", "translate"):
                self._phase = "via"             # the hand's range stops this way: the run-in way instead
                self.fallbacks += 1
            elif self._phase in ("via", "final"):
                self._start_back(tgt, pos, h)   # out along the direction in TRANSLATORY; in again: a fresh branch
            else:
                self._unstick_until = self._next_plan_s + 1.0
        if self._phase_target != self.monitor.index:
            self._phase_target = self.monitor.index
            self._phase = "orient" if (s.scheme == "synergy" and s.task == "tac" and tgt.direction) else "direct"
        if self._phase in ("orient", "translate"):
            self._orient_then_translate(tgt, pos, h)
            return
        if self._phase in ("via", "final", "back"):
            d = tgt.direction
            if self._phase == "via":
                via = tuple(c - self._run_in(h, d) * di for c, di in zip(tgt.position_m, d))
                e = _sub(via, pos)
                if _norm(e) < m * tgt.position_tol_m:
                    self._phase = "final"
                else:
                    self.u_cmd = self._u_for_velocity(self._velocity(e, tgt.position_tol_m))
                    return
            along = sum((c - x) * di for c, x, di in zip(tgt.position_m, pos, d))
            lateral = _norm(tuple((c - x) - along * di for c, x, di in zip(tgt.position_m, pos, d)))
            off = angle_between(h, d)
            if self._phase == "back":
                # a corrective sub-movement: back out along the direction, then in again (the hand
                # re-aligns with the wrist velocity as it travels)
                if along >= self._back_to:
                    self._phase = "final"
                else:
                    self.u_cmd = self._u_along(d, -self._speed(self._back_to - along + 0.01))
                    return
            if lateral > tgt.position_tol_m:
                self._phase = "via"     # off the line into the target: aim at the approach point again
                self.u_cmd = (0.0, 0.0, 0.0)
                return
            if along <= m * tgt.position_tol_m:
                if off > 0.9 * tgt.direction_tol_rad and along > -tgt.position_tol_m:
                    self._start_back(tgt, pos, h)
                self.u_cmd = (0.0, 0.0, 0.0)
                return
            # the last few centimetres slowly: the hand's regulators catch up with its reference only
            # while the wrist moves (the synergy level holds the hand at rest)
            self.u_cmd = self._u_along(d, min(self._speed(along), p.docking_speed_m_s))
            return
        e = _sub(tgt.position_m, pos)
        if _norm(e) < m * tgt.position_tol_m:
            self.u_cmd = (0.0, 0.0, 0.0)
            return
        self.u_cmd = self._u_for_velocity(self._velocity(e, tgt.position_tol_m))

    def _orient_then_translate(self, tgt: Target, pos, h) -> None:
        """TAC in synergy as the paper's movement types intend: first orient (TANGENTIAL: the hand turns
        to the wrist's velocity, its offset shrinking by blend_per_m per metre, so the wrist runs along the
        target's direction as far as the hand still has to turn), then carry the hand to the target in
        TRANSLATORY (it keeps the world direction it has). Off again by 0.9 x the tolerance: orient again."""
        p, d, m = self.p, tgt.direction, self.p.inside_margin
        off = angle_between(h, d)
        if self._phase == "orient":
            if off < 0.5 * m * tgt.direction_tol_rad:
                self._phase = "translate"   # _choose_mode moves the selector; nothing moves meanwhile
                self.u_cmd = (0.0, 0.0, 0.0)
            else:
                self.u_cmd = self._u_along(d, self._speed(off / self.spec.blend_per_m + 0.02))
            return
        if off > 0.9 * tgt.direction_tol_rad:
            self._phase = "orient"
            self.u_cmd = (0.0, 0.0, 0.0)
            return
        e = _sub(tgt.position_m, pos)
        self.u_cmd = (0.0, 0.0, 0.0) if _norm(e) < m * tgt.position_tol_m else \
            self._u_for_velocity(self._velocity(e, tgt.position_tol_m))

    def _run_in(self, h, d) -> float:
        """How far from the target the run in TANGENTIAL starts: the hand turns toward the wrist velocity by
        blend_per_m per metre travelled (the patient has learned this), so a hand far off needs a longer
        run; at least `approach_m`, at most 0.25 m."""
        return min(0.25, max(self.p.approach_m, angle_between(h, d) / self.spec.blend_per_m + 0.04))

    def _start_back(self, tgt: Target, pos, h=None) -> None:
        along = sum((c - x) * di for c, x, di in zip(tgt.position_m, pos, tgt.direction))
        self._phase = "back"
        run = self._run_in(h, tgt.direction) if h is not None else self.p.approach_m
        self._back_to = max(along + 0.03, run)

    def _speed(self, dist: float) -> float:
        return min(self.spec.v_max * self.p.u_max, self.p.speed_gain_per_s * dist)

    def _velocity(self, e, tol: float):
        n = _norm(e)
        s = self._speed(n)
        return tuple(x / n * s for x in e)

    def _u1(self, speed: float) -> float:
        """u1 for a wrist speed (m/s), through the host's rest deadband as the patient has learned it."""
        s = self.spec
        if abs(speed) < 1e-4:
            return 0.0
        v = s.v_w_rest + abs(speed) * (s.v_max - s.v_w_rest) / s.v_max
        return math.copysign(min(self.p.u_max, v / s.v_max), speed)

    def _u_angles(self, d) -> tuple[float, float]:
        s, lim = self.spec, self.p.u_max
        phi, theta = direction_angles(d)
        dphi = (phi - s.phi_center + math.pi) % (2 * math.pi) - math.pi
        return (max(-lim, min(lim, dphi / s.phi_range)),
                max(-lim, min(lim, (theta - s.theta_center) / s.theta_range)))

    def _u_for_velocity(self, v) -> tuple:
        n = _norm(v)
        if n < 1e-6:
            return (0.0, 0.0, 0.0)
        return (self._u1(n), *self._u_angles(v))

    def _u_along(self, d, speed: float) -> tuple:
        """Along direction d at a signed speed: backwards is aiming the other way (u1 >= 0), which the
        patient does in TRANSLATORY so the hand keeps pointing along d."""
        if speed >= 0:
            return (self._u1(speed), *self._u_angles(d))
        return (self._u1(-speed), *self._u_angles(tuple(-x for x in d)))

    # -- the sequential scheme: joint groups ---------------------------------------------------------------
    def _residual(self, tgt: Target, q, h0=UP) -> np.ndarray:
        a, l = self.spec.geometry
        p = wrist_point(q, a, l)
        r = [(x - c) / tgt.position_tol_m for x, c in zip(p, tgt.position_m)]
        h = hand_direction(q)
        if tgt.direction is not None:
            r += [(x - c) / tgt.direction_tol_rad for x, c in zip(h, tgt.direction)]
        if self.spec.level:
            r += [(x - c) / math.radians(8.0) for x, c in zip(h, h0)]   # the patient keeps the cup within ~8 deg
        return np.array(r)

    def _plan_joints(self, tgt: Target, q_true_seen) -> None:
        p = self.p
        q = np.array(q_true_seen) + self.rng.normal(0.0, p.joint_noise_rad, 5)
        r = self._residual(tgt, q)
        pos_err = _norm(r[:3]) * tgt.position_tol_m
        dir_ok = True
        if tgt.direction is not None:
            dir_ok = angle_between(hand_direction(q), tgt.direction) < p.inside_margin * tgt.direction_tol_rad
        if pos_err < p.inside_margin * tgt.position_tol_m and dir_ok and not self.spec.level:
            self.u_cmd = (0.0, 0.0, 0.0)
            return
        if self.spec.level and pos_err < p.inside_margin * tgt.position_tol_m:
            self.u_cmd = (0.0, 0.0, 0.0)
            return
        jac = np.empty((len(r), 5))
        eps = 1e-4
        for j in range(5):
            dq = np.zeros(5)
            dq[j] = eps
            jac[:, j] = (self._residual(tgt, q + dq) - self._residual(tgt, q - dq)) / (2 * eps)
        if self.spec.level:
            self._plan_carry(q, r, jac)
            return
        e0 = float(r @ r)
        gains = []
        steps = []
        for joints in self.spec.groups:
            jg = jac[:, list(joints)]
            step = -np.linalg.solve(jg.T @ jg + 1e-3 * np.eye(len(joints)), jg.T @ r)
            step = np.clip(step, -0.6, 0.6)
            gains.append(e0 - float(np.sum((r + jg @ step) ** 2)))
            steps.append(step)
        cur = self.selector - 1
        best = int(np.argmax(gains))
        if gains[cur] < 0.35 * gains[best] or gains[cur] <= 1e-3 * max(e0, 1e-9):
            if best != cur:
                self._selector_goal = best + 1
                self.u_cmd = (0.0, 0.0, 0.0)
                return
        self._drive_group(cur, steps[cur])

    def _plan_carry(self, q, r, jac) -> None:
        """Feeding, sequential: no joint group can carry the cup and keep it level at once (gamma_w is in
        the hand group, the carrying joints beta_s and gamma_e tilt it). The patient carries with the
        shoulder or elbow group, on the position alone, until the cup leans `level_keep_rad` (a move is
        cut where it would lean further), then re-levels with the hand group, on the tilt alone, to within
        `level_done_rad`, and carries on: every re-levelling costs selector moves and dwells."""
        p = self.p
        tilt = angle_between(hand_direction(q), UP)
        if self._relevel and tilt <= p.level_done_rad:
            self._relevel = False
        elif not self._relevel and tilt >= 0.95 * p.level_keep_rad:
            self._relevel = True
        hand = next(k for k, g in enumerate(self.spec.groups) if 4 in g)
        # the residual's rows: the position first, the level last (_residual)
        rows = slice(len(r) - 3, None) if self._relevel else slice(0, 3)
        rr = r[rows]
        e0 = float(rr @ rr)
        steps, gains = {}, {}
        for k, joints in enumerate(self.spec.groups):
            if (k == hand) != self._relevel:
                continue
            jg = jac[rows, list(joints)]
            step = np.clip(-np.linalg.solve(jg.T @ jg + 1e-3 * np.eye(len(joints)), jg.T @ rr), -0.6, 0.6)
            if not self._relevel:
                step = self._level_kept(q, joints, step)
            steps[k] = step
            gains[k] = e0 - float(np.sum((rr + jg @ step) ** 2))
        best = max(gains, key=gains.get)
        cur = self.selector - 1
        if (cur not in gains or gains[best] > 0 and gains[cur] < 0.35 * gains[best]) and best != cur:
            self._selector_goal = best + 1
            self.u_cmd = (0.0, 0.0, 0.0)
            return
        self._drive_group(cur, steps[cur])

    def _level_kept(self, q, joints, step) -> np.ndarray:
        """The part of a carrying step the patient expects to keep the cup within `level_keep_rad` of
        vertical (tilt grows along the step); nothing of it if the cup leans that far already."""
        keep = self.p.level_keep_rad

        def tilt(frac):
            qq = np.array(q, dtype=float)
            qq[list(joints)] += frac * step
            return angle_between(hand_direction(qq), UP)

        if tilt(1.0) <= keep:
            return step
        lo, hi = 0.0, 1.0
        for _ in range(12):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if tilt(mid) <= keep else (lo, mid)
        return lo * step

    def _drive_group(self, cur: int, step) -> None:
        """u2, u3 for the selected group's planned step, covered in a sub-movement of ~2 / speed gain s."""
        p = self.p
        us = [0.0, 0.0]
        tau = 2.0 / p.speed_gain_per_s
        for k, (slot, dq) in enumerate(zip(self.spec.groups[cur], step)):
            us[k] = max(-p.u_max, min(p.u_max, dq / tau / self.spec.joint_rate[slot]))
        self.u_cmd = (0.0, us[0], us[1])


class PatientBoard(TransducerBoard):
    """The transducer board with the simulated patient behind it: same frames, same raw mapping."""

    def __init__(self, spec: TrialSpec, seed: int, controller, params: PatientParams | None = None):
        super().__init__(_NEUTRAL, seed, noise_std=0.0, tremor_amp=0.0)
        self.params = params or PatientParams()
        self.controller = controller
        self.rng = np.random.Generator(np.random.PCG64([int(seed) & 0xFFFFFFFF, 0x9A71]))
        self.patient = Patient(spec, self.params, np.random.Generator(np.random.PCG64([int(seed) & 0xFFFFFFFF, 0x9A72])))
        self._lp = [0.0, 0.0, 0.0]
        self._last_t: float | None = None
        self._tremor_phase = self.rng.uniform(0.0, 2 * math.pi, 3)

    def sample(self, t_s: float, now_us: int):
        c, p = self.controller, self.params
        pt = self.patient
        pt.step(t_s, c.plant.q, c.state == ENABLED)
        dt = 0.0 if self._last_t is None else max(0.0, t_s - self._last_t)
        self._last_t = t_s
        k = 1.0 - math.exp(-2 * math.pi * p.bandwidth_hz * dt)   # the person's own bandwidth
        us = []
        for i, src in enumerate((p.shoulder, p.head, p.head)):
            self._lp[i] += k * (pt.u_cmd[i] - self._lp[i])
            tremor = p.tremor_amp * math.sin(2 * math.pi * p.tremor_hz * t_s + self._tremor_phase[i])
            u = self._lp[i] + tremor + self.rng.normal(0.0, src.noise_std)
            us.append(round(u / src.resolution) * src.resolution)
        us.append(self.rng.normal(0.0, p.head.noise_std))   # the spare channel: at rest
        return self.frame(us, pt.buttons, pt.selector, now_us)


def _neutral_scenario():
    from armbridge.firmware_sim.scenarios import Sample, Scenario
    return Scenario("patient", [Sample(0.0, 0.0, 0.0, 0.0, 0, int(STOP))])


_NEUTRAL = _neutral_scenario()
