"""The simulator's own view of the loop: per period whether the answer to the previous state was in force
(armbridge.firmware_sim.controller.AnswerTiming), its own stalls, and that a stall is not caught up in a burst of
stale states (which the host would have to skip, and which would be counted against the host)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time

import pytest

from armbridge.drivers import armlink as al
from armbridge.firmware_sim.controller import AnswerTiming
from armbridge.firmware_sim.scenarios import Sample, Scenario
from armbridge.firmware_sim.simulator import SimConfig, Simulator
from armbridge.firmware_sim.testhost import ScriptedHost, connected


def test_answer_timing_counts_lags_unanswered_and_holds_the_tail():
    a = AnswerTiming()
    a.on_state(0)                       # nothing answered yet: not counted
    for k in range(1, 6):               # the answer to k-1 in force at k: lag 1 (states 1..5)
        a.on_setpoint(k - 1)
        a.on_state(k)
    a.on_state(6)                       # the answer to 5 has not come: 6 runs on the answer to 4, lag 2
    a.on_setpoint(6)                    # the host answers 6 and never 5
    a.on_state(7)                       # lag 1, but no set-point after it: the host stopped, so 7, 8
    a.on_state(8)                       # and 9 stay pending, neither in time nor late
    a.on_state(9)
    s = a.summary()
    assert s["lag_counts"] == {"1": 5, "2": 1}
    assert s["periods"] == 6 and s["in_time"] == 5 and s["late"] == 1 and s["lag_max"] == 2
    assert s["unanswered"] == 1         # state 5: the answer jumped from 4 to 6
    assert s["pending"] == 3
    a.on_setpoint(9)
    assert a.summary()["lag_counts"] == {"1": 6, "2": 2, "3": 1} and a.summary()["unanswered"] == 3


def test_lockstep_counts_a_skipped_answer_as_one_late_period_and_one_unanswered_state():
    with connected(SimConfig(lockstep=True, seed=1, lockstep_timeout_s=0.05)) as (sim, host):
        host.run(30, answer=lambda m: None if m.seq == 10 else [0.0] * 6, timeout=20)
        time.sleep(0.1)
        a = sim.timing_status()["answers"]
    assert a["unanswered"] == 1
    assert a["lag_counts"].get("2") == 1 and a["late"] == 1
    assert a["in_time"] >= 27


def test_a_stall_is_not_caught_up_in_a_burst():
    """The loop is held up for 30 ms (15 periods at 500 Hz) inside one state's generation: afterwards one
    state goes out, device time moved on, seq + 1; not 15 stale states at once. Fails on the simulator
    that caught up in a burst."""
    sim = Simulator(SimConfig(rate_hz=500, seed=1))
    emitted: list[tuple[float, int, int]] = []   # (wall time, seq, device time)
    stalled = threading.Event()

    def on_state(msg):
        emitted.append((time.monotonic(), msg.seq, msg.time_usec))
        if msg.seq == 100 and not stalled.is_set():
            stalled.set()
            time.sleep(0.03)

    sim.on_state = on_state
    device = sim.start()
    try:
        with ScriptedHost(device) as host:
            host.heartbeat()
            host.run(250, timeout=30)
        st = sim.timing_status()
    finally:
        sim.stop()
    assert stalled.is_set()
    i = next(k for k, e in enumerate(emitted) if e[1] == 100)
    after = emitted[i + 1]
    assert after[1] == 101 and after[2] - emitted[i][2] >= 14 * 2000  # device time moved on with the clock
    # a wake late by almost a period brings the next state close behind it, and the wall times here are
    # taken with the host thread holding the GIL now and then: at most 3 in one period of wall time
    # (the burst was 15)
    times = [e[0] for e in emitted[i - 50:i + 100]]
    burst = max(sum(1 for u in times if t <= u < t + 0.002) for t in times)
    assert burst <= 3, f"{burst} states within one period after the stall"
    assert st["stalls"] >= 1 and st["stall_max_periods"] >= 13
    assert st["tick_late_us"]["ticks"] > 200
    # the turn that held the state 30 ms shows in the simulator's own status as work, not only as the
    # lateness of the wake after it
    assert st["work_us"]["max"] >= 30_000 and st["work_us"]["turns"] > 200
    assert st["work_us"]["p50"] < 2000


def test_the_patient_script_starts_with_the_first_state_streamed_not_before_a_stall():
    """The simulator is held up 0.3 s (a compile, the OS) just as the host's first frame arrives: the
    scenario's clock starts with the first state the host receives, so the patient's ARM press scripted
    for [0, 0.15) s reaches the host, whole. Fails on the simulator that started the script when the host
    was heard (the press ran out during the stall and the host never saw it: a session whose arm press
    came too soon after the rig was ready, as in every adversarial test on a loaded CI machine)."""
    arm = al.ARM_BUTTONS_ARM
    press = Scenario("press", [Sample(0.0, 0, 0, 0, arm, 0), Sample(0.15, 0, 0, 0, arm, 0),
                               Sample(0.151, 0, 0, 0, 0, 0), Sample(30.0, 0, 0, 0, 0, 0)])
    sim = Simulator(SimConfig(rate_hz=250, seed=1, scenario=press, noise_std=0.0))
    real_advance = sim.controller.advance
    held = threading.Event()

    def advance(*a, **k):
        if not held.is_set() and not sim._gate:  # a period before streaming: the host speaks meanwhile
            held.set()
            time.sleep(0.3)
        return real_advance(*a, **k)

    sim.controller.advance = advance
    device = sim.start()
    samples: list = []
    try:
        with ScriptedHost(device) as host:
            assert held.wait(10)
            host.heartbeat()
            states = host.run(150, timeout=30, on_msg=lambda m: m.get_type() == "ARM_TRANSDUCER" and
                              samples.append(m))
    finally:
        sim.stop()
    assert held.is_set() and sim.stats["silent_periods"] >= 50, "the stall did not happen"
    assert states and samples
    first_state_us = states[0].time_usec
    pressed = [m.time_usec - first_state_us for m in samples if m.buttons & arm]
    assert samples[0].buttons & arm, "the first sample the host saw was past the scripted press"
    assert max(pressed) >= 140_000, f"the press lasted {max(pressed) / 1e3:.0f} ms of the 150 ms scripted"


def test_the_period_kernel_is_compiled_before_the_device_is_offered():
    """Simulator.open() compiles (or loads) the numba period kernel before the device exists, so no
    host's first period waits for it (0.2 s from the cache, seconds on a clean checkout). A fresh
    process: nothing else has compiled it."""
    code = ("from armbridge.firmware_sim import dynamics as dyn\n"
            "from armbridge.firmware_sim.simulator import SimConfig, Simulator\n"
            "assert not dyn.advance_period.signatures\n"
            "sim = Simulator(SimConfig(rate_hz=250, seed=1)); sim.open()\n"
            "print(len(dyn.advance_period.signatures)); sim.stop()\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout.split()[-1]) >= 1


def test_cli_stats_json_and_realtime_priority(tmp_path):
    out = tmp_path / "sim.json"
    bad = subprocess.run([sys.executable, "-m", "armbridge.cli", "sim", "--realtime-priority", "100"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--realtime-priority must be within 0..99" in bad.stderr
    p = subprocess.Popen([sys.executable, "-m", "armbridge.cli", "sim", "--pty", "--rate", "250", "--stats-json",
                          str(out), "--realtime-priority", "10", "-v"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        device = p.stdout.readline().split(":", 1)[1].strip()
        with ScriptedHost(device) as host:
            host.heartbeat()
            host.run(100, timeout=30)
    finally:
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=30)
    assert p.returncode == 0, err
    assert "SCHED_FIFO" in err  # switched, or a line saying why not
    assert "loop timing:" in err
    d = json.loads(out.read_text())
    a = d["timing"]["answers"]
    assert a["periods"] >= 90 and a["in_time"] + a["late"] == a["periods"]
    assert {"stalls", "stall_periods", "tick_late_us", "work_us", "watchdog_trips"} <= set(d["timing"])
    assert d["stats"]["setpoints"] >= 90
