"""Benchmark: `armbridge analyze` throughput on a synthetic 1 kHz session.

    .venv/bin/python bench/bench_analysis.py [--minutes 5] [--repeat 3] [--keep FILE]

Generates a session of the contract's shape (per tick: raw rx/tx frames, joint state, patient signals,
synergy status, set-point, timing; /tf at 50 Hz; link stats at 1 Hz; zstd chunks of 1 MiB) by tiling the
ground truth of tests/session_factory.py, then times `load_session` (the MCAP scan + JSON decoding) and
`analyze` separately. Prints medians: messages/s, minutes of recording analysed per second, and the
projected time for one hour (3.6 M ticks); the target is <= 60 s on the 2-core machine.

The bench writes MCAP records itself (mcap's Writer costs ~30 µs per message, an hour would take
hours to generate); a self-check reads the result back with mcap's reference StreamReader.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import struct
import sys
import tempfile
import time
import zlib
from pathlib import Path

import zstandard

NS = 1_000_000_000
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

import session_factory as sf  # noqa: E402
from armbridge.offline.analysis import analyze, load_for_analysis  # noqa: E402
from armbridge.offline.recording import MAGIC, load_session  # noqa: E402
from armbridge.drivers import armlink  # noqa: E402


def _s(x: str) -> bytes:
    b = x.encode()
    return struct.pack("<I", len(b)) + b


def _rec(op: int, body: bytes) -> bytes:
    return struct.pack("<BQ", op, len(body)) + body


def _map(d: dict) -> bytes:
    body = b"".join(_s(k) + _s(v) for k, v in d.items())
    return struct.pack("<I", len(body)) + body


class FastWriter:
    """Minimal MCAP writer: header, schemas, channels, metadata, zstd chunks, data end, footer."""

    def __init__(self, fh, chunk_bytes: int = 1 << 20):
        self.fh, self.chunk_bytes = fh, chunk_bytes
        self.buf: list[bytes] = []
        self.size = 0
        self.t_lo, self.t_hi = None, 0
        self.zc = zstandard.ZstdCompressor(level=1)
        fh.write(MAGIC + _rec(0x01, _s("") + _s("armbridge bench")))

    def schema(self, sid, name, data):
        self.fh.write(_rec(0x03, struct.pack("<H", sid) + _s(name) + _s("jsonschema") + struct.pack("<I", len(data)) + data))

    def channel(self, cid, sid, topic, enc):
        self.fh.write(_rec(0x04, struct.pack("<HH", cid, sid) + _s(topic) + _s(enc) + _map({})))

    def metadata(self, name, d):
        self.fh.write(_rec(0x0C, _s(name) + _map(d)))

    def message(self, cid, seq, t, data: bytes):
        r = struct.pack("<BQHIQQ", 0x05, 22 + len(data), cid, seq & 0xFFFFFFFF, t, t) + data
        self.buf.append(r)
        self.size += len(r)
        self.t_lo = t if self.t_lo is None else min(self.t_lo, t)
        self.t_hi = max(self.t_hi, t)
        if self.size >= self.chunk_bytes:
            self.flush()

    def flush(self):
        if not self.buf:
            return
        raw = b"".join(self.buf)
        comp = self.zc.compress(raw)
        self.fh.write(_rec(0x06, struct.pack("<QQQI", self.t_lo, self.t_hi, len(raw), zlib.crc32(raw))
                           + _s("zstd") + struct.pack("<Q", len(comp)) + comp))
        self.buf, self.size, self.t_lo, self.t_hi = [], 0, None, 0

    def finish(self):
        self.flush()
        self.fh.write(_rec(0x0F, struct.pack("<I", 0)) + _rec(0x02, struct.pack("<QQI", 0, 0, 0)) + MAGIC)


def generate(path: Path, minutes: float) -> int:
    """Write `minutes` of 1 kHz session by tiling the factory's ground truth; returns messages written."""
    g = sf.build_truth(sf.SessionSpec())
    base_n = g["n"]
    n = int(minutes * 60 * 1000)
    mav = armlink.MAVLink(None, 1, 1)
    # Raw frames are not decoded by analysis; real-sized frames made once and reused.
    js_frame = bytes(armlink.MAVLink_arm_joint_state_message(1, 2, [1] * 6, [0.5] * 6, 3, 4, [0] * 6).pack(mav))
    sp_frame = bytes(armlink.MAVLink_arm_setpoint_message(1, 2, [0.1] * 6, 3, 3, 1, 1).pack(mav))
    td_frame = bytes(armlink.MAVLink_arm_transducer_message(1, [32768] * 4, 3, 0, 1).pack(mav))
    topics = list(sf.SCHEMAS) + ["/mavlink/rx/arm", "/mavlink/tx/arm", "/mavlink/rx/transducer"]
    cid = {t: i + 1 for i, t in enumerate(topics)}
    count = 0
    with open(path, "wb") as fh:
        w = FastWriter(fh)
        for i, (t, (name, schema)) in enumerate(sf.SCHEMAS.items()):
            w.schema(i + 1, name, schema)
            w.channel(cid[t], i + 1, t, "json")
        for t in topics[len(sf.SCHEMAS):]:
            w.channel(cid[t], 0, t, "mavlink")
        w.metadata("geometry", {"a": repr(sf.A_M), "l": repr(sf.L_M), "limits": json.dumps(sf.LIMITS)})
        w.metadata("armbridge", {"version": "bench", "config_toml": sf.CONFIG_TOML})
        t0 = 1_765_650_000_000_000_000
        prev = ""
        for k in range(n):
            b = k % base_n
            th = t0 + k * 1_000_000 + int(g["t_host"][b] - g["t_host"][0] - b * 1_000_000)
            tdev = 5_000_000_000 + k * 1_000_000
            q, qd = g["q"][b].tolist(), g["qd"][b].tolist()
            st, mode = g["state"][b], g["mode"][b]
            lat = int(g["latency"][b])
            if st != prev:
                w.message(cid["/bridge/state"], k, th, json.dumps({"state": st, "previous": prev, "event":
                          "fault" if st == "FAULT" else "transition", "reason": "bench"}).encode())
                prev = st
            w.message(cid["/mavlink/rx/arm"], k, th, js_frame)
            w.message(cid["/arm/joint_state"], k, th, (
                '{"seq":%d,"t_device":{"sec":%d,"nsec":%d},"position":[%r,%r,%r,%r,%r],"velocity":[%r,%r,%r,%r,%r],'
                '"s4_position":%r,"s4_velocity":%r,"flags":[0,0,0,0,0,0],"setpoint_seq":%d}'
                % (k, *divmod(tdev, NS), *q, *qd, -q[3] / 2, -qd[3] / 2, k - 1)).encode())
            w.message(cid["/mavlink/rx/transducer"], k, th + 10_000, td_frame)
            ph, tht = float(g["phi"][b]), float(g["theta"][b])
            w.message(cid["/patient/signals"], k, th + 10_000, (
                '{"seq":%d,"t_device":{"sec":%d,"nsec":%d},"raw":[40000,30000,35000,32768],"u":[0.5,%r,%r],"v_w":0.08,'
                '"phi":%r,"theta":%r,"buttons":0,"selector":"%s","valid":true,"reason":""}'
                % (k, *divmod(tdev, NS), ph / 1.5708, tht / 1.5708, ph, tht, mode)).encode())
            w.message(cid["/synergy/status"], k, th + 100_000, (
                '{"mode":"%s","memory":{"phi":null,"theta":null,"alpha_s":null,"gamma_w":null},'
                '"references":{"alpha_s":%r,"gamma_w":%r},"wrist_velocity":[0.01,0.02,0.03],"scale":1.0,'
                '"limit":"none","reason":""}' % (mode if st == "ACTIVE" else "STOP", q[2], q[4])).encode())
            w.message(cid["/mavlink/tx/arm"], k, th + lat, sp_frame)
            w.message(cid["/arm/setpoint"], k, th + lat, (
                '{"seq":%d,"state_seq":%d,"velocity":[%r,%r,%r,%r,%r,0.0],"zero":%s}'
                % (k, k, *(x + 0.001 for x in qd[:5]), "false" if st == "ACTIVE" else "true")).encode())
            w.message(cid["/bridge/timing"], k, th + lat, (
                '{"state_seq":%d,"t_rx":{"sec":%d,"nsec":%d},"t_tx":{"sec":%d,"nsec":%d},"latency_ns":%d,"late":%s}'
                % (k, *divmod(th, NS), *divmod(th + lat, NS), lat, "true" if lat > 1_000_000 else "false")).encode())
            count += 9
            if k % 20 == 0:
                w.message(cid["/tf"], k, th + 200_000, json.dumps(sf._tf(th, g["q"][b])).encode())
                count += 1
            if k % 1000 == 999:
                for link in ("arm", "transducer"):
                    w.message(cid["/link/stats"], k, th + lat + 1000, json.dumps(
                        {"link": link, "up": True, **dict.fromkeys(("bytes_in", "bytes_out", "frames_in", "frames_out", "crc_errors", "seq_gaps",
                          "signature_rejects", "reconnects", "dropped_by_recorder"), k)}).encode())
                    count += 1
        w.finish()
    return count


