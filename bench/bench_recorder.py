"""Recorder benchmark, thread sink (armbridge.recorder.ThreadRecorder): caller-side enqueue cost, and sustained
recording at a 1 kHz session's load.

    .venv/bin/python bench/bench_recorder.py [--seconds 5] [--burst-ticks 20000]

Per 1 kHz tick the daemon records 3 raw frames (rx ARM_JOINT_STATE, rx ARM_TRANSDUCER, tx ARM_SETPOINT,
real frames from the armlink codec) and 6 typed topics (joint_state, setpoint, patient_signals,
synergy_status, timing, tf). Prints: median / p99 ns per write_raw() and write() call on the caller
thread; at the paced 1 kHz load the queue high-water, drops, MCAP bytes/s and process CPU; and the
unpaced capacity (ticks/s the recorder thread absorbs).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from armbridge import topics  # noqa: E402
from armbridge.recorder import RecorderConfig, ThreadRecorder  # noqa: E402
from armbridge.drivers import armlink  # noqa: E402

METADATA = {"armbridge": {"version": "bench"}, "geometry": {"a": "0.04", "l": "0.28"}}


class _Sink:
    def write(self, b):
        pass


def frames(i: int) -> tuple[bytes, bytes, bytes]:
    mav = armlink.MAVLink(_Sink(), srcSystem=1, srcComponent=1)
    js = mav.arm_joint_state_encode(i * 1000, i * 1000, [i, -i, 2 * i, 3 * i, 4 * i, 5 * i],
                                    [0.1, 0.2, 0.3, 0.4, 0.5, 0.6], i, i, [0] * 6).pack(mav)
    tr = mav.arm_transducer_encode(i * 1000, [32768, 40000, 30000, 32768], i, 0, 1).pack(mav)
    sp = mav.arm_setpoint_encode(i * 1000, i * 1000, [0.0, 0.1, -0.1, 0.2, 0.0, 0.0], i, i, 1, 1).pack(mav)
    return bytes(js), bytes(tr), bytes(sp)


def tick_messages(i: int, t: int) -> list[tuple[str, dict]]:
    q = [0.1 + 1e-4 * i, -0.2, 0.3, 1.2, 0.05]
    return [
        (topics.JOINT_STATE, {"seq": i, "t_device": topics.seconds_nanos(t), "position": q, "velocity": [0.01] * 5,
                              "s4_position": -0.6, "s4_velocity": 0.0, "flags": [0] * 6, "setpoint_seq": i - 1}),
        (topics.SETPOINT, {"seq": i, "state_seq": i, "velocity": [0.0, 0.1, -0.1, 0.2, 0.0, 0.0], "zero": False}),
        (topics.PATIENT_SIGNALS, {"seq": i, "t_device": topics.seconds_nanos(t), "raw": [49152, 32768, 16384, 32768],
                                  "u": [1.0, 0.0, -1.0], "v_w": 0.15, "phi": 0.0, "theta": -math.pi / 2,
                                  "buttons": 0, "selector": "TANGENTIAL", "valid": True, "reason": ""}),
        (topics.SYNERGY_STATUS, {"mode": "TANGENTIAL", "memory": {"phi": None, "theta": None, "alpha_s": None,
                                                                  "gamma_w": None},
                                 "references": {"alpha_s": 0.3, "gamma_w": None}, "wrist_velocity": [0.1, 0, 0],
                                 "scale": 1.0, "limit": "none", "reason": ""}),
        (topics.BRIDGE_TIMING, {"state_seq": i, "t_rx": topics.seconds_nanos(t), "t_tx": topics.seconds_nanos(t + 200_000), "latency_ns": 200_000,
                                "late": False}),
        (topics.TF, {"transforms": [{"timestamp": topics.seconds_nanos(t), "parent_frame_id": p,
                                     "child_frame_id": c, "translation": {"x": 0.0, "y": 0.0, "z": 0.04},
                                     "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
                                    for p, c in zip(topics.TF_FRAMES, topics.TF_FRAMES[1:])]}),
    ]


def one_tick(rec: ThreadRecorder, i: int, fr, msgs) -> None:
    t = time.time_ns()
    rec.write_raw("arm", "rx", fr[0], t)
    rec.write_raw("transducer", "rx", fr[1], t)
    rec.write_raw("arm", "tx", fr[2], t)
    for topic, m in msgs:
        rec.write(topic, t, dict(m))


def pct(values: list[int], p: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(p * len(s)))]


def bench_enqueue(out: Path, n: int = 20000) -> None:
    fr = frames(1)
    msg = tick_messages(1, 0)[4][1]
    with ThreadRecorder(RecorderConfig(out_dir=out, prefix="enqueue", min_free_bytes=0), METADATA) as rec:
        clock = time.perf_counter_ns
        empty = []
        for _ in range(n):
            t0 = clock()
            empty.append(clock() - t0)
        base = statistics.median(empty)
        raw_ns, json_ns = [], []
        for i in range(n):
            t0 = clock()
            rec.write_raw("arm", "rx", fr[0], i)
            raw_ns.append(clock() - t0)
            t0 = clock()
            rec.write(topics.BRIDGE_TIMING, i, msg)
            json_ns.append(clock() - t0)
            if i % 500 == 0:
                time.sleep(0.002)  # let the recorder thread drain, as a real 1 kHz loop would
        print(f"enqueue cost (caller thread, timer overhead {base:.0f} ns subtracted), n={n}:")
        for name, v in (("write_raw", raw_ns), ("write", json_ns)):
            print(f"  {name:9s}: median {statistics.median(v) - base:6.0f} ns   p99 {pct(v, 0.99) - base:7.0f} ns"
                  f"   max {max(v) - base:9.0f} ns")
        print(f"  dropped {rec.stats.dropped}, queue high-water {rec.stats.queue_high_water}")


def bench_paced(out: Path, seconds: float) -> None:
    rec = ThreadRecorder(RecorderConfig(out_dir=out, prefix="paced", min_free_bytes=0), METADATA).start()
    n = int(seconds * 1000)
    cpu0, t0 = os.times(), time.monotonic()
    next_t = t0
    late = 0
    tick_ns = []
    for i in range(n):
        fr, msgs = fr_cache(i), tick_messages(i, time.time_ns())
        c0 = time.perf_counter_ns()
        one_tick(rec, i, fr, msgs)
        tick_ns.append(time.perf_counter_ns() - c0)
        next_t += 0.001
        delay = next_t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        else:
            late += 1
    elapsed = time.monotonic() - t0
    cpu1 = os.times()
    t_close = time.monotonic()
    rec.close()
    close_s = time.monotonic() - t_close
    st = rec.stats
    size = sum(p.stat().st_size for p in rec.paths)
    cpu = (cpu1.user + cpu1.system - cpu0.user - cpu0.system) / elapsed
    print(f"paced 1 kHz session load for {elapsed:.1f} s ({n} ticks x 9 messages, {late} ticks behind schedule):")
    print(f"  written {st.written} of {st.enqueued}, dropped {st.dropped}, queue high-water {st.queue_high_water}")
    print(f"  MCAP {size / elapsed / 1e3:.1f} kB/s ({size / n:.0f} B/tick, zstd chunks), close() took {close_s * 1e3:.0f} ms")
    print(f"  process CPU {cpu * 100:.0f} % of one core (producer loop + JSON + recorder thread)")
    print(f"  caller time per tick (9 writes): median {statistics.median(tick_ns) / 1e3:.1f} us, "
          f"p99 {pct(tick_ns, 0.99) / 1e3:.1f} us, max {max(tick_ns) / 1e3:.0f} us "
          f"(GIL switch interval {sys.getswitchinterval() * 1e3:.1f} ms)")


_FR = {}


def fr_cache(i: int):
    if not _FR:
        _FR["f"] = frames(0)
    return _FR["f"]


def bench_burst(out: Path, ticks: int) -> None:
    rec = ThreadRecorder(RecorderConfig(out_dir=out, prefix="burst", queue_size=ticks * 9 + 1, min_free_bytes=0),
                         METADATA).start()
    fr = frames(3)
    msgs = tick_messages(3, 0)
    t0 = time.monotonic()
    for i in range(ticks):
        one_tick(rec, i, fr, msgs)
    t_enq = time.monotonic() - t0
    rec.close()
    total = time.monotonic() - t0
    st = rec.stats
    print(f"unpaced burst of {ticks} ticks: enqueue {t_enq:.2f} s, recorded all {st.written} messages in {total:.2f} s"
          f" -> capacity {ticks / total:.0f} ticks/s ({st.written / total:.0f} messages/s),"
          f" {st.bytes_written / total / 1e6:.2f} MB/s")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="duration of the paced 1 kHz run")
    ap.add_argument("--burst-ticks", type=int, default=20000)
    ap.add_argument("--switch-interval-ms", type=float, default=None,
                    help="sys.setswitchinterval for the run (the daemon's choice; Python's default is 5 ms)")
    args = ap.parse_args()
    if args.switch_interval_ms is not None:
        sys.setswitchinterval(args.switch_interval_ms / 1e3)
    with tempfile.TemporaryDirectory() as d:
        bench_enqueue(Path(d))
        bench_paced(Path(d), args.seconds)
        bench_burst(Path(d), args.burst_ticks)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
