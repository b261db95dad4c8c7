"""Per-frame cost of the link's tap (prints figures; not a test).

    .venv/bin/python bench/bench_tap.py [--frames 20000] [--reps 5]

Over a loop:// pair (a real socket pair): (1) send(): ARM_SETPOINT frames packed and written, (2) the
receive path: a read of 16 ARM_JOINT_STATE frames decoded and returned by recv(). Each with no tap and
with one no-op tap (`Link.add_tap`, when the link has it: on an older tree only "no tap" is measured).
The tap's cost per frame is the difference. Median over --reps, in µs per frame.
"""

from __future__ import annotations

import argparse
import gc
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from armbridge.drivers import armlink  # noqa: E402
from armbridge.drivers.link import open_link  # noqa: E402

BURST = 16


def _pair(name: str):
    a = open_link(f"loop://{name}", heartbeat=False, name="a").open()
    b = open_link(f"loop://{name}", heartbeat=False, name="b", source_component=1).open()
    return a, b


def bench_send(frames: int, tap) -> float:
    a, b = _pair(f"send{id(tap)}{time.monotonic_ns()}")
    if tap is not None:
        a.add_tap(tap)
    msg = armlink.MAVLink_arm_setpoint_message(1, 2, [0.1] * 6, 3, 0, 1, 1)
    try:
        gc.disable()
        t0 = time.perf_counter()
        for i in range(frames):
            a.send(msg)
            if i % 64 == 63:
                b._read_once()  # keep the socket buffer from filling; the reader's cost is small here
                b._rx.clear()
        return (time.perf_counter() - t0) / frames * 1e6
    finally:
        gc.enable()
        a.close(), b.close()


def bench_recv(frames: int, tap) -> float:
    a, b = _pair(f"recv{id(tap)}{time.monotonic_ns()}")
    if tap is not None:
        b.add_tap(tap)
    mav = armlink.MAVLink(None, 1, 1)
    burst = b"".join(armlink.MAVLink_arm_joint_state_message(i, i, [0] * 6, [0.0] * 6, i, 0, [1] * 6).pack(mav)
                     for i in range(BURST))
    try:
        gc.disable()
        total = 0.0
        for _ in range(frames // BURST):
            a.send_raw(burst)
            t0 = time.perf_counter()
            n = 0
            while n < BURST:
                if b.recv(timeout=1.0) is not None:
                    n += 1
            total += time.perf_counter() - t0
        return total / (frames // BURST * BURST) * 1e6
    finally:
        gc.enable()
        a.close(), b.close()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=20000)
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args()
    from armbridge.drivers.link import Link
    has_tap = hasattr(Link, "add_tap")

    def noop(direction, raw, t_ns, read_id):
        pass

    taps = {"no tap": None, **({"one no-op tap": noop} if has_tap else {})}
    for what, fn in (("send", bench_send), ("recv", bench_recv)):
        for label, tap in taps.items():
            us = statistics.median(fn(args.frames, tap) for _ in range(args.reps))
            print(f"{what:5s} {label:14s} {us:7.3f} µs/frame")


if __name__ == "__main__":
    main()
