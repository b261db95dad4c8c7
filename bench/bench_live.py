"""The loop's timing with and without a Foxglove viewer: simulator + daemon as processes, alternating
conditions, the receive -> send latency of every tick from the recording's /bridge/timing (the figures of
`armbridge analyze`) and the late ticks.

    .venv/bin/python bench/bench_live.py [--rounds 3] [--seconds 10] [--rate 500]

Conditions: `off` (no --foxglove), `idle` (--foxglove, nobody connected), `viewer` (--foxglove and a
client subscribed to every channel, reading all). Prints one line per run and the medians per condition.
"""

from __future__ import annotations

import argparse
import re
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from e2e import DaemonProcess, wait_for, write_config  # noqa: E402

from armbridge.demo import SimulatorProcess  # noqa: E402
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


def run(condition: str, seconds: float, rate: float, tmp: Path) -> dict:
    out = tmp / condition / str(time.monotonic_ns())
    cfg = write_config(tmp)
    extra = ["--duration", str(seconds)]
    if condition != "off":
        extra += ["--foxglove", "127.0.0.1:0"]
    counts: dict = {}
    stop = threading.Event()
    with SimulatorProcess(scenario="demo", rate_hz=rate, baud=921600, seed=1,
                          extra=["--param", "WD_TIMEOUT_MS=400"]) as sim:
        d = DaemonProcess(sim.device, out, cfg, extra).start()
        t = None
        if condition == "viewer":
            t = threading.Thread(target=_viewer, args=(lambda: d.log, stop, counts), daemon=True)
            t.start()
        d.wait(seconds + 60)
        stop.set()
        if t:
            t.join(5)
    rec = sorted(out.glob("*.mcap"))[0]
    r = analyze(load_for_analysis(rec))
    return {"p50_us": r["latency_us"]["p50"], "p99_us": r["latency_us"]["p99"],
            "late_pct": r["late_ticks"]["percent"], "ticks": r["ticks"], "viewer_msgs": sum(counts.values())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=500.0)
    args = ap.parse_args()
    results: dict[str, list] = {"off": [], "idle": [], "viewer": []}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.rounds):
            for cond in results:
                r = run(cond, args.seconds, args.rate, Path(tmp))
                results[cond].append(r)
                print(f"round {k} {cond:6s} {r}", flush=True)
    for cond, rs in results.items():
        med = {key: statistics.median(r[key] for r in rs) for key in ("p50_us", "p99_us", "late_pct")}
        print(f"{cond:6s} medians of {len(rs)}: latency p50 {med['p50_us']:.1f} us, p99 {med['p99_us']:.1f} us, "
              f"late {med['late_pct']:.2f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
