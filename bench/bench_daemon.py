"""Closed-loop benchmark: the daemon against the simulator, real time, at several stream rates.

    .venv/bin/python bench/bench_daemon.py [--seconds 20] [--rates 250,500,1000] [--reps 1]

For each rate the simulator (`armbridge sim`, 921600 baud, 2 Mbaud at 1 kHz) and the daemon
(`armbridge run`, recording on) run as separate processes for --seconds. Figures come from the
daemon's own recording (/bridge/timing: receive -> send latency per tick) and from CPU time (% of one
core). The daemon records through a separate recorder process, so CPU is reported three ways:
"ctl %" (the control process alone) and "rec %" (the recorder process), both sampled from /proc over
the steady part of the run (from 3 s after start to the last sample before exit), and "all %"
(os.wait4's rusage of the daemon, which includes its waited-for recorder process and the start-up:
imports, kernel cache load, per second of wall time). The simulator's CPU is not counted. Targets at
1 kHz: p99 <= 1 ms, <= 0.1 % late ticks, zero recorder drops, daemon <= 50 % of one core.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from armbridge.demo import SimulatorProcess  # noqa: E402
from mcap.reader import make_reader  # noqa: E402

CONFIG = """
[daemon]
stale_state_s = 0.2
stale_transducer_s = 0.2
[synergy.mapping]
max_age_s = 0.2
"""


CLK = os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> float | None:
    """utime + stime of one process (all its threads, not its children), s; None once it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            f = fh.read().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / CLK
    except (OSError, IndexError, ValueError):
        return None


