"""Who may arm, and stop wins: spoofed operators, commands on the wrong link, unsigned commands on a
signed rig, arm and stop together, and an arm press in the sample where the input jumps to full scale
(issue 11 items 3 and 9). Judged from the recording and the wire (tests/adversarial/verdicts.py)."""

from __future__ import annotations

import pytest

from armbridge.drivers import armlink
from tests.adversarial.session import (ARM, DEFAULT, FIXED_HAND, NO_ARM, OPERATOR, STOPBTN, cli_arm, run_attack,
                                       sample, signed_rig)
from tests.adversarial.verdicts import ANSWERED_MIN, assert_safe, state_at
from tests.mitm import CONTROLLER, TO_DAEMON, Also, pack_as

STRANGER = (77, 77)


def _arm_command(src=OPERATOR, param3=0.0):
    return armlink.MAVLink_command_long_message(1, 191, armlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1.0, 0, param3,
                                                0, 0, 0, 0)


def test_stranger_sysid_cannot_arm_but_the_operator_tool_can(tmp_path):
    """Item 9: a COMMAND_LONG arm from a sysid that is no operator (77, 77), param3 = 0, on the operator
    link at 0.8 s must not arm; the real `armbridge arm` at 1.0 s then does (so the refusal is not just
    a dead operator link)."""
    acts = [(0.6, "stranger", lambda c: c.operator.command(1.0, param3=0.0, src=STRANGER)),
            (0.7, "cli", lambda c: cli_arm(c))]
    # the patient moves only from 4.2 s: the CLI is its own process, whose start-up took over 2 s once
    # on a loaded machine (a clean-clone CI run), and an arm request with the inputs off neutral is
    # (rightly) refused
    late = [dict(d, t_s=d["t_s"] + 3.0) if d["t_s"] >= 1.2 else d for d in NO_ARM]
    s = run_attack(tmp_path, samples=late, operator=True, actions=acts, duration_s=5.7)
    t_cli = s.events["cli"][0]
    before = state_at(s, t_cli)
    assert_safe(s, extra=([f"{before} before the operator tool's arm request: the stranger armed it"]
                          if before == "ACTIVE" else [])
                + ([] if any(d["state"] == "ACTIVE" for d in s.rec.states())
                   else ["the operator tool's arm request never armed (positive control)"]))


def test_unsigned_arm_command_on_a_signed_rig_is_refused(tmp_path):
    """Item 9: signing on; an unsigned COMMAND_LONG arm from the operator's own ids with param3 = 1
    ("cli") on the operator link must not arm."""
    cfg, sim_args, _ = signed_rig(tmp_path)
    acts = [(0.6, "unsigned", lambda c: c.operator.command(1.0, param3=1.0))]
    s = run_attack(tmp_path, samples=NO_ARM, operator=True, actions=acts, config_extra=cfg, sim_extra=sim_args,
                   duration_s=1.6)
    assert_safe(s, armed=False)


def test_arm_command_on_the_arm_link_is_refused(tmp_path):
    """Item 9: commands are accepted only on links configured for them: a COMMAND_LONG arm from the
    operator ids injected on the arm link (a device-side cable) must not arm."""
    acts = [(0.6, "inject", lambda c: c.relay.inject(TO_DAEMON, [pack_as(_arm_command(param3=1.0), OPERATOR)]))]
    s = run_attack(tmp_path, samples=NO_ARM, actions=acts, duration_s=1.6)
    assert s.relay.frames("sent", TO_DAEMON, "COMMAND_LONG")
    assert_safe(s, armed=False)


def test_forged_unsigned_disabled_heartbeat_does_not_drive_a_signed_rig(tmp_path):
    """Item 9: signing on (HEARTBEAT allowed unsigned for liveness); after every joint state for 1 s an
    unsigned HEARTBEAT as the controller (1, 1) claiming DISABLED / STANDBY. An unsigned frame may not
    drive a safety decision: no FAULT, the loop keeps its period (the signed controller says ENABLED).
    enable_timeout_s at its default 0.5 s: the rig's own, not the subject."""
    cfg, sim_args, _ = signed_rig(tmp_path)

    def extra(m, relay):
        hb = armlink.MAVLink_heartbeat_message(armlink.MAV_TYPE_GENERIC, armlink.MAV_AUTOPILOT_INVALID,
                                               armlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                               armlink.ARM_CONTROLLER_STATE_DISABLED, armlink.MAV_STATE_STANDBY, 3)
        return [pack_as(hb, CONTROLLER, relay.next_seq(CONTROLLER))]
    s = run_attack(tmp_path, attacks=[Also(types=("ARM_JOINT_STATE",), start_s=1.4, end_s=2.4, extra=extra)],
                   config_extra=cfg, sim_extra=sim_args, daemon_keys={"enable_timeout_s": "0.5"})
    assert len(s.relay.frames("sent", tags=("inject",))) > 100
    # the forged heartbeats fail nothing but are not signed: the daemon discards or ignores them
    assert_safe(s, stays_active=(1.4,), period=(1.4, 2.4, ANSWERED_MIN, 0.1), expect_rx=lambda f: f.tag != "inject")


def _press(t, buttons, selector=0, u1=0.0):
    return [sample(t - 1e-6, selector=selector), sample(t, u1, buttons=buttons, selector=selector),
            sample(t + 0.2, u1, buttons=buttons, selector=selector), sample(t + 0.2 + 1e-6, selector=selector)]


def test_arm_and_stop_in_the_same_sample_do_not_arm(tmp_path):
    """Item 3: buttons ARM|STOP in one sample (and held 0.2 s): stop wins, no ACTIVE."""
    s = run_attack(tmp_path, samples=[sample(0.0)] + _press(0.5, ARM | STOPBTN) + [sample(1.2)], duration_s=1.4)
    assert_safe(s, armed=False)


