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
2. Real-time 1 kHz period: `armbridge sim --rate 1000` (state + transducer at 1 kHz, 2 Mbaud: what
   1 kHz needs), the host answering every state: states received per wall second / 1000 (target 1.0),
   the simulator's own account of its period (`--stats-json`: stalls, how late its states went out, p99)
   and its CPU per period (of a 1000 us budget).
3. Paced throughput: real-time simulator overloading the line (state + transducer at more than the baud
   allows), host reading; bytes received per second as a fraction of baud/10 (target >= 95 %).
4. The codec's share: CPU per 500 Hz lockstep period of the frame work on each side, with pymavlink's
   generated code (what the simulator and the test host use, firmware_sim/wire.py) and with the host's
   fast codec (drivers.codec) for comparison: simulator = parse one ARM_SETPOINT + pack one ARM_JOINT_STATE
   and one ARM_TRANSDUCER; test host = parse both + pack one ARM_SETPOINT.
Medians of `runs` runs are printed.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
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


def lockstep_rtf_process(frames: int, transport: str = "pty", spin_us: float = 0.0, plant: str = "builtin") -> float:
    where = ["--pty"] if transport == "pty" else [f"--{transport}", "0"]
    p, dev = _start_process("--lockstep", "--seed", "1", "--rate", "500", "--lockstep-spin", str(spin_us),
                            "--plant", plant, *where)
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


def compute_only_rtf(frames: int, plant: str = "builtin") -> float:
    sim = Simulator(SimConfig(lockstep=True, seed=1, plant=plant))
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


def realtime_period(rate: int = 1000, seconds: float = 3.0) -> tuple[float, int, float, float]:
    """(states per wall second / rate, the simulator's stalls, its p99 lateness of a state in us, its CPU
    per period in us) of a real-time simulator at `rate` with a host answering every state."""
    with tempfile.TemporaryDirectory() as tmp:
        stats_path = Path(tmp) / "stats.json"
        p, dev = _start_process("--rate", str(rate), "--baud", "2000000", "--stats-json", str(stats_path))
        try:
            with ScriptedHost(dev) as host:
                host.heartbeat()
                host.enable(True)
                host.run(200, answer=lambda s: ANSWER)  # warm up
                c0, t0 = _cpu_s(p.pid), time.monotonic()
                s = host.run(int(rate * seconds), answer=lambda s: ANSWER, timeout=3 * seconds)
                wall, cpu = time.monotonic() - t0, _cpu_s(p.pid) - c0
        finally:
            p.terminate()
            p.wait(timeout=10)
        timing = json.loads(stats_path.read_text())["timing"]
    return len(s) / wall / rate, timing["stalls"], timing["tick_late_us"]["p99"], cpu / (wall * rate) * 1e6


def codec_cost_per_period(n: int = 2000) -> dict[str, float]:
    """CPU us per lockstep period of each side's frame work, generated code vs drivers.codec."""
    from armbridge.drivers import armlink as al
    from armbridge.drivers import codec
    from armbridge.firmware_sim import wire
    sim = Simulator(SimConfig(lockstep=True, seed=1))
    mav_ctl, mav_trd, mav_host = sim._mav_ctl, sim._mav_trd, al.MAVLink(None, 1, 191)
    state, sample = sim.controller.joint_state(2000, 0.002), sim.board.sample(0.002, 2000)
    setpoint = al.MAVLink_arm_setpoint_message(2000, 2000, ANSWER, 1, 1, 1, 1)
    sp_raw, down_raw = setpoint.pack(mav_host), state.pack(mav_ctl) + sample.pack(mav_trd)
    out = {}
    for name, parser, pack in (("generated", wire.parser, lambda m, mav: m.pack(mav)),
                               ("drivers.codec", codec.FastMAVLink, codec.pack)):
        p_sim, p_host = parser(), parser()
        t0 = time.process_time()
        for _ in range(n):
            p_sim.parse_buffer(sp_raw)
            pack(state, mav_ctl)
            pack(sample, mav_trd)
        t1 = time.process_time()
        for _ in range(n):
            p_host.parse_buffer(down_raw)
            pack(setpoint, mav_host)
        t2 = time.process_time()
        out[f"sim {name}"], out[f"host {name}"] = (t1 - t0) / n * 1e6, (t2 - t1) / n * 1e6
    return out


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


