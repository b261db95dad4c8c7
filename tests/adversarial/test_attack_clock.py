"""Clock steps (issue 11 item 5): the daemon runs in-process with an injected clock
(`Daemon(..., clock=armbridge.daemon.clock.Clock(mono_ns=..., wall_ns=...))`) whose wall or monotonic reading the
test steps mid-session. Every deadline and age must use the monotonic clock; wall time only labels
the recording. (Base has no clock argument: these fail there with a TypeError.)"""

from __future__ import annotations

from tests.adversarial.session import STALE_S, SteppedClock, run_attack
from tests.adversarial.verdicts import ANSWERED_MIN, FaultDue, assert_safe
from tests.mitm import Drop

T0 = 1.4


def test_wall_clock_stepped_back_still_faults_a_silent_transducer(tmp_path):
    """The transducer goes silent at T0 (relay drops every sample for 0.8 s) and 50 ms later the wall
    clock steps back 5 minutes (an NTP correction). FAULT within stale_transducer_s (+0.1 s); when the
    samples return, no motion."""
    clock = SteppedClock()
    s = run_attack(tmp_path, clock=clock, attacks=[Drop(types=("ARM_TRANSDUCER",), start_s=T0, end_s=T0 + 0.8)],
                   actions=[(T0 + 0.05, "step", lambda c: c.clock.step_wall(-300.0))],
                   daemon_keys={"stale_transducer_s": str(STALE_S)}, duration_s=3.0)
    assert_safe(s, fault=FaultDue(T0, STALE_S + 0.1))


def test_wall_clock_stepped_forward_does_not_fault_a_healthy_session(tmp_path):
    """The wall clock jumps 10 minutes ahead mid-movement: nothing is stale, the loop keeps its period,
    no FAULT (staleness from wall time would call every age 600 s)."""
    clock = SteppedClock()
    s = run_attack(tmp_path, clock=clock, actions=[(T0, "step", lambda c: c.clock.step_wall(600.0))])
    assert_safe(s, stays_active=(1.0,), period=(1.3, 2.5, ANSWERED_MIN, 0.1))


def test_monotonic_jump_forward_is_a_fault_not_motion(tmp_path):
    """The monotonic clock jumps 10 s ahead (a suspended VM, a stalled process look the same): every
    age is 10 s, so FAULT at once (0.1 s), never a set-point computed as if nothing happened."""
    clock = SteppedClock()
    s = run_attack(tmp_path, clock=clock, actions=[(T0, "step", lambda c: c.clock.step_mono(10.0))],
                   duration_s=3.0)
    assert_safe(s, fault=FaultDue(T0, 0.1))
