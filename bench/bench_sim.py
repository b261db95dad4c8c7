"""Benchmark of the firmware simulator: lockstep real-time factor and paced link throughput.

    .venv/bin/python bench/bench_sim.py [--frames 5000] [--runs 3] [--transports pty,udp,tcp] [--spin-us 300]

1. Lockstep real-time factor: `armbridge sim --lockstep` as its own process, a scripted host in this
   process answering every ARM_JOINT_STATE (500 Hz, 2 regulator steps per period at 1 kHz) with an
   ARM_SETPOINT: a strict ping-pong, one frame in flight. RTF = simulated seconds / wall seconds
   (target >= 20), over the PTY (what the daemon and the tests use) and over UDP and TCP on loopback.
   Measured twice: both sides sleeping in select between frames, and both polling the link for up to
   --spin-us first (`armbridge sim --lockstep-spin`, ScriptedHost(spin_s=...)), which saves the two
   scheduler wake-ups per period at the price of a busy core while waiting.
   Also the same with the simulator in-process (a thread: shares the GIL with the host), and the
   compute-only bound (regulators + plant + encoders + frame packing, no I/O).
2. Paced throughput: real-time simulator overloading the line (state + transducer at more than the baud
   allows), host reading; bytes received per second as a fraction of baud/10 (target >= 95 %).
Medians of `runs` runs are printed.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from armbridge.firmware_sim import SimConfig, Simulator  # noqa: E402
from armbridge.firmware_sim.testhost import ScriptedHost  # noqa: E402

ANSWER = [0.0, 0.05, 0.0, 0.2, 0.1, 0.0]


def _start_process(*args):
    p = subprocess.Popen([sys.executable, "-m", "armbridge.cli", "sim", *args], stdout=subprocess.PIPE,
                         stderr=subprocess.DEVNULL, text=True, cwd=ROOT)
    line = p.stdout.readline()
    if not line.startswith("device: "):
        p.kill()
        raise RuntimeError(f"simulator did not start: {line!r}")
    return p, line.split(" ", 1)[1].strip()


def _cpu_s(pid: int) -> float:
    """utime + stime of a process, s (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _lockstep_host(dev: str, frames: int, sim_pid: int | None = None, cpu: list | None = None,
                   spin_s: float = 0.0) -> float:
    with ScriptedHost(dev, spin_s=spin_s) as host:
        host.heartbeat()
        host.enable(True)
        host.run(50, answer=lambda s: ANSWER)  # warm up
        c0 = _cpu_s(sim_pid) if sim_pid else 0.0
        h0 = time.process_time()
        t0 = time.perf_counter()
        s = host.run(frames, answer=lambda s: ANSWER, timeout=600)
        wall = time.perf_counter() - t0
        if cpu is not None and sim_pid:
            cpu.append(((_cpu_s(sim_pid) - c0) / len(s), (time.process_time() - h0) / len(s)))
    sim_s = (s[-1].time_usec - s[0].time_usec) / 1e6
    return sim_s / wall


_CPU: list = []


def lockstep_rtf_process(frames: int, transport: str = "pty", spin_us: float = 0.0) -> float:
    where = ["--pty"] if transport == "pty" else [f"--{transport}", "0"]
    p, dev = _start_process("--lockstep", "--seed", "1", "--rate", "500", "--lockstep-spin", str(spin_us), *where)
    try:
        return _lockstep_host(dev, frames, p.pid, _CPU, spin_us * 1e-6)
    finally:
        p.terminate()
        p.wait(timeout=10)


def lockstep_rtf_thread(frames: int) -> float:
    sim = Simulator(SimConfig(lockstep=True, seed=1))
    dev = sim.start()
    try:
        return _lockstep_host(dev, frames)
    finally:
        sim.stop()


def compute_only_rtf(frames: int) -> float:
    sim = Simulator(SimConfig(lockstep=True, seed=1))
    c = sim.controller
    c._enable(0)
    mav = sim._mav_ctl
    t_us = 0
    t0 = time.perf_counter()
    for _ in range(frames):
        t_us += 2000
        c.setpoint, c.v_ref, c.last_setpoint_us = ANSWER, list(ANSWER), t_us
        c.advance(t_us, 0.002, 2)
        c.joint_state(t_us, 0.002).pack(mav)
        sim.board.sample(t_us / 1e6, t_us).pack(sim._mav_trd)
    return frames * 0.002 / (time.perf_counter() - t0)


def throughput(baud: int, rate: int, seconds: float = 2.0) -> float:
    p, dev = _start_process("--baud", str(baud), "--rate", str(rate))
    try:
        with ScriptedHost(dev) as host:
            host.heartbeat()
            t_end = time.monotonic() + 0.5
            while time.monotonic() < t_end:
                host.recv(0.05)
            n0, t0 = host.rx_bytes, time.monotonic()
            while time.monotonic() - t0 < seconds:
                host.recv(0.05)
            got = (host.rx_bytes - n0) / (time.monotonic() - t0)
    finally:
        p.terminate()
        p.wait(timeout=10)
    return got / (baud / 10.0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=5000)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--transports", default="pty,udp,tcp", help="lockstep links to measure (default: %(default)s)")
    ap.add_argument("--spin-us", type=float, default=300.0,
                    help="also measure with both sides polling this long before sleeping (0: skip; default %(default)s)")
    a = ap.parse_args()

    def med(fn, *args):
        vals = [fn(*args) for _ in range(a.runs)]
        return statistics.median(vals), vals

    m, v = med(compute_only_rtf, a.frames)
    print(f"compute-only bound (regulators+plant+encoders+packing), 500 Hz: RTF median {m:.1f}x  runs {[round(x, 1) for x in v]}")
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())} ({os.cpu_count()} CPUs)")
    for spin_us in (0.0, a.spin_us) if a.spin_us > 0 else (0.0,):
        for transport in a.transports.split(","):
            _CPU.clear()
            m, v = med(lockstep_rtf_process, a.frames, transport, spin_us)
            how = f"both sides polling {spin_us:.0f} us before sleeping" if spin_us else "both sides sleeping in select"
            print(f"lockstep RTF over {transport} ({how}), simulator process + host answering every frame at "
                  f"500 Hz: median {m:.1f}x (target >= 20x)  runs {[round(x, 1) for x in v]}")
            sim_cpu = statistics.median(c[0] for c in _CPU) * 1e6
            host_cpu = statistics.median(c[1] for c in _CPU) * 1e6
            print(f"  CPU per 500 Hz frame: simulator {sim_cpu:.0f} us, host {host_cpu:.0f} us")
    m, v = med(lockstep_rtf_thread, a.frames)
    print(f"lockstep RTF, simulator thread in the host's process (shared GIL): median {m:.1f}x  runs {[round(x, 1) for x in v]}")
    for baud, rate in ((921600, 2000), (115200, 500)):
        m, v = med(throughput, baud, rate)
        print(f"paced throughput, overloaded {baud} baud (state+transducer at {rate} Hz): median {100 * m:.1f} % "
              f"of baud/10 (target >= 95 %)  runs {[round(100 * x, 1) for x in v]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
