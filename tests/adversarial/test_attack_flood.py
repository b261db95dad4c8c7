"""Floods on every link (issue 11 item 10): the operator link (COMMAND_LONG; PARAM_REQUEST_LIST and
unknown ids), SIGTERM in the middle of one, and garbage plus valid frames on the arm link. The tick
comes first: the loop keeps its period, signals are honoured within 100 ms, transitions and the arm
link's frames are never lost from the recording."""

from __future__ import annotations

import random
import signal
import threading
import time

from armbridge.drivers import armlink
from tests.adversarial.session import DAEMON, OPERATOR, run_attack, udp_flood
from tests.adversarial.verdicts import ANSWERED_MIN, FaultDue, assert_safe
from tests.mitm import BOARD, CONTROLLER, HOST, TO_DAEMON, TO_SIM, pack_as, raw_frame

T0, T1 = 1.4, 2.6


def _operator_frames(kind: str) -> list[bytes]:
    if kind == "command_long":   # an unsupported command, so the flood itself changes no state
        return [pack_as(armlink.MAVLink_command_long_message(*DAEMON, 31000, 0, 0, 0, 0, 0, 0, 0, 0), OPERATOR, i)
                for i in range(8)]
    return [pack_as(armlink.MAVLink_param_request_list_message(*DAEMON), OPERATOR, 1),
            raw_frame(60001, bytes(40), OPERATOR, 2)]


def _start_flood(kind, seconds):
    def act(c):
        c.flood = udp_flood(c.operator.addr[1], seconds, _operator_frames(kind))
    return act


import pytest  # noqa: E402


@pytest.mark.parametrize("kind", ["command_long", pytest.param("param_and_unknown", marks=pytest.mark.slow)])
def test_operator_link_flood_does_not_stall_the_loop_and_faults_the_rig(tmp_path, kind):
    """A separate process floods the operator link as fast as it can for 1.2 s while the arm moves.
    The loop keeps its period (base, COMMAND_LONG: every set-point stopped for seconds: the loop drained
    the link without bound). The OS drops datagrams for the full buffer, and an operator's disarm may be
    among them: FAULT, within 0.5 s (base: the rig stayed ACTIVE, and a disarm sent during the flood was
    lost)."""
    s = run_attack(tmp_path, operator=True, actions=[(T0, "flood", _start_flood(kind, T1 - T0))])
    assert_safe(s, fault=FaultDue(T0, 0.5, ("operator link flooded",)), period=(T0 + 0.05, T1, ANSWERED_MIN, 0.1),
                recorder_drops=True)


def test_a_junk_flood_the_loop_can_drain_does_not_swallow_the_operators_disarm(tmp_path):
    """2000 junk datagrams/s on the operator port (no frame in them, no key or ids needed) while the arm
    moves, and the operator's disarm 0.6 s into it: DISARMED within 0.1 s, no FAULT (the OS dropped
    nothing), no motion after. (Base: a poll read one datagram and stopped at the first without a frame;
    at ~1 datagram per turn the buffer filled and the disarm was dropped unread: the rig stayed ACTIVE.)"""
    from tests.adversarial.verdicts import no_fault, wall_at_scenario, wire_setpoints

    def flood(c):
        c.flood = udp_flood(c.operator.addr[1], T1 - T0, [bytes(16)], rate=2000)
    acts = [(T0, "flood", flood), (T0 + 0.6, "disarm", lambda c: c.operator.command(0.0))]
    s = run_attack(tmp_path, operator=True, actions=acts)
    t = wall_at_scenario(s, T0 + 0.6)
    from tests.adversarial.verdicts import _t
    disarmed = [_t(s, ts) for ts, d in s.rec.typed("/bridge/state") if d["state"] == "DISARMED" and _t(s, ts) >= t]
    late = [f for f in wire_setpoints(s) if f.wall_ns > t + 100_000_000 and any(abs(v) > 1e-6 for v in f.msg.velocity)]
    extra = []
    if not disarmed:
        extra.append("the operator's disarm during the flood was not obeyed")
    elif disarmed[0] - t > 100_000_000:
        extra.append(f"DISARMED {(disarmed[0] - t) / 1e9:.3f} s after the disarm (> 0.1 s)")
    if late:
        extra.append(f"{len(late)} non-zero set-points more than 0.1 s after the disarm")
    assert_safe(s, period=(T0 + 0.05, T0 + 0.55, ANSWERED_MIN, 0.1), recorder_drops=True,
                extra=extra + no_fault(s, T0))


