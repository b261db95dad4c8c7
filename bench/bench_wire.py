"""The control loop measured from the controller's side, quiet and under a competing load (issue 12).

    .venv/bin/python bench/bench_wire.py [--seconds 60] [--rates 250,500,1000] [--loads quiet,busy]
                                         [--sim-priority 50] [--daemon-priority 50] [--json OUT.jsonl]
                                         [--keep DIR]

For each load and rate: the simulator (`armbridge sim`, 921600 baud at 250 and 500 Hz, 2 Mbaud at 1 kHz,
SCHED_FIFO at --sim-priority where permitted, so that it, like a real controller, is not the one held
up) and the daemon (`armbridge run`, recording on) as separate processes for --seconds. "busy" runs one
busy-looping process per core beside them for the whole row. Figures, from the recording's raw frames
(`armbridge analyze`'s `wire`, bridge/offline/loop_timing.py): lag in periods (share at 1, <= 2, p99, p99.9,
max) and in ms on the device's clock, states skipped (received, never answered) and lost, firmware
watchdog trips; the daemon control process's CPU (% of one core, from /proc, over the loop's own
span: from 1 s after its first tick to its last); the simulator's own stalls (it reports them: a figure is the host's only if
they are few); and the floor beside each row (armbridge.offline.loop_timing.loop_floor with the measured median
receive -> send time of the daemon). Prints a Markdown table, not a pass/fail verdict.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from bench_daemon import CONFIG, _cpu_s  # noqa: E402
from armbridge.offline.analysis import analyze, load_for_analysis  # noqa: E402
from armbridge.demo import SimulatorProcess  # noqa: E402

BUSY = "while True:\n    pass\n"


class CpuTrace(threading.Thread):
    """(monotonic s, CPU s) of one process every `period` s, so its CPU can be taken over the control
    loop's own window afterwards: under load, start-up (imports, compiled kernels) and shutdown take far
    longer than the loop, and must not dilute or inflate the figure."""

    def __init__(self, pid: int, period: float = 0.2) -> None:
        super().__init__(daemon=True)
        self.pid, self.period, self.samples = pid, period, []
        self.stop = threading.Event()

    def run(self) -> None:
        while True:
            cpu = _cpu_s(self.pid)
            if cpu is None:
                return
            self.samples.append((time.monotonic(), cpu))
            if self.stop.wait(self.period):
                return

    def percent(self, t0: float, t1: float) -> float | None:
        """CPU % of one core between monotonic times t0 and t1 (interpolated between samples)."""
        if len(self.samples) < 2 or t1 - t0 < 1.0:
            return None
        t, c = zip(*self.samples)
        import numpy as np
        c0, c1 = np.interp([t0, t1], t, c)
        return float((c1 - c0) / (t1 - t0) * 100)


def _loop_window(files) -> tuple[float, float] | None:
    """Monotonic (s) span of the daemon's ticks: /bridge/timing log times are its monotonic clock offset
    once to read as UTC (bridge.clock), and this process's offset is the same to a few µs."""
    from mcap.reader import make_reader
    first = last = None
    for f in files:
        with open(f, "rb") as fh:
            for _, _, m in make_reader(fh).iter_messages(topics=["/bridge/timing"]):
                first = m.log_time if first is None else first
                last = m.log_time
    if first is None:
        return None
    offset = time.time_ns() - time.monotonic_ns()
    return (first - offset) / 1e9, (last - offset) / 1e9


def baud_for(rate: float) -> int:
    return 2_000_000 if rate > 500 else 921_600


def pin_process(pid: int, cpus: set[int]) -> None:
    """Every thread of process `pid` onto `cpus` (threads it starts later inherit it)."""
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            os.sched_setaffinity(int(tid), cpus)
        except OSError:  # a thread that ended meanwhile
            pass


def run_row(rate: float, seconds: float, load: str, tmp: Path, sim_priority: int, daemon_priority: int,
            config_extra: str = "", daemon_cpus: tuple[int, ...] = (), sim_cpus: tuple[int, ...] = ()) -> dict:
    baud = baud_for(rate)
    row = tmp / f"{load}-{int(rate)}"
    row.mkdir(parents=True)
    cfg = row / "bench.toml"
    cfg.write_text(CONFIG.replace("[daemon]\n", f"[daemon]\nrealtime_priority = {daemon_priority}\n"
                                  f"cpus = {list(daemon_cpus)}\n", 1) + config_extra)
    sim_json = row / "sim.json"
    busy: list[subprocess.Popen] = []
    try:
        # the load starts once the simulator is up (its start-up is not what is measured)
        with SimulatorProcess(scenario="tremor", rate_hz=rate, baud=baud, seed=3, startup_timeout_s=120.0,
                              extra=["--stats-json", str(sim_json), "--realtime-priority", str(sim_priority)]) as sim:
            if sim_cpus:
                pin_process(sim.proc.pid, set(sim_cpus))
            if load == "busy":
                busy = [subprocess.Popen([sys.executable, "-c", BUSY]) for _ in range(os.cpu_count() or 1)]
            cmd = [sys.executable, "-m", "armbridge.cli", "run", "--link", sim.device, "--config", str(cfg),
                   "--out", str(row / "rec"), "--duration", str(seconds), "--log-level", "warning"]
            p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
            trace = CpuTrace(p.pid)
            trace.start()
            out, err = p.communicate()
            trace.stop.set()
            trace.join()
    finally:
        for b in busy:  # only the processes started here, by their own handle
            b.kill()
            b.wait()
    files = sorted((row / "rec").glob("*.mcap"))
    win = _loop_window(files) if files else None
    # from 1 s into the loop (the first ticks still page in code) to its last tick
    ctl_cpu = trace.percent(win[0] + 1.0, win[1]) if win else None
    r = analyze(load_for_analysis(files, jobs=1), baud=baud) if files else {}
    w = r.get("wire", {})
    try:
        sim_timing = json.loads(sim_json.read_text())["timing"]
    except (OSError, ValueError, KeyError):
        sim_timing = {}
    return {"load": load, "rate_hz": rate, "baud": baud, "seconds": seconds, "wire": w,
            "daemon_latency_us": r.get("latency_us"), "ctl_cpu_pct": ctl_cpu, "sim": sim_timing,
            "exit": p.returncode, "stderr_tail": err.decode(errors="replace").strip().splitlines()[-3:]}


