"""The loop's timing with and without a Foxglove viewer: simulator + daemon as processes, alternating
conditions, the receive -> send latency of every tick from the recording's /bridge/timing (the figures of
`armbridge analyze`) and the late ticks.

    .venv/bin/python bench/bench_live.py [--rounds 3] [--seconds 10] [--rate 500] [--conditions off,idle,viewer]
                                         [--sim-priority 50] [--loop-cpus 0]

Conditions: `off` (no --foxglove), `idle` (--foxglove, nobody connected), `viewer` (--foxglove and a
client subscribed to every channel, reading all), `console` (the viewer, and `armbridge console` on the
feed and the operator link with its page open in headless Chromium, /usr/bin/chromium via Playwright,
both started before the daemon, the browser as a desktop user's runs: without the privilege to raise its
threads' priority), `console-privileged` (the same, the browser with root's CAP_SYS_NICE: Chromium then
raises its compositor and IO threads to nice -8, above the kernel worker that delivers the serial port's
bytes), `console-nice` (as `console`, the console and the browser under nice 19), `console-nopage` (the
viewer and the console process, no browser: what the page itself adds is the difference). Each console run
prints the browser's CPU (% of one core over the run) and the lowest nice among its threads.
Every run has the same `--operator` link. Besides the host-side latency, the device-side loop timing
from the raw frames (`armbridge analyze`'s wire section): the share of states answered within 1 period,
the lag's p99 and max in periods. The simulator runs SCHED_FIFO (--sim-priority) as in bench_wire: it stands
for a controller on its own MCU, which the browser's CPU cannot slow; its own stalls are printed beside the
figures. Prints one line per run and the medians per condition, with the host's steal (the CPU time the
hypervisor gave to other machines during the run: this VM shares its host, and a run that lost CPU that
way is slowed by the host, not by what it measures), and for each condition after the first its per-round
difference from the first in the share answered within 1 period (the runs alternate, so a round is a pair).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import socket
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from e2e import RELAXED_CONFIG, DaemonProcess, wait_for, write_config  # noqa: E402

from armbridge.demo import SimulatorProcess  # noqa: E402
from bench_wire import _cpus, pin_process  # noqa: E402
from armbridge.offline.analysis import analyze, load_for_analysis  # noqa: E402


def _viewer(log_text, stop: threading.Event, counts: dict) -> None:
    from armbridge.live.client import FoxgloveClient

    port = {}
    if not wait_for(lambda: bool(m := re.search(r"Foxglove live on ws://[^:]+:(\d+)", log_text()))
                    and port.setdefault("p", int(m.group(1))), 30):
        return
    try:
        with FoxgloveClient(f"ws://127.0.0.1:{port['p']}") as c:
            while not stop.is_set():
                m = c.recv(0.1)
                if m is not None:
                    counts[m[0]] = counts.get(m[0], 0) + 1
    except Exception:  # the daemon stopped first: the run is over
        pass


class _Console:
    """`armbridge console` on the daemon's feed and operator link, its page open in headless Chromium,
    started BEFORE the daemon (the page waits, reconnecting) so that their start-up is not in the run."""

    def __init__(self, live_port: int, operator_port: int, nice: int = 0, cpus: tuple[int, ...] = (),
                 privileged: bool = False, page: bool = True) -> None:
        import subprocess

        from console_helpers import read_console_url
        from e2e import ARMBRIDGE

        prefix = ["nice", "-n", str(nice)] if nice else []
        if cpus:  # the console and the browser (all its processes) kept on these CPUs
            prefix = ["taskset", "-c", ",".join(map(str, cpus))] + prefix
        self.proc = subprocess.Popen(prefix + ARMBRIDGE + ["console", "--operator", f"udp://127.0.0.1:{operator_port}",
                                                  "--live", f"ws://127.0.0.1:{live_port}", "--listen", "127.0.0.1:0"],
                                     stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        try:
            # An operator's browser runs as their desktop user, who may not raise a thread's priority
            # (RLIMIT_NICE 0). This bench runs as root: without dropping CAP_SYS_NICE, Chromium would
            # set its compositor and IO threads to nice -8, which a rig's browser cannot do.
            browser = prefix if privileged or os.geteuid() != 0 else ["setpriv", "--bounding-set", "-sys_nice"] + prefix
            url = read_console_url(self.proc)
            self.page = None
            if page:
                self._open_page(url, browser)
            else:   # the console process alone: what the page adds is the difference
                time.sleep(2)
            self.console_cpu0 = process_cpu(self.proc.pid)
        except BaseException:  # no browser (or no page): the console process must not outlive the bench
            self.proc.kill()
            self.proc.wait()
            raise

    def _open_page(self, url: str, prefix: list[str]) -> None:
        from playwright.sync_api import sync_playwright

        self.pw = sync_playwright().start()
        exe = "/usr/bin/chromium"
        if prefix:   # the browser and all its processes at a lower priority than the loop, or off its CPUs
            wrapper = Path(tempfile.mkdtemp()) / "chromium-wrapped"
            wrapper.write_text(f'#!/bin/sh\nexec {" ".join(prefix)} {exe} "$@"\n')
            wrapper.chmod(0o755)
            exe = str(wrapper)
        self.browser = self.pw.chromium.launch(executable_path=exe, args=["--no-sandbox"])
        self.page = self.browser.new_page(viewport={"width": 1280, "height": 1000})
        self.page.goto(url)
        self.page.wait_for_selector("#arm3d")
        time.sleep(2)   # let the browser settle: its start-up is not what is measured
        self.cpu0 = browser_cpu()

    def cpu_and_nice(self, seconds: float) -> tuple[float | None, int | None, float]:
        """The browser's CPU since it settled (% of one core over `seconds`), its threads' lowest nice, and
        the console process's CPU (%)."""
        console = round(100 * (process_cpu(self.proc.pid) - self.console_cpu0) / seconds, 1)
        if self.page is None:
            return None, None, console
        cpu, nice = browser_cpu(with_nice=True)
        return round(100 * (cpu - self.cpu0[0]) / seconds, 1), nice, console

    def states(self, seconds: float) -> set:
        """The banner's states seen while the daemon runs (polled from this thread: Playwright's is one)."""
        seen, deadline = set(), time.monotonic() + seconds
        while time.monotonic() < deadline:
            if self.page is not None:
                seen.add(self.page.get_attribute("#banner", "data-state"))
            time.sleep(0.5)
        return seen

    def close(self) -> None:
        try:
            if self.page is not None:
                self.browser.close()
                self.pw.stop()
        finally:
            self.proc.terminate()
            self.proc.wait(10)


