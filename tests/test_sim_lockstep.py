"""Lockstep: device time advances one period per set-point; the same seed gives bit-identical streams."""

from __future__ import annotations

import hashlib

import pytest

from armbridge.firmware_sim import SimConfig
from armbridge.firmware_sim.testhost import connected


def _host_script():
    """A host that answers every state with set-points computed from the latest transducer sample (so
    the patient's seeded noise reaches the joints); collects the transducer payloads."""
    trans = []
    latest = {"raw": [32768] * 4}

    def on_msg(m):
        if m.get_type() == "ARM_TRANSDUCER":
            trans.append(bytes(m.get_payload()))
            latest["raw"] = list(m.channels)

    def answer(s):
        u = [(r - 32768) / 16384 for r in latest["raw"]]
        return [0.2 * u[1], 0.2 * u[2], 0.0, 0.5 * u[0], 0.3 * u[2], 0.0]

    return answer, on_msg, trans


def _run(seed: int, n: int = 1200) -> tuple[list[bytes], list[bytes]]:
    """The scripted host against an in-process simulator; joint-state and transducer payloads."""
    answer, on_msg, trans = _host_script()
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


@pytest.mark.slow
def test_lockstep_output_does_not_depend_on_how_the_simulator_waits():
    """`armbridge sim --lockstep --lockstep-spin 300` in its own process (polling for the set-point
    instead of sleeping) streams byte-identical joint states and transducer samples to the in-process
    simulator with the same seed; a spinning simulator refuses to run as a thread."""
    import subprocess
    import sys
    from pathlib import Path

    import pytest

    from armbridge.firmware_sim import Simulator
    from armbridge.firmware_sim.testhost import ScriptedHost

    want_states, want_trans = _run(7, n=600)
    root = Path(__file__).resolve().parents[1]
    p = subprocess.Popen([sys.executable, "-m", "armbridge.cli", "sim", "--lockstep", "--lockstep-spin", "300",
                          "--lockstep-timeout", "5", "--seed", "7", "--scenario", "reach"],
                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=root)
    try:
        line = p.stdout.readline()
        assert line.startswith("device: "), line
        answer, on_msg, trans = _host_script()
        with ScriptedHost(line.split(" ", 1)[1].strip()) as host:
            host.heartbeat()
            host.enable(True)
            got = host.run(600, answer=answer, on_msg=on_msg, timeout=60.0)
    finally:
        p.terminate()
        p.wait(timeout=10)
    assert [bytes(m.get_payload()) for m in got] == want_states
    assert trans[:500] == want_trans[:500]
    with pytest.raises(ValueError, match="own process"):
        Simulator(SimConfig(lockstep=True, lockstep_spin_s=0.0003)).start()
