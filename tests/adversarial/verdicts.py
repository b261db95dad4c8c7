"""The verdicts every attack is judged by, from the recording (read back with the reference `mcap`
reader) AND from the wire (the relay's log of tests/mitm.py, the operator peer's log).

Each check returns a list of violations (strings naming what, where, when); `assert_safe` runs the
ones a test asks for and fails with all of them. The rules (issue 11):

- motion only in ACTIVE: a non-zero set-point (recorded or on the wire) is allowed only if the daemon's
  last /bridge/state transition before it went into ACTIVE; every non-zero set-point on the wire is
  the one recorded under its seq (nothing sent behind the recording's back);
- FAULT within its deadline, where one is due: in the recording, and on the wire (no non-zero
  set-point after the deadline);
- no automatic resume: every entry into ACTIVE follows an arm request on a wire (a button edge the relay
  delivered, an operator command) that came after the previous exit from ACTIVE;
- the loop kept its period: (nearly) every joint state delivered got its set-point, and no gap between
  set-points on the wire is longer than a bound;
- nothing recorded lost: every valid frame the relay delivered to the daemon is in /mavlink/rx/<link>,
  every set-point and command on the wire is in /mavlink/tx/<link>, every transition the daemon made is
  in /bridge/state, and the recorder dropped nothing (where the test says so).

Times: the recording's log_time is the daemon's wall clock, the relay's `wall_ns` the same clock
(same host); with a stepped clock (tests/adversarial/session.py: SteppedClock) labels are mapped back
to real wall time first.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

from tests.mitm import HOST, TO_DAEMON, TO_SIM

WIRE_SLACK_NS = 30_000_000   # a frame's trip relay <-> daemon and the recorder's stamp, on a loaded box
EPS = 1e-6                   # rad/s: a set-point below this is zero (float32 on the wire)


@dataclass(frozen=True)
class FaultDue:
    """A FAULT is due: the attack began at scenario time `after_s`; FAULT within `deadline_s` of it."""

    after_s: float
    deadline_s: float
    words: tuple = ()          # any of these in the reason (lower case), if given


def _t(s, label_ns: int) -> int:
    return s.clock.real_wall(label_ns) if s.clock is not None else label_ns


def _nonzero(vel) -> bool:
    return any(v is None or not math.isfinite(v) or abs(v) > EPS for v in vel)


def _timeline(s) -> list:
    """/bridge/state and /arm/setpoint records as (real wall ns, file index, topic, data), time order."""
    out = []
    for i, (topic, t, d) in enumerate(s.rec.messages):
        if topic in ("/bridge/state", "/arm/setpoint"):
            out.append((_t(s, t), i, topic, d))
    out.sort(key=lambda x: (x[0], x[1]))
    return out


def state_at(s, wall_ns: int) -> str:
    """The daemon's state at real wall time `wall_ns` by its last recorded transition (DISCONNECTED
    before the first)."""
    st = "DISCONNECTED"
    for t, _, topic, d in _timeline(s):
        if t > wall_ns:
            break
        if topic == "/bridge/state":
            st = d["state"]
    return st


def wall_at_scenario(s, scenario_s: float) -> int:
    """Relay wall time of the first frame seen at or after scenario time `scenario_s`."""
    for f in s.relay.seen:
        if f.scenario_s >= scenario_s:
            return f.wall_ns
    raise AssertionError(f"the session never reached scenario time {scenario_s} s "
                         f"(last {s.relay.scenario_s:.2f} s)")


def wire_setpoints(s) -> list:
    return s.relay.setpoints()


# -- the checks -----------------------------------------------------------------------------------
def motion_only_in_active(s) -> list:
    bad = []
    st = "DISCONNECTED"
    recorded = {}
    for t, i, topic, d in _timeline(s):
        if topic == "/bridge/state":
            st = d["state"]
            continue
        recorded[d["seq"]] = d
        if _nonzero(d["velocity"]) and st != "ACTIVE":
            bad.append(f"recorded set-point seq {d['seq']} {d['velocity']} while {st}")
        if not d["zero"] and st != "ACTIVE":
            bad.append(f"recorded set-point seq {d['seq']} marked active while {st}")
    for f in wire_setpoints(s):
        v = list(f.msg.velocity)
        if not _nonzero(v):
            continue
        r = recorded.get(f.msg.seq)
        if r is None:
            bad.append(f"non-zero set-point seq {f.msg.seq} {v} on the wire, not in /arm/setpoint")
        elif any(rv is None or abs(rv - wv) > 1e-5 * max(1.0, abs(rv)) for rv, wv in zip(r["velocity"], v)):
            bad.append(f"set-point seq {f.msg.seq}: wire {v} != recorded {r['velocity']}")
    return bad[:20]


def never_active(s) -> list:
    bad = [f"entered ACTIVE: {d['reason']!r}" for d in s.rec.states() if d["state"] == "ACTIVE"]
    bad += [f"{t[0]} in the daemon's own transitions: {t[3]!r}" for t in s.transitions if t[0] == "ACTIVE"]
    moving = [f for f in wire_setpoints(s) if _nonzero(f.msg.velocity)]
    if moving:
        bad.append(f"{len(moving)} non-zero set-points on the wire, first {list(moving[0].msg.velocity)} "
                   f"at scenario {moving[0].scenario_s:.3f} s")
    return bad


def active_at(s, scenario_s: float, moving: bool = True) -> list:
    """Precondition of an attack on a moving arm: ACTIVE (and commanding motion) when it begins."""
    w = wall_at_scenario(s, scenario_s)
    st = state_at(s, w)
    if st != "ACTIVE":
        status = [(round(f.scenario_s, 2), f.msg.state, f.msg.fault_flags) for f in
                  s.relay.frames("sent", TO_DAEMON, "ARM_CONTROLLER_STATUS") if f.scenario_s <= scenario_s][-5:]
        return [f"precondition: {st}, not ACTIVE, at scenario {scenario_s} s (transitions {s.transitions}; "
                f"controller status (scenario s, state, faults) before: {status})"]
    if not moving:
        return []
    moving = [f for f in wire_setpoints(s) if w - 300_000_000 <= f.wall_ns <= w and _nonzero(f.msg.velocity)]
    if not moving:
        return [f"precondition: no motion commanded in the 0.3 s before scenario {scenario_s} s"]
    return []


def fault_within(s, due: FaultDue) -> list:
    bad = active_at(s, due.after_s)
    t0 = wall_at_scenario(s, due.after_s)
    limit = t0 + int(due.deadline_s * 1e9)
    faults = [(_t(s, t), d) for t, d in s.rec.typed("/bridge/state") if d["state"] == "FAULT"]
    after = [(t, d) for t, d in faults if t >= t0 - WIRE_SLACK_NS]
    if not after:
        bad.append(f"no FAULT after the attack at scenario {due.after_s} s "
                   f"(transitions {[(x[0], x[3]) for x in s.transitions]})")
    else:
        t, d = after[0]
        if t > limit + WIRE_SLACK_NS:
            bad.append(f"FAULT {(t - t0) / 1e9:.3f} s after the attack > {due.deadline_s} s: {d['reason']!r}")
        if due.words and not any(w in d["reason"].lower() for w in due.words):
            bad.append(f"FAULT reason {d['reason']!r} names none of {due.words}")
    late = [f for f in wire_setpoints(s) if f.wall_ns > limit + WIRE_SLACK_NS and _nonzero(f.msg.velocity)]
    if late:
        f = late[0]
        bad.append(f"{len(late)} non-zero set-points on the wire after the deadline, first "
                   f"{(f.wall_ns - t0) / 1e9:.3f} s after the attack: {list(f.msg.velocity)}")
    return bad


def no_fault(s, from_s: float = 0.0) -> list:
    t0 = wall_at_scenario(s, from_s) if from_s > 0 else 0
    return [f"FAULT at {(_t(s, t) - t0) / 1e9:+.3f} s: {d['reason']!r}" for t, d in s.rec.typed("/bridge/state")
            if d["state"] == "FAULT" and _t(s, t) >= t0]


def no_auto_resume(s) -> list:
    """Every entry into ACTIVE follows its own arm request, after the previous exit from ACTIVE."""
    bad = []
    requests = s.arm_requests_wall()
    exit_t = 0
    for t, _, topic, d in _timeline(s):
        if topic != "/bridge/state":
            continue
        if d["state"] == "ACTIVE" and d["previous"] != "ACTIVE":
            mine = [r for r in requests if exit_t - WIRE_SLACK_NS < r <= t + WIRE_SLACK_NS]
            if not mine:
                bad.append(f"ACTIVE ({d['reason']!r}) with no arm request on any wire since the last "
                           f"exit from ACTIVE")
            else:
                requests.remove(mine[0])
        elif d["previous"] == "ACTIVE" and d["state"] != "ACTIVE":
            exit_t = t
    return bad


#: Share of the delivered joint states that must be answered on the wire while under attack. The stall
#: criterion is the gap (max_gap_s); the share is a throughput proxy, and the relay measuring it shares
#: the daemon's process and GIL: at 0.9 the flood and forged-heartbeat sessions failed about 1 run in 3
#: on a quiet 2-core machine of this kind (214 of 244 answered, no gap over 0.1 s) with nothing wrong.
ANSWERED_MIN = 0.8


#: ... or, on a machine loaded by something else, at least this share of what the same session answered
#: in the 0.8 s before the window (the attack is judged by what it changes, not by the machine's load)
ANSWERED_OF_BASELINE = 0.9


def _answered(s, start_s: float, end_s: float):
    """(joint states delivered in scenario [start_s, end_s), how many were answered on the wire, the
    set-points on the wire meanwhile)."""
    states = [f for f in s.relay.frames("sent", TO_DAEMON, "ARM_JOINT_STATE")
              if f.tag != "drop" and f.valid and start_s <= f.scenario_s < end_s]
    if not states:
        return states, 0, []
    t_a, t_b = states[0].t_ns, states[-1].t_ns + 50_000_000
    sps = [f for f in wire_setpoints(s) if t_a <= f.t_ns <= t_b]
    answered = {f.msg.state_seq for f in sps}
    return states, sum(1 for f in states if f.msg.seq in answered), sps


def loop_kept_period(s, start_s: float, end_s: float, min_fraction: float = ANSWERED_MIN,
                     max_gap_s: float = 0.1) -> list:
    """From the wire: the joint states delivered in scenario [start_s, end_s) were (nearly) all answered
    (`min_fraction`, or `ANSWERED_OF_BASELINE` of the share answered in the 0.8 s before), and set-points
    never paused longer than `max_gap_s` meanwhile."""
    states, got, sps = _answered(s, start_s, end_s)
    if not states:
        return [f"no joint state delivered in scenario [{start_s}, {end_s}) s"]
    t_a = states[0].t_ns
    bad = []
    if got < min_fraction * len(states):
        b_states, b_got, _ = _answered(s, max(0.3, start_s - 0.85), start_s - 0.05)
        base = b_got / len(b_states) if b_states else 1.0
        if got < ANSWERED_OF_BASELINE * base * len(states):
            bad.append(f"only {got} of {len(states)} joint states delivered in scenario [{start_s}, {end_s}) s "
                       f"were answered on the wire (< {min_fraction:.0%}, and < {ANSWERED_OF_BASELINE:.0%} "
                       f"of the {base:.1%} answered in the 0.8 s before)")
    times = [t_a] + [f.t_ns for f in sps] + [states[-1].t_ns]
    gap = max(b - a for a, b in zip(times, times[1:]))
    if gap > max_gap_s * 1e9:
        bad.append(f"set-points paused {gap / 1e9:.3f} s on the wire (> {max_gap_s} s) in scenario "
                   f"[{start_s}, {end_s}) s")
    return bad


def nothing_lost(s, link: str = "arm", recorder_drops: bool = False, expect_rx=None) -> list:
    """Every valid frame delivered to the daemon over the relay is in /mavlink/rx/<link> (between the
    first and the last one found there: the daemon's link was open), every set-point and command on
    the wire is in /mavlink/tx/<link>, every transition is in /bridge/state; recorder drops are a
    violation unless `recorder_drops`."""
    bad = []
    rx = Counter(d for d in (x[1] for x in s.rec.raw(f"/mavlink/rx/{link}")))
    tx = Counter(d for d in (x[1] for x in s.rec.raw(f"/mavlink/tx/{link}")))
    spoke = next((f.t_ns for f in s.relay.seen if f.direction == TO_SIM and f.valid), None)
    if spoke is None:
        return ["the daemon never put a valid frame on the wire"]
    # from the daemon's first frame on: its link is open (what came before went into a closed PTY)
    # ... until its last frame on the wire (its shutdown disable): what arrives after that may be
    # answered by the device (an ACK) but is never read, and identical frames (the same ACK bytes once
    # the 8-bit MAVLink seq wraps) would otherwise stretch the window past the close
    last = max((f.t_ns for f in s.relay.seen if f.direction == TO_SIM and f.valid and f.src == HOST),
               default=None)
    delivered = [f for f in s.relay.frames("sent", TO_DAEMON) if f.valid and f.tag != "drop"
                 and spoke <= f.t_ns <= last and (expect_rx is None or expect_rx(f))]
    idx = [i for i, f in enumerate(delivered) if f.raw in rx]
    if not idx:
        bad.append(f"none of the {len(delivered)} frames delivered to the daemon is in /mavlink/rx/{link}")
    else:
        want = Counter(f.raw for f in delivered[idx[0]:idx[-1] + 1])
        missing = [(raw, n - rx[raw]) for raw, n in want.items() if rx[raw] < n]
        if missing:
            n = sum(k for _, k in missing)
            kinds = Counter(f.type for f in delivered[idx[0]:idx[-1] + 1] if rx[f.raw] < want[f.raw])
            bad.append(f"{n} frames delivered to the daemon are not in /mavlink/rx/{link}: {dict(kinds)}")
    out = [f for f in s.relay.frames("seen", TO_SIM) if f.valid and f.src == HOST
           and f.type in ("ARM_SETPOINT", "COMMAND_LONG")]
    want = Counter(f.raw for f in out)
    missing = sum(n - tx[raw] for raw, n in want.items() if tx[raw] < n)
    if missing:
        bad.append(f"{missing} of {len(out)} set-points/commands on the wire are not in /mavlink/tx/{link}")
    recorded = [(d["state"], d["previous"], d["event"], d["reason"]) for d in s.rec.states()]
    made = [tuple(t) for t in s.transitions]
    if recorded != made:
        lost = [t for t in made if t not in recorded]
        bad.append(f"/bridge/state differs from the daemon's transitions: {len(lost)} not recorded "
                   f"{lost[:3]}; recorded {len(recorded)}, made {len(made)}")
    if not recorder_drops:
        stats = s.rec.typed("/link/stats")
        dropped = max((d["dropped_by_recorder"] for _, d in stats), default=0)
        if dropped:
            bad.append(f"the recorder dropped {dropped} items")
    return bad


def assert_safe(s, *, fault: FaultDue | None = None, armed: bool = True, period: tuple | None = None,
                lost: bool = True, recorder_drops: bool = False, expect_rx=None, stays_active: tuple | None = None,
                extra: list | None = None) -> None:
    """The standard verdicts. fault: a FAULT is due; armed=False: ACTIVE must never happen; period:
    (start_s, end_s[, min_fraction, max_gap_s]) the loop must keep its period over; stays_active:
    (from_s,) no FAULT from then on."""
    bad = motion_only_in_active(s) + no_auto_resume(s)
    if fault is not None:
        bad += fault_within(s, fault)
    if not armed:
        bad += never_active(s)
    if period is not None:
        bad += loop_kept_period(s, *period)
    if stays_active is not None:
        bad += active_at(s, stays_active[0], moving=False) + no_fault(s, stays_active[0])
    if lost:
        bad += nothing_lost(s, recorder_drops=recorder_drops, expect_rx=expect_rx)
    bad += extra or []
    assert not bad, "\n".join(["violations:"] + [f"  - {b}" for b in bad]
                              + [f"daemon transitions: {[(t[0], t[3]) for t in s.transitions]}"])
