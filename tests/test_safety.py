"""The safety state machine: the arm is ACTIVE only after an explicit, checked arm request."""

import pytest

from armbridge.config import DaemonConfig
from armbridge.daemon.safety import Observation, State, Supervisor

MS = 1_000_000


def healthy(now_ns, **kw):
    base = dict(now_ns=now_ns, peers_up=True, state_age_s=0.002, transducer_age_s=0.002,
                controller_enabled=True, neutral=True)
    base.update(kw)
    return Observation(**base)


def connected(cfg=None):
    sup = Supervisor(cfg or DaemonConfig(arm_neutral_hold_s=0.3))
    sup.update(healthy(0))
    assert sup.state is State.DISARMED
    return sup


def armed(cfg=None):
    sup = connected(cfg)
    sup.update(healthy(400 * MS))
    sup.request_arm("button")
    sup.update(healthy(401 * MS))
    assert sup.state is State.ACTIVE
    return sup


def test_starts_disconnected_and_needs_heartbeats_and_state():
    """No peers heard: stays DISCONNECTED, and an arm request is refused."""
    sup = Supervisor(DaemonConfig())
    sup.request_arm("cli")
    out = sup.update(Observation(now_ns=0, peers_up=False, peers_reason="no heartbeat"))
    assert sup.state is State.DISCONNECTED
    assert [t.event for t in out] == ["arm_refused"]
    sup.update(Observation(now_ns=1, peers_up=True, state_age_s=None))
    assert sup.state is State.DISCONNECTED, "heartbeats alone are not enough: joint state must arrive"
    sup.update(healthy(2))
    assert sup.state is State.DISARMED


def test_links_up_never_arms_by_itself():
    """Healthy links and neutral inputs for a long time do not arm the arm."""
    sup = connected()
    for i in range(1, 100):
        sup.update(healthy(i * 100 * MS))
    assert sup.state is State.DISARMED and not sup.want_enabled


def test_arm_refused_with_non_neutral_input():
    sup = connected()
    sup.update(healthy(400 * MS, neutral=False))
    sup.request_arm("button")
    out = sup.update(healthy(401 * MS, neutral=False))
    assert sup.state is State.DISARMED
    assert out[0].event == "arm_refused" and "neutral" in out[0].reason


def test_arm_refused_until_neutral_held():
    """Neutral must be held for arm_neutral_hold_s; a shorter hold is refused with the figure."""
    sup = connected(DaemonConfig(arm_neutral_hold_s=0.3))
    sup.update(healthy(10 * MS, neutral=False))
    sup.update(healthy(20 * MS))            # neutral from 20 ms
    sup.request_arm("command")
    out = sup.update(healthy(200 * MS))     # held 180 ms
    assert sup.state is State.DISARMED and "0.18 s" in out[0].reason
    sup.request_arm("command")
    sup.update(healthy(330 * MS))           # held 310 ms
    assert sup.state is State.ACTIVE


@pytest.mark.parametrize("fault_kw, words", [
    (dict(state_age_s=0.2), "stale joint state"),
    (dict(transducer_age_s=0.5), "stale transducer"),
    (dict(peers_up=False, peers_reason="no heartbeat from motor controller"), "link down"),
    (dict(controller_fault="firmware fault"), "controller fault"),
    (dict(input_fault="non-finite joint state"), "non-finite"),
    (dict(input_fault="limit violation: E at 3.200 rad"), "limit violation"),
])
def test_each_fault_trigger_goes_to_fault(fault_kw, words):
    """Every fault condition in ACTIVE gives FAULT with a reason naming it, and wants the drive off."""
    sup = armed()
    out = sup.update(healthy(500 * MS, **fault_kw))
    assert sup.state is State.FAULT and not sup.want_enabled
    assert out[0].event == "fault" and words in out[0].reason
    assert sup.faults[-1].reason == out[0].reason


def test_fault_never_clears_by_itself():
    """After a fault, healthy observations (e.g. after a reconnect) leave the state in FAULT."""
    sup = armed()
    sup.update(healthy(500 * MS, peers_up=False))
    assert sup.state is State.FAULT
    for i in range(6, 50):
        sup.update(healthy(i * 100 * MS))
    assert sup.state is State.FAULT


def test_rearm_after_fault_needs_request_and_checks():
    sup = armed()
    sup.update(healthy(500 * MS, controller_fault="e-stop"))
    sup.request_arm("cli")
    out = sup.update(healthy(600 * MS, controller_fault="e-stop"))
    assert sup.state is State.FAULT and out[0].event == "arm_refused"
    sup.request_arm("cli")
    sup.update(healthy(1000 * MS))
    assert sup.state is State.ACTIVE