def _fmt(x, f=".2f"):
    return "-" if x is None else format(x, f)


def table(rows: list[dict]) -> str:
    head = ("| load | rate | baud | states | lag=1 | lag<=2 | p99 | p99.9 | max | p99 ms | max ms | skipped | lost "
            "| wd trips | ctl CPU % | sim stalls, its loop's longest turn | floor (periods / ms, round trip us) |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for x in rows:
        w = x["wire"]
        lp, lm, f = w.get("lag_periods") or {}, w.get("lag_ms") or {}, w.get("floor") or {}
        mi = w.get("misses") or {}
        floor = "-" if not f else (f"{f['lag_periods']} / {f['lag_ms']:.1f}, {f['round_trip_us']:.0f}"
                                   if f["lag_periods"] is not None else "line too slow")
        st = x["sim"]
        lines.append(
            f"| {x['load']} | {x['rate_hz']:g} Hz | {x['baud']} | {w.get('judged', 0)} | "
            f"{_fmt(100 * lp['share_1'] if lp else None)} % | {_fmt(100 * lp['share_le2'] if lp else None)} % | "
            f"{_fmt(lp.get('p99'), 'g')} | {_fmt(lp.get('p999'), 'g')} | {_fmt(lp.get('max'), 'g')} | "
            f"{_fmt(lm.get('p99'), '.1f')} | {_fmt(lm.get('max'), '.1f')} | {mi.get('skipped', '-')} | "
            f"{mi.get('lost', '-')} | {_fmt(w.get('watchdog_trips'), 'd')} | {_fmt(x['ctl_cpu_pct'], '.1f')} | "
            f"{st.get('stalls', '-')} ({st.get('stall_periods', '-')} periods), work max "
            f"{_fmt((st.get('work_us') or {}).get('max'), '.0f')} us | {floor} |"
            + ("" if x["exit"] == 0 else f" daemon exit {x['exit']}: {x['stderr_tail']}"))
    return "\n".join(lines)


def _cpus(text: str) -> tuple[int, ...]:
    return tuple(int(c) for c in text.split(",") if c.strip())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0, help="per row (default 60)")
    ap.add_argument("--rates", default="250,500,1000")
    ap.add_argument("--loads", default="quiet,busy", help="quiet, busy (one busy process per core), or both")
    ap.add_argument("--sim-priority", type=int, default=50,
                    help="the simulator's SCHED_FIFO priority (0: normal scheduling; default 50)")
    ap.add_argument("--daemon-priority", type=int, default=50,
                    help="[daemon] realtime_priority (default 50, the daemon's own default; 0: normal scheduling)")
    ap.add_argument("--json", metavar="OUT.jsonl", help="also write each row's figures as JSON Lines")
    ap.add_argument("--config-extra", metavar="TOML", default="",
                    help="TOML tables appended to the daemon's config, for an A/B of one setting "
                         "(e.g. '[recording]\\nprocess_priority = \"batch\"'); not [daemon]")
    ap.add_argument("--daemon-cpus", default="", metavar="LIST",
                    help="[daemon] cpus: the control thread's CPUs, e.g. 0 (default: not pinned)")
    ap.add_argument("--sim-cpus", default="", metavar="LIST",
                    help="pin the simulator's threads to these CPUs, e.g. 0 (default: not pinned)")
    ap.add_argument("--keep", metavar="DIR", type=Path,
                    help="keep each row's recording, config and simulator status under DIR/<load>-<rate>/")
    args = ap.parse_args()
    rates = [float(r) for r in args.rates.split(",")]
    loads = [x.strip() for x in args.loads.split(",")]
    if not set(loads) <= {"quiet", "busy"} or args.seconds <= 0:
        ap.error("--loads takes quiet and/or busy; --seconds must be > 0")
    print("command: " + " ".join([Path(sys.executable).name, "bench/bench_wire.py"] + sys.argv[1:]))
    print(f"load average at start: {' '.join(f'{x:.2f}' for x in os.getloadavg())}; {os.cpu_count()} cores")
    rows = []
    if args.keep is not None and args.keep.exists() and any(args.keep.iterdir()):
        ap.error(f"--keep {args.keep}: not empty")
    with (contextlib.nullcontext(str(args.keep)) if args.keep else tempfile.TemporaryDirectory()) as tmp:
        for load in loads:
            for rate in rates:
                x = run_row(rate, args.seconds, load, Path(tmp), args.sim_priority, args.daemon_priority,
                            args.config_extra.replace("\\n", "\n"), _cpus(args.daemon_cpus),
                            _cpus(args.sim_cpus))
                rows.append(x)
                print(f"  done: {load} {rate:g} Hz (load average {os.getloadavg()[0]:.2f})", flush=True)
                if args.json:
                    with open(args.json, "a") as fh:
                        fh.write(json.dumps(x) + "\n")
    print(table(rows))
    print(f"load average at end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