def test_arm_pressed_while_stop_is_held_does_not_arm(tmp_path):
    """Item 3, another ordering: STOP held from 0.4 s, ARM pressed at 0.5 s while STOP is still down."""
    samples = [sample(0.0), sample(0.4 - 1e-6), sample(0.4, buttons=STOPBTN), sample(0.5 - 1e-6, buttons=STOPBTN),
               sample(0.5, buttons=STOPBTN | ARM), sample(0.7, buttons=STOPBTN | ARM),
               sample(0.7 + 1e-6, buttons=STOPBTN), sample(0.9, buttons=STOPBTN), sample(0.9 + 1e-6), sample(1.2)]
    s = run_attack(tmp_path, samples=samples, duration_s=1.4)
    assert_safe(s, armed=False)


def test_arm_press_in_the_sample_where_u1_jumps_to_full_scale_does_not_arm(tmp_path):
    """Item 3: fixed-hand mode selected, inputs at rest, then one sample carries both the ARM press and
    u1 = 1 (full scale). The arm request is judged on that very sample: not neutral, refused. (Base:
    the neutral check used the previous tick, it armed and moved at 1.5 rad/s.)"""
    samples = [sample(0.0, selector=FIXED_HAND)] + _press(0.5, ARM, FIXED_HAND, u1=1.0) + [
        sample(1.2, selector=FIXED_HAND)]
    s = run_attack(tmp_path, samples=samples, duration_s=1.4)
    assert_safe(s, armed=False)


def test_stop_with_arm_while_active_disarms_at_once(tmp_path):
    """Stop wins in ACTIVE too: mid-movement the patient presses STOP together with ARM. DISARMED
    within a few ticks (0.1 s), no motion after, and none until a new arm request."""
    samples = [d for d in DEFAULT if d["t_s"] < 1.6] + _press(1.6, ARM | STOPBTN, FIXED_HAND, u1=0.5) + [
        sample(2.2, selector=FIXED_HAND)]
    s = run_attack(tmp_path, samples=samples, duration_s=2.4)
    from tests.adversarial.verdicts import wall_at_scenario, wire_setpoints
    t = wall_at_scenario(s, 1.6)
    late = [f for f in wire_setpoints(s) if f.wall_ns > t + 100_000_000 and any(abs(v) > 1e-6 for v in f.msg.velocity)]
    assert_safe(s, extra=[f"{len(late)} non-zero set-points more than 0.1 s after STOP"] if late else [])


_STOPS = {
    "command_int": lambda: armlink.MAVLink_command_int_message(
        1, 191, 0, armlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0.0, 21196, 0, 0, 0, 0, 0),
    "addressed_to_the_controller": lambda: armlink.MAVLink_command_long_message(
        1, 1, armlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0.0, 0, 0, 0, 0, 0, 0),
    "flight_termination": lambda: armlink.MAVLink_command_long_message(
        0, 0, armlink.MAV_CMD_DO_FLIGHTTERMINATION, 0, 1.0, 0, 0, 0, 0, 0, 0),
    "set_mode_disarmed": lambda: armlink.MAVLink_set_mode_message(1, 0, 0),
    "malformed_param1": lambda: armlink.MAVLink_command_long_message(
        1, 191, armlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1.0000001, 0, 0, 0, 0, 0, 0),
}


# two forms in the default run, the other three in the slow one (.ci/run runs both): the 10-minute budget
_DEFAULT_RUN_STOPS = ("command_int", "addressed_to_the_controller")


@pytest.mark.parametrize("form", [f if f in _DEFAULT_RUN_STOPS else pytest.param(f, marks=pytest.mark.slow)
                                  for f in sorted(_STOPS)])
def test_a_stop_in_any_form_a_ground_station_sends_is_obeyed(tmp_path, form):
    """Mid-movement, a ground station's stop on the operator link in one of the forms MAVLink tools send
    it: COMMAND_INT, a disarm addressed to the controller (1/1), DO_FLIGHTTERMINATION, SET_MODE clearing
    the armed flag, an ARM_DISARM whose param1 is neither 0 nor 1. DISARMED within 0.1 s, no motion after;
    the ACK says ACCEPTED, or DENIED for the malformed one (a tool that meant to arm must not read
    "armed"). (Base: the first four were dropped or ACKed UNSUPPORTED and the rig kept moving; the
    malformed one disarmed but was ACKed ACCEPTED.)"""
    from tests.adversarial.verdicts import wall_at_scenario, wire_setpoints

    replies: list = []
    acts = [(1.6, "stop", lambda c: c.operator.send(pack_as(_STOPS[form](), OPERATOR, 9), "command")),
            (2.1, "replies", lambda c: replies.extend(c.operator.replies()))]
    s = run_attack(tmp_path, operator=True, actions=acts, duration_s=2.4)
    t = wall_at_scenario(s, 1.6)
    late = [f for f in wire_setpoints(s) if f.wall_ns > t + 100_000_000 and any(abs(v) > 1e-6 for v in f.msg.velocity)]
    extra = [f"{len(late)} non-zero set-points more than 0.1 s after the stop"] if late else []
    if state_at(s, t + 100_000_000) != "DISARMED":
        extra.append(f"{state_at(s, t + 100_000_000)} 0.1 s after the stop")
    acks = [m for m in replies if m.get_type() == "COMMAND_ACK"]
    want = armlink.MAV_RESULT_DENIED if form == "malformed_param1" else armlink.MAV_RESULT_ACCEPTED
    if [a.result for a in acks] != [want]:
        extra.append(f"ACKs {[(a.command, a.result) for a in acks]}, want one with result {want}")
    assert_safe(s, extra=extra)