def test_controller_must_enable_in_time():
    cfg = DaemonConfig(enable_timeout_s=0.2, arm_neutral_hold_s=0.0)
    sup = connected(cfg)
    sup.request_arm("button")
    sup.update(healthy(10 * MS, controller_enabled=False))
    assert sup.state is State.ACTIVE
    sup.update(healthy(100 * MS, controller_enabled=False))
    assert sup.state is State.ACTIVE
    out = sup.update(healthy(300 * MS, controller_enabled=False))
    assert sup.state is State.FAULT and "not enabled" in out[0].reason


def test_stop_request_disarms():
    sup = armed()
    out = sup.update(healthy(500 * MS, stop_request="patient stop button"))
    assert sup.state is State.DISARMED and "patient stop" in out[0].reason


def test_a_failed_recording_refuses_every_arm_request_and_faults_an_active_rig():
    """Nothing moves unrecorded: with the recording failed (disk full), an arm request is refused naming
    it, from DISARMED and from FAULT, and an ACTIVE rig faults by itself. (Base: after the FAULT, `armbridge
    arm` was ACCEPTED, the drive enabled, and the next tick faulted again, each time.)"""
    failed = "recording failed: disk full"
    sup = connected()
    sup.update(healthy(400 * MS, recording=failed))
    sup.request_arm("cli")
    out = sup.update(healthy(401 * MS, recording=failed))
    assert sup.state is State.DISARMED and out[0].event == "arm_refused" and failed in out[0].reason
    sup = armed()
    out = sup.update(healthy(500 * MS, recording=failed))
    assert sup.state is State.FAULT and failed in out[0].reason
    sup.request_arm("cli")
    out = sup.update(healthy(900 * MS, recording=failed))
    assert sup.state is State.FAULT and out[0].event == "arm_refused" and failed in out[0].reason
    assert not sup.want_enabled


def test_force_fault_from_any_state():
    sup = connected()
    out = sup.force_fault("recording failed: disk full", 5)
    assert sup.state is State.FAULT and out[0].reason.startswith("recording failed")
    assert sup.force_fault("again", 6) == []


def _fault(sup):
    sup.update(healthy(500 * MS, state_age_s=1.0))
    assert sup.state is State.FAULT
    return sup


@pytest.mark.parametrize("make", [connected, lambda: _fault(armed())], ids=["DISARMED", "FAULT"])
@pytest.mark.parametrize("stop", [dict(stop_request="operator command"), dict(stop_held=True)],
                         ids=["stop_request", "stop_held"])
def test_stop_wins_over_an_arm_request_in_the_same_observation(make, stop):
    """Arm and stop in one observation, in every state that could arm: refused, stays put."""
    sup = make()
    before = sup.state
    sup.update(healthy(900 * MS))
    sup.request_arm("button")
    out = sup.update(healthy(901 * MS, **stop))
    assert sup.state is before
    assert [t.event for t in out] == ["arm_refused"] and "refused" in out[0].reason


def test_a_stop_cancels_a_pending_arm_whatever_the_order_within_the_observation():
    """The request arrives first, the stop second (both before the next update): stop wins."""
    sup = connected()
    sup.update(healthy(400 * MS))
    sup.request_arm("cli")
    sup.update(healthy(401 * MS, stop_request="patient stop button"))
    assert sup.state is State.DISARMED
    sup.update(healthy(402 * MS))
    assert sup.state is State.DISARMED, "the cancelled request must not be judged later"


def test_a_held_stop_disarms_an_active_arm():
    sup = armed()
    sup.update(healthy(402 * MS, stop_held=True))
    assert sup.state is State.DISARMED


def test_disarmed_needs_the_drive_confirmed_disabled():
    """Heartbeats and state alone do not make DISARMED while the controller is not confirmed disabled."""
    sup = Supervisor(DaemonConfig())
    sup.update(healthy(0, drive_disabled=False))
    assert sup.state is State.DISCONNECTED
    sup.update(healthy(1, drive_disabled=True))
    assert sup.state is State.DISARMED


def test_an_unconfirmed_disable_is_an_alarm_and_refuses_arming():
    sup = connected()
    out = sup.update(healthy(400 * MS, drive_alarm="controller not confirmed disabled 0.50 s after disable"))
    assert [t.event for t in out] == ["alarm"] and sup.reason.startswith("controller not confirmed")
    assert sup.update(healthy(401 * MS, drive_alarm=sup.reason)) == []  # said once, not every update
    sup.request_arm("button")
    out = sup.update(healthy(402 * MS, drive_alarm="controller not confirmed disabled 0.50 s after disable"))
    assert sup.state is State.DISARMED and out[-1].event == "arm_refused"


def test_a_calibration_that_stops_agreeing_while_active_faults():
    """The controller answers a re-read with another calibration (or a reset check waits again): the
    host's angles can no longer be trusted, so an ACTIVE rig faults."""
    sup = armed()
    sup.update(healthy(402 * MS, calibration="controller calibration mismatch: S2 encoder sign: controller -1, "
                                             "host config +1"))
    assert sup.state is State.FAULT and "S2 encoder sign" in sup.reason