def _cpu() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def self_check(path: Path) -> None:
    """The bench's writer must produce MCAP that mcap's own reader accepts."""
    from mcap.stream_reader import StreamReader
    with open(path, "rb") as fh:
        n = sum(1 for r in StreamReader(fh, validate_crcs=True).records if type(r).__name__ == "Message")
    s = load_session(path)
    assert n == sum(len(c["log_time_ns"]) for c in s.topics.values()) + sum(len(r.data) for r in s.raw.values())
    assert not s.errors, s.errors


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=5.0, help="recording length to generate (default 5)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="load processes (default: cores)")
    ap.add_argument("--keep", metavar="FILE", help="write the session here (and reuse it if it exists)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        small = Path(tmp) / "check.mcap"
        generate(small, 0.05)
        self_check(small)
        path = Path(args.keep) if args.keep else Path(tmp) / "bench.mcap"
        if not path.exists():
            t = time.perf_counter()
            generate(path, args.minutes)
            print(f"generated {args.minutes} min in {time.perf_counter() - t:.1f} s: {path.stat().st_size / 1e6:.1f} MB")
        load_t, ana_t, cpu_t = [], [], []
        for _ in range(args.repeat):
            t, c = time.perf_counter(), _cpu()
            s = load_for_analysis(path, jobs=args.jobs)
            load_t.append(time.perf_counter() - t)
            cpu_t.append(_cpu() - c)
            t = time.perf_counter()
            r = analyze(s)
            ana_t.append(time.perf_counter() - t)
            del s
        minutes = r["duration_s"] / 60
        n_msgs = sum(r["messages"].values())
        load_m, ana_m = statistics.median(load_t), statistics.median(ana_t)
        total = load_m + ana_m
        print(f"session: {minutes:.2f} min, {r['ticks']} ticks, {n_msgs} messages in the file "
              f"(file {path.stat().st_size / 1e6:.1f} MB; raw frames and /patient/signals scanned, not decoded)")
        print(f"load_session (scan + JSON): median {load_m:.2f} s  ({n_msgs / load_m:,.0f} msg/s)")
        print(f"analyze (numpy):            median {ana_m:.2f} s")
        print(f"total: median {total:.2f} s = {minutes / total:.2f} min of recording per s; "
              f"projected one hour (3.6 M ticks): {60 / (minutes / total):.1f} s (target <= 60 s)")
        cpu_m = statistics.median(cpu_t)
        print(f"load_session CPU time (this process + workers): median {cpu_m:.2f} s -> one hour needs "
              f"{60 / minutes * cpu_m:.1f} CPU-s ({60 / minutes * cpu_m / max(1, args.jobs):.1f} s wall on "
              f"{args.jobs} idle cores); the wall figures above depend on what else runs")
        print(f"cpu: {os.cpu_count()} cores, --jobs {args.jobs}; runs: load {['%.2f' % x for x in load_t]}, analyze {['%.2f' % x for x in ana_t]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