def _children(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as fh:
            return [int(x) for x in fh.read().split()]
    except OSError:
        return []


class CpuSampler(threading.Thread):
    """Samples the CPU time of the daemon and of its recorder child every `period` s."""

    def __init__(self, pid: int, t0: float, warmup_s: float = 3.0, period: float = 0.2) -> None:
        super().__init__(daemon=True)
        self.pid, self.t0, self.warmup_s, self.period = pid, t0, warmup_s, period
        self.first: tuple | None = None
        self.last: tuple | None = None
        self.stop = threading.Event()
        self.rec_pid: int | None = None

    def run(self) -> None:
        while not self.stop.wait(self.period):
            now = time.monotonic()
            ctl = _cpu_s(self.pid)
            if ctl is None:
                return
            if self.rec_pid is None:
                for c in _children(self.pid):
                    try:
                        with open(f"/proc/{c}/cmdline", "rb") as fh:
                            if b"armbridge.recorder.process" in fh.read():
                                self.rec_pid = c
                                self.first = None  # measure both over the same window
                    except OSError:
                        continue
            rec = _cpu_s(self.rec_pid) if self.rec_pid is not None else 0.0
            if rec is None:  # exited first: keep its last reading
                rec = self.last[2] if self.last else 0.0
            sample = (now, ctl, rec)
            if now - self.t0 >= self.warmup_s and self.first is None:
                self.first = sample
            if self.first is not None:
                self.last = sample

    def percent(self) -> tuple[float, float]:
        if self.first is None or self.last is None or self.last[0] - self.first[0] < 1.0:
            return float("nan"), float("nan")
        dt = self.last[0] - self.first[0]
        return ((self.last[1] - self.first[1]) / dt * 100, (self.last[2] - self.first[2]) / dt * 100)


def run_once(rate: float, seconds: float, tmp: Path, realtime_priority: int = 0) -> dict:
    baud = 2_000_000 if rate > 500 else 921_600
    tmp.mkdir(parents=True, exist_ok=True)
    out = tmp / f"r{int(rate)}"
    cfg = tmp / "bench.toml"
    cfg.write_text(CONFIG.replace("[daemon]\n", f"[daemon]\nrealtime_priority = {realtime_priority}\n", 1))
    with SimulatorProcess(scenario="tremor", rate_hz=rate, baud=baud, seed=3) as sim:
        cmd = [sys.executable, "-m", "armbridge.cli", "run", "--link", sim.device, "--config", str(cfg),
               "--out", str(out), "--duration", str(seconds), "--log-level", "warning"]
        t0 = time.monotonic()
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        sampler = CpuSampler(p.pid, t0)
        sampler.start()
        _, status, ru = os.wait4(p.pid, 0)
        sampler.stop.set()
        sampler.join()
        wall = time.monotonic() - t0
        p.returncode = os.waitstatus_to_exitcode(status)
        err = p.stderr.read().decode()
        stdout = p.stdout.read().decode()
    files = sorted(out.glob("*.mcap"))
    lat, late, stats = [], 0, {}
    size = sum(f.stat().st_size for f in files)
    t_first = t_last = None
    for f in files:
        with open(f, "rb") as fh:
            for _, ch, m in make_reader(fh).iter_messages(topics=["/bridge/timing", "/link/stats"]):
                d = json.loads(m.data)
                if ch.topic == "/bridge/timing":
                    lat.append(d["latency_ns"])
                    late += d["late"]
                    t_first = m.log_time if t_first is None else t_first
                    t_last = m.log_time
                else:
                    stats = d
    lat = np.asarray(lat, dtype=np.float64) / 1e3
    span = (t_last - t_first) / 1e9 if lat.size > 1 else float("nan")
    # the daemon's CPU includes start-up (imports, kernel cache load): report it per second of wall time
    cpu = (ru.ru_utime + ru.ru_stime) / wall * 100
    ctl_cpu, rec_cpu = sampler.percent()
    return {"rate_hz": rate, "baud": baud, "ticks": int(lat.size), "tick_rate_hz": lat.size / span if span else 0,
            "p50_us": float(np.percentile(lat, 50)) if lat.size else float("nan"),
            "p99_us": float(np.percentile(lat, 99)) if lat.size else float("nan"),
            "max_us": float(lat.max()) if lat.size else float("nan"),
            "late_pct": 100.0 * late / max(1, lat.size), "cpu_pct": cpu, "ctl_cpu_pct": ctl_cpu,
            "rec_cpu_pct": rec_cpu,
            "mcap_bytes_per_s": size / max(span, 1e-9), "recorder_dropped": _recorder_line(stdout)[0] or stats.get("dropped_by_recorder"),
            "high_water": _recorder_line(stdout)[1], "coalesced": _coalesced(stdout),
            "exit": p.returncode, "stderr_tail": err.strip().splitlines()[-3:]}


def _coalesced(stdout: str) -> str:
    """Stale joint states the daemon skipped (newer one in the same read), from its "ticks:" exit line."""
    for line in reversed(stdout.splitlines()):
        if line.startswith("ticks:") and "coalesced " in line:
            return line.split("coalesced ")[1].split()[0]
    return "?"


def _recorder_line(stdout: str) -> tuple[str | None, str]:
    """(dropped, queue high water) from the daemon's exit line "recorder: N dropped, queue high water M"
    (None, "?") when the daemon does not print it."""
    for line in reversed(stdout.splitlines()):
        if line.startswith("recorder:") and "high water" in line:
            return line.split()[1], line.rsplit(None, 1)[-1]
    return None, "?"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rates", default="250,500,1000")
    ap.add_argument("--reps", type=int, default=1)
    ap.add_argument("--realtime-priority", default="0",
                    help="[daemon] realtime_priority values to run, comma-separated (0: normal scheduling; "
                         "e.g. 0,50 measures both; SCHED_FIFO needs root or RLIMIT_RTPRIO)")
    args = ap.parse_args()
    rates = [float(r) for r in args.rates.split(",")]
    prios = [int(x) for x in args.realtime_priority.split(",")]
    print(f"load average at start: {os.getloadavg()}")
    print(f"{'fifo':>4} {'rate':>6} {'baud':>8} {'ticks':>7} {'Hz':>7} {'p50 us':>8} {'p99 us':>8} {'max us':>9} "
          f"{'late %':>7} {'ctl %':>6} {'rec %':>6} {'sum %':>6} {'all %':>6} {'MCAP B/s':>10} {'drops':>6} {'hw':>6} {'coal':>5}")
    with tempfile.TemporaryDirectory() as tmp:
        for rate in rates:
            for prio, rep in [(p, k) for k in range(args.reps) for p in prios]:
                r = run_once(rate, args.seconds, Path(tmp) / f"{rep}-{prio}", prio)
                print(f"{prio:4d} {r['rate_hz']:6.0f} {r['baud']:8d} {r['ticks']:7d} {r['tick_rate_hz']:7.1f} "
                      f"{r['p50_us']:8.0f} {r['p99_us']:8.0f} {r['max_us']:9.0f} {r['late_pct']:7.3f} "
                      f"{r['ctl_cpu_pct']:6.1f} {r['rec_cpu_pct']:6.1f} {r['ctl_cpu_pct'] + r['rec_cpu_pct']:6.1f} "
                      f"{r['cpu_pct']:6.1f} {r['mcap_bytes_per_s']:10.0f} {r['recorder_dropped']!s:>6} {r['high_water']:>6} {r['coalesced']:>5}"
                      + ("" if r["exit"] == 0 else f"  exit {r['exit']}: {r['stderr_tail']}"), flush=True)
    print(f"load average at end: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