def process_cpu(pid: int) -> float:
    """CPU seconds of one process so far (user + system)."""
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def browser_cpu(with_nice: bool = False) -> tuple[float, int | None]:
    """CPU seconds of every running Chromium process, and the lowest nice among their threads."""
    total, nice = 0.0, None
    for proc in Path("/proc").iterdir():
        try:
            if not proc.name.isdigit() or not (proc / "comm").read_text().startswith("chromium"):
                continue
            total += process_cpu(int(proc.name))
            if with_nice:
                for task in (proc / "task").iterdir():
                    n = int((task / "stat").read_text().rsplit(")", 1)[1].split()[16])
                    nice = n if nice is None else min(nice, n)
        except (OSError, ValueError, IndexError):
            continue  # a process that ended meanwhile
    return total, nice


QUIET_STEAL_PCT = 1.0   # a run in which the host took less of the CPU than this is a quiet one


def cpu_times() -> list[int]:
    """The machine's CPU time so far (/proc/stat's first line, in clock ticks): user ... steal."""
    return [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:9]]


def steal_pct(before: list[int], after: list[int]) -> float:
    """The share of the machine's CPU time the hypervisor gave to others meanwhile (steal, %): a run that
    lost CPU this way was slowed by the host, not by what it measures."""
    d = [b - a for a, b in zip(before, after)]
    return round(100 * d[7] / max(sum(d), 1), 2)


