"""Cost of the live view on a 1 kHz loop: offer() per call, and the loop's tick-to-tick jitter with and
without the view writing a .rrd (the worker's FK and Rerun calls share the GIL with the loop).

    .venv/bin/python bench/bench_liveview.py [--seconds 5]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from armbridge.liveview import LiveView
from armbridge.synergy import ArmGeometry, SynergyConfig, SynergyInputs, SynergyState, step


def loop(seconds: float, view) -> tuple[np.ndarray, np.ndarray]:
    out, _ = step(SynergyConfig.default(), SynergyState.initial(), SynergyInputs(
        dt_s=0.001, q_measured=(0.0, 0.2, 0.0, 1.2, 0.0), qdot_measured=(0.0,) * 5, s4_measured=-0.6,
        raw_channels=(32768,) * 4, sample_age_s=0.001, selector=1, active=False))
    n = int(seconds * 1000)
    cost, gap = np.empty(n), np.empty(n)
    t_next = time.perf_counter()
    last = t_next
    for i in range(n):
        t_next += 1e-3
        while time.perf_counter() < t_next:  # a busy 1 kHz tick, like a control loop
            pass
        now = time.perf_counter()
        gap[i], last = now - last, now
        q = (0.3 * np.sin(i * 1e-3), 0.2, 0.0, 1.2, 0.0)
        t0 = time.perf_counter_ns()
        if view is not None:
            view.offer(time.time_ns(), q, out)
        cost[i] = time.perf_counter_ns() - t0
    return cost, gap


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5.0)
    args = ap.parse_args()
    sys.setswitchinterval(0.0005)  # as the daemon does
    with tempfile.TemporaryDirectory() as d:
        _, gap0 = loop(args.seconds, None)
        view = LiveView(str(Path(d) / "bench.rrd"), ArmGeometry())
        cost, gap1 = loop(args.seconds, view)
        view.close()
        print(f"offer(): median {np.median(cost) / 1e3:.2f} us, p99 {np.percentile(cost, 99) / 1e3:.2f} us, "
              f"max {cost.max() / 1e3:.1f} us  ({view.stats})")
        for name, g in (("without view", gap0), ("with view   ", gap1)):
            print(f"1 kHz loop {name}: tick gap p50 {np.median(g) * 1e3:.3f} ms, p99 "
                  f"{np.percentile(g, 99) * 1e3:.3f} ms, max {g.max() * 1e3:.2f} ms")


if __name__ == "__main__":
    main()
