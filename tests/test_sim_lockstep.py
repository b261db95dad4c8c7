"""Lockstep: device time advances one period per set-point; the same seed gives bit-identical streams."""

from __future__ import annotations

import hashlib

from firmware_sim import SimConfig
from firmware_sim.testhost import connected


def _run(seed: int, n: int = 1200) -> tuple[list[bytes], list[bytes]]:
    """A scripted host that answers every state with set-points computed from the latest transducer
    sample (so the patient's seeded noise reaches the joints); returns joint-state and transducer payloads."""
    states, trans = [], []
    latest = {"raw": [32768] * 4}

    def on_msg(m):
        if m.get_type() == "ARM_TRANSDUCER":
            trans.append(bytes(m.get_payload()))
            latest["raw"] = list(m.channels)

    def answer(s):
        u = [(r - 32768) / 16384 for r in latest["raw"]]
        return [0.2 * u[1], 0.2 * u[2], 0.0, 0.5 * u[0], 0.3 * u[2], 0.0]

    with connected(SimConfig(lockstep=True, seed=seed, scenario="reach", lockstep_timeout_s=5.0)) as (sim, host):
        host.enable(True)
        got = host.run(n, answer=answer, on_msg=on_msg, timeout=60.0)
        states = [bytes(m.get_payload()) for m in got]
        assert sim.stats["lockstep_timeouts"] == 0
    return states, trans


def test_same_seed_bit_identical_other_seed_differs():
    """Two lockstep runs with seed 7 give byte-identical ARM_JOINT_STATE (and ARM_TRANSDUCER) payloads,
    device times exactly one period apart; seed 8 gives different ones."""
    a_states, a_trans = _run(7)
    b_states, b_trans = _run(7)
    c_states, c_trans = _run(8)
    assert len(a_states) == len(b_states) == 1200
    assert hashlib.sha256(b"".join(a_states)).digest() == hashlib.sha256(b"".join(b_states)).digest()
    assert a_states == b_states
    assert a_trans[:1000] == b_trans[:1000]
    assert c_states != a_states
    assert c_trans[:1000] != a_trans[:1000]


def test_time_advances_one_period_per_setpoint_and_on_timeout():
    """Each answered state is followed by a state exactly one period (2 ms) later; with no answer the
    simulator advances after lockstep_timeout_s of wall time."""
    with connected(SimConfig(lockstep=True, lockstep_timeout_s=0.05)) as (sim, host):
        s = host.run(50)
        d = {b.time_usec - a.time_usec for a, b in zip(s, s[1:])}
        assert d == {2000}
        assert [b.seq - a.seq for a, b in zip(s, s[1:])] == [1] * 49
        quiet = host.run(3, answer=lambda s: None, timeout=5.0)
        assert len(quiet) == 3 and sim.stats["lockstep_timeouts"] >= 2