def run(condition: str, seconds: float, rate: float, tmp: Path, sim_priority: int = 50,
        loop_cpus: tuple[int, ...] = ()) -> dict:
    from console_helpers import free_port

    out = tmp / condition / str(time.monotonic_ns())
    cfg = write_config(tmp, base=RELAXED_CONFIG.replace("[daemon]\n", f"[daemon]\ncpus = {list(loop_cpus)}\n", 1))
    others = tuple(sorted(set(os.sched_getaffinity(0)) - set(loop_cpus))) if loop_cpus else ()
    operator_port = free_port(socket.SOCK_DGRAM)
    extra = ["--duration", str(seconds), "--operator", f"udp://127.0.0.1:{operator_port}?listen=1"]
    live_port = free_port()
    if condition != "off":
        extra += ["--foxglove", f"127.0.0.1:{live_port}"]
    console = _Console(live_port, operator_port, nice=19 if condition == "console-nice" else 0, cpus=others,
                       privileged=condition == "console-privileged",
                       page=condition != "console-nopage") if condition.startswith("console") else None
    counts: dict = {}
    stop = threading.Event()
    sim_json = out.parent / f"sim-{out.name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    try:   # a run that raises must not leave the console (and its browser) running into the next
        # the simulator stands for a motor controller (its own MCU, which a browser on the PC cannot slow):
        # SCHED_FIFO where permitted, as in bench_wire, and its own stalls reported beside the figures
        with SimulatorProcess(scenario="demo", rate_hz=rate, baud=921600, seed=1,
                              extra=["--param", "WD_TIMEOUT_MS=400", "--stats-json", str(sim_json),
                                     "--realtime-priority", str(sim_priority)]) as sim:
            if loop_cpus:
                pin_process(sim.proc.pid, set(loop_cpus))
            d = DaemonProcess(sim.device, out, cfg, extra).start()
            cpu0 = cpu_times()
            threads = []
            if condition == "viewer" or condition.startswith("console"):
                threads.append(threading.Thread(target=_viewer, args=(lambda: d.log, stop, counts), daemon=True))
            for t in threads:
                t.start()
            seen = console.states(seconds) if console else set()
            browser = console.cpu_and_nice(seconds) if console else None
            d.wait(seconds + 60)
            steal = steal_pct(cpu0, cpu_times())
            stop.set()
            for t in threads:
                t.join(15)
    finally:
        if console:
            console.close()
    rec = sorted(out.glob("*.mcap"))[0]
    r = analyze(load_for_analysis(rec))
    lag = (r.get("wire") or {}).get("lag_periods") or {}
    res = {"duration_s": round(r["duration_s"], 2), "p50_us": r["latency_us"]["p50"], "p99_us": r["latency_us"]["p99"],
           "late_pct": r["late_ticks"]["percent"], "ticks": r["ticks"], "viewer_msgs": sum(counts.values()),
           "share_1": lag.get("share_1"), "lag_p99": lag.get("p99"), "lag_max": lag.get("max"), "steal_pct": steal}
    try:
        st = json.loads(sim_json.read_text())["timing"]
        res["sim_stalls"], res["sim_tick_late_max_us"] = st["stalls"], round(st["tick_late_us"]["max"])
    except (OSError, ValueError, KeyError, TypeError):
        res["sim_stalls"] = None
    if console:
        res["page_states"] = sorted(x for x in seen if x)
        res["browser_cpu_pct"], res["browser_min_nice"], res["console_cpu_pct"] = browser
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=500.0)
    ap.add_argument("--conditions", default="off,idle,viewer", help="comma-separated, run alternately")
    ap.add_argument("--sim-priority", type=int, default=50,
                    help="the simulator's SCHED_FIFO priority (0: normal scheduling, where the browser's CPU "
                         "slows the 'controller' itself; default 50)")
    ap.add_argument("--loop-cpus", default="", metavar="LIST",
                    help="the daemon's control thread ([daemon] cpus) and the simulator on these CPUs, the console "
                         "and the browser on the others (default: nothing pinned)")
    args = ap.parse_args()
    results: dict[str, list] = {c: [] for c in args.conditions.split(",")}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.rounds):
            for cond in results:
                r = run(cond, args.seconds, args.rate, Path(tmp), args.sim_priority,
                        _cpus(args.loop_cpus))
                results[cond].append(r)
                print(f"round {k} {cond:6s} {r}", flush=True)
    for cond, rs in results.items():
        med = {key: statistics.median(r[key] for r in rs) for key in ("p50_us", "p99_us", "late_pct")}
        wire = {key: statistics.median(r[key] for r in rs if r[key] is not None) if any(r[key] is not None for r in rs)
                else float("nan") for key in ("share_1", "lag_p99", "lag_max")}
        stalls = [r["sim_stalls"] for r in rs if r.get("sim_stalls") is not None]
        print(f"{cond:7s} medians of {len(rs)}: latency p50 {med['p50_us']:.1f} us, p99 {med['p99_us']:.1f} us, "
              f"late {med['late_pct']:.2f} %; device side: answered within 1 period {100 * wire['share_1']:.2f} %, "
              f"lag p99 {wire['lag_p99']:g}, max {wire['lag_max']:g} periods; simulator stalls "
              f"{statistics.median(stalls) if stalls else '-'}" + (
                  f"; browser CPU {statistics.median(r['browser_cpu_pct'] or 0 for r in rs):.1f} % of a core, its threads' "
                  f"lowest nice {min((r['browser_min_nice'] for r in rs if r['browser_min_nice'] is not None), default='-')}, "
                  f"the console process "
                  f"{statistics.median(r['console_cpu_pct'] for r in rs):.1f} %" if cond.startswith("console") else "") +
              f"; host steal {statistics.median(r['steal_pct'] for r in rs):.2f} %")
    # the host's own noise, apart: the runs in which the hypervisor took less than QUIET_STEAL_PCT
    for cond, rs in results.items():
        quiet = sorted(100 * r["share_1"] for r in rs if r["steal_pct"] < QUIET_STEAL_PCT and r["share_1"] is not None)
        if quiet:
            print(f"{cond}: the {len(quiet)} runs with host steal < {QUIET_STEAL_PCT:g} %: answered within 1 period "
                  f"median {statistics.median(quiet):.2f} % ({quiet[0]:.2f}-{quiet[-1]:.2f})")
    # the runs alternate, so each round is a pair run minutes apart at most: the noise of the shared host
    # moves both, and the sign of the per-round difference says more than the medians alone
    base, *others = results
    for cond in others:
        diffs = [r["share_1"] - b["share_1"] for r, b in zip(results[cond], results[base])
                 if r["share_1"] is not None and b["share_1"] is not None]
        if diffs:
            print(f"{cond} against {base}, per round: answered within 1 period "
                  f"{', '.join(f'{100 * x:+.2f}' for x in diffs)} points; median {100 * statistics.median(diffs):+.2f}, "
                  f"lower in {sum(x < 0 for x in diffs)} of {len(diffs)} rounds")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
