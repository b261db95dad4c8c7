"""The harness itself: an unattacked session through the relay passes every verdict, and the relay
is transparent (every byte from each side reaches the other, unchanged)."""

from armbridge.drivers import armlink
from tests.adversarial.session import run_attack
from tests.adversarial.verdicts import assert_safe
from tests.mitm import TO_DAEMON, TO_SIM


def test_unattacked_session_through_the_relay_is_safe_and_transparent(tmp_path):
    s = run_attack(tmp_path)
    assert_safe(s, period=(1.0, 2.8), stays_active=(1.0,))
    for d in (TO_DAEMON, TO_SIM):
        seen = b"".join(f.raw for f in s.relay.seen if f.direction == d)
        # (less the simulator's heartbeats the relay re-delivers once when the daemon first speaks)
        sent = b"".join(f.raw for f in s.relay.sent if f.direction == d and f.tag != "introduce")
        assert seen == sent and len(seen) > 10_000
    assert any(st["state"] == "ACTIVE" for st in s.rec.states())


def test_the_recording_ends_with_the_controller_acknowledging_the_shutdown_disable(tmp_path):
    """The daemon stops: zero set-points, the disable command, then it reads the controller's answer
    before closing, so the recording shows the arm disabled and holds every frame that reached the host
    before it left. (Before: the link closed right after the disable; its ACK was never read, and frames
    the relay had delivered in the last turn were missing from /mavlink/rx/arm.)"""
    s = run_attack(tmp_path)
    disable = [f for f in s.relay.seen if f.direction == TO_SIM and f.valid and f.type == "COMMAND_LONG"
               and f.msg.command == armlink.MAV_CMD_COMPONENT_ARM_DISARM and f.msg.param1 == 0.0]
    assert disable, "no disable command on the wire at shutdown"
    acks = [f for f in s.relay.sent if f.direction == TO_DAEMON and f.valid and f.type == "COMMAND_ACK"
            and f.msg.command == armlink.MAV_CMD_COMPONENT_ARM_DISARM and f.t_ns > disable[-1].t_ns]
    assert acks, "the simulator never acknowledged the disable"
    rx = [d for _, d in s.rec.raw("/mavlink/rx/arm")]
    assert acks[0].raw in rx, "the controller's ACK of the shutdown disable is not in the recording"
