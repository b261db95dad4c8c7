"""The harness itself: an unattacked session through the relay passes every verdict, and the relay
is transparent (every byte from each side reaches the other, unchanged)."""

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