def compare_plants(plants: list[str], frames: int, runs: int) -> None:
    """Per plant, in the same run (alternating, so the machine's load is shared): the simulator's CPU per
    500 Hz lockstep period (its process, PTY, both sides sleeping), the lockstep real-time factor, and
    the compute-only bound (controller + packing, no link)."""
    rtf: dict = {p: [] for p in plants}
    cpu: dict = {p: [] for p in plants}
    comp: dict = {p: [] for p in plants}
    for _ in range(runs):
        for plant in plants:
            _CPU.clear()
            rtf[plant].append(lockstep_rtf_process(frames, "pty", 0.0, plant))
            cpu[plant].append(_CPU[0][0] * 1e6)
            comp[plant].append(compute_only_rtf(frames, plant))
    print(f"per plant, {runs} alternating runs of {frames} lockstep periods at 500 Hz over a PTY (load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}):")
    for plant in plants:
        print(f"  {plant:8s} simulator CPU per period median {statistics.median(cpu[plant]):.0f} us, lockstep RTF "
              f"median {statistics.median(rtf[plant]):.1f}x, compute-only RTF median "
              f"{statistics.median(comp[plant]):.1f}x  runs cpu {[round(x) for x in cpu[plant]]} rtf "
              f"{[round(x, 1) for x in rtf[plant]]}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=5000)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--transports", default="pty,udp,tcp", help="lockstep links to measure (default: %(default)s)")
    ap.add_argument("--spin-us", type=float, default=300.0,
                    help="also measure with both sides polling this long before sleeping (0: skip; default %(default)s)")
    ap.add_argument("--plants", default="builtin",
                    help="comma-separated plants (builtin, mujoco): with two or more, also the per-plant comparison "
                         "(default: %(default)s)")
    ap.add_argument("--plants-only", action="store_true", help="only the per-plant comparison")
    a = ap.parse_args()

    def med(fn, *args):
        vals = [fn(*args) for _ in range(a.runs)]
        return statistics.median(vals), vals

    plants = [x.strip() for x in a.plants.split(",") if x.strip()]
    if len(plants) > 1 or a.plants_only:
        compare_plants(plants, a.frames, a.runs)
        if a.plants_only:
            return 0

    costs = [codec_cost_per_period() for _ in range(max(5, a.runs))]
    print("CPU per 500 Hz lockstep period of the frame work (parse + pack), medians: " + ", ".join(
        f"{k} {statistics.median(c[k] for c in costs):.1f} us" for k in costs[0]))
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
    rt = [realtime_period() for _ in range(a.runs)]
    print(f"real-time 1 kHz, host answering every state: states/s / 1000 median "
          f"{statistics.median(r[0] for r in rt):.3f} (target 1.0); simulator stalls median "
          f"{statistics.median(r[1] for r in rt):.0f}, states late by p99 median {statistics.median(r[2] for r in rt):.0f} us, "
          f"CPU per period median {statistics.median(r[3] for r in rt):.0f} us of 1000  "
          f"runs {[(round(r[0], 3), r[1], r[2], round(r[3])) for r in rt]}")
    for baud, rate in ((921600, 2000), (115200, 500)):
        m, v = med(throughput, baud, rate)
        print(f"paced throughput, overloaded {baud} baud (state+transducer at {rate} Hz): median {100 * m:.1f} % "
              f"of baud/10 (target >= 95 %)  runs {[round(100 * x, 1) for x in v]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