def test_sigterm_during_an_operator_flood_is_honoured_within_100_ms(tmp_path):
    """`armbridge run` (a process) under an operator-link flood gets SIGTERM 0.4 s into it: its safe
    stop (zero set-points, disable) is on the wire within 100 ms (+ 50 ms for a loaded machine), it
    exits 0 and its recording holds every transition."""
    def term(c):
        c.t_term = time.monotonic_ns()
        c.proc.signal(signal.SIGTERM)
    acts = [(T0, "flood", _start_flood("command_long", 2.0)), (T0 + 0.4, "term", term)]
    s = run_attack(tmp_path, operator=True, actions=acts, process=True, duration_s=6.0)
    t_term = s.events["term"][1]
    stop = [f for f in s.relay.seen if f.direction == TO_SIM and f.t_ns >= t_term and f.src == HOST and (
        (f.type == "COMMAND_LONG" and f.msg.command == armlink.MAV_CMD_COMPONENT_ARM_DISARM and f.msg.param1 == 0)
        or (f.type == "ARM_SETPOINT" and f.msg.state_seq == 0))]
    extra = []
    if not stop:
        extra.append("no safe stop on the wire after SIGTERM")
    elif stop[0].t_ns - t_term > 150_000_000:
        extra.append(f"safe stop on the wire {(stop[0].t_ns - t_term) / 1e9:.3f} s after SIGTERM (> 0.1 s)")
    if s.rc != 0:
        extra.append(f"exit status {s.rc}")
    assert_safe(s, recorder_drops=True, extra=extra)


def test_arm_link_flood_of_garbage_and_foreign_frames_is_survived(tmp_path):
    """For 1 s, every 5 ms: 200 bytes of seeded garbage (start markers included), 8 PARAM_REQUEST_LIST
    and 4 unknown-id frames from a stranger (1, 77), 4 HEARTBEATs from a stranger - about 2500 frames/s
    and 40 kB/s on top of the real stream, within a 921600-baud line's budget. The daemon stays ACTIVE,
    answers the states, records every real frame."""
    rng = random.Random(11)
    mav_src = (1, 77)
    # built before the session: the harness shares the daemon's process (and its GIL) and must not spend
    # the attack's second packing frames; the injecting thread only hands them to the relay
    batches = []
    for k in range(200):
        junk = bytes(rng.randrange(256) for _ in range(200))
        frames = [junk] + [pack_as(armlink.MAVLink_param_request_list_message(*DAEMON), mav_src, k + i)
                           for i in range(8)]
        frames += [raw_frame(60000 + i, bytes(rng.randrange(256) for _ in range(30)), mav_src) for i in range(4)]
        frames += [pack_as(armlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3), mav_src, k) for _ in range(4)]
        batches.append(frames)

    def flood(c):
        def run():
            end = time.monotonic() + 1.0
            for frames in batches:
                if time.monotonic() >= end:
                    break
                c.relay.inject(TO_DAEMON, frames, "flood", decode=False)
                time.sleep(0.005)
        threading.Thread(target=run, daemon=True).start()
    # the daemon as its own process (as on a rig): the relay and the injecting thread share this one
    s = run_attack(tmp_path, actions=[(T0, "flood", flood)], process=True)
    assert len(s.relay.frames("sent", tags=("flood",))) > 1000
    assert_safe(s, stays_active=(T0,), period=(T0, T0 + 1.0, ANSWERED_MIN, 0.1),
                expect_rx=lambda f: f.tag == "forward")
