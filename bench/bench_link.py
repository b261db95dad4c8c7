"""Link-layer benchmark (prints figures; not a test).

    .venv/bin/python bench/bench_link.py [--reps 3] [--frames 20000] [--rounds 2000]

1. decode: ARM_JOINT_STATE frames/s through the link's codec (`ArmlinkMAVLink.parse_buffer`) on a large
   pre-built buffer, and through the plain generated `armlink.MAVLink.parse_buffer`;
2. encode: ARM_JOINT_STATE packs/s;
3. the same frames pushed through a PTY and read by (a) a armbridge.drivers.link serial link (`recv()`) and
   (b) `mavutil.mavlink_connection(pty, dialect="armlink")` + `recv_match(type="ARM_JOINT_STATE")`,
   and the ratio of the parse_buffer path to recv_match (target >= 5x);
4. round trip over a PTY: ARM_SETPOINT out, ARM_JOINT_STATE back from an echo link in a child process
   (so the two ends do not share the GIL): p50 / p99 / max.

Each figure is the median over --reps repetitions.
"""

from __future__ import annotations

import argparse
import gc
import os
import statistics
import subprocess
import sys
import threading
import time
import tty
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from armbridge.drivers import armlink  # noqa: E402
from armbridge.drivers.link import open_link  # noqa: E402
from armbridge.drivers.signing import ArmlinkMAVLink  # noqa: E402


def joint_state(i: int) -> armlink.MAVLink_arm_joint_state_message:
    return armlink.MAVLink_arm_joint_state_message(
        1_000_000 + i, 999_000 + i, [i, -i, 2 * i, -2 * i, 3 * i, 0], [0.5, -0.5, 1.5, -1.5, 2.5, 0.1],
        i, max(i - 1, 0), [1] * 6)


def build_buffer(n: int) -> bytes:
    mav = armlink.MAVLink(None, 1, 1)
    out = bytearray()
    for i in range(n):
        out += joint_state(i).pack(mav)
        mav.seq = (mav.seq + 1) % 256
    return bytes(out)


def _clock(cpu: bool) -> float:
    # CPU time of this process (all its threads): on a shared, loaded machine it measures the work, not
    # how much of the CPU the scheduler happened to give us.
    return time.process_time() if cpu else time.perf_counter()


def bench_decode(buf: bytes, n: int, codec_cls, chunk: int | None = None, cpu: bool = True,
                 no_gc: bool = False) -> float:
    """Frames/s decoding `buf`, in one parse_buffer call or in reads of `chunk` bytes. One call keeps
    all n messages alive at once, so the cyclic GC's scans of them show up (no_gc: without them)."""
    if no_gc:
        gc.disable()
        try:
            return bench_decode(buf, n, codec_cls, chunk, cpu)
        finally:
            gc.enable()
    mav = codec_cls(None)
    got = 0
    t0 = _clock(cpu)
    if chunk is None:
        msgs = mav.parse_buffer(buf)
        got = len(msgs)
    else:
        for i in range(0, len(buf), chunk):
            got += len(mav.parse_buffer(buf[i:i + chunk]) or ())
    dt = _clock(cpu) - t0
    assert got == n
    return n / dt


def bench_encode(n: int) -> float:
    mav = armlink.MAVLink(None, 1, 1)
    msgs = [joint_state(i) for i in range(n)]
    t0 = _clock(True)
    for m in msgs:
        m.pack(mav)
        mav.seq = (mav.seq + 1) % 256
    return n / (_clock(True) - t0)


def open_pty() -> tuple[int, str]:
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    os.close(slave)
    return master, path


def _writer(master: int, buf: bytes, start: threading.Event) -> None:
    start.wait()
    view = memoryview(buf)
    while view:
        try:
            view = view[os.write(master, view[:4096]):]
        except OSError:
            return


def bench_pty_link(buf: bytes, n: int, cpu: bool = True) -> float:
    master, path = open_pty()
    link = open_link(path, heartbeat=False).open()
    start = threading.Event()
    w = threading.Thread(target=_writer, args=(master, buf, start))
    w.start()
    got = 0
    t0 = _clock(cpu)
    start.set()
    while got < n:
        rx = link.recv(timeout=5)
        if rx is None:
            break
        got += rx.msg.get_msgId() == armlink.MAVLINK_MSG_ID_ARM_JOINT_STATE
    dt = _clock(cpu) - t0
    w.join()
    link.close()
    os.close(master)
    assert got == n, f"link received {got}/{n}"
    return n / dt


def _mavutil():
    """mavutil with drivers/armlink.py importable as the pymavlink dialect `armlink` (MAVLink 2)."""
    os.environ["MAVLINK20"] = "1"
    import pymavlink.dialects.v20 as v20
    sys.modules["pymavlink.dialects.v20.armlink"] = armlink
    v20.armlink = armlink
    from pymavlink import mavutil
    mavutil.set_dialect("armlink")
    return mavutil


def bench_pty_mavutil(buf: bytes, n: int, cpu: bool = True) -> float:
    mavutil = _mavutil()
    master, path = open_pty()
    conn = mavutil.mavlink_connection(path, baud=921600, dialect="armlink")
    start = threading.Event()
    w = threading.Thread(target=_writer, args=(master, buf, start))
    w.start()
    got = 0
    t0 = _clock(cpu)
    start.set()
    while got < n:
        m = conn.recv_match(type="ARM_JOINT_STATE", blocking=True, timeout=5)
        if m is None:
            break
        got += 1
    dt = _clock(cpu) - t0
    w.join()
    conn.close()
    os.close(master)
    assert got == n, f"mavutil received {got}/{n}"
    return n / dt


def echo_main(fd: int, rounds: int) -> int:
    """Child process: answer every ARM_SETPOINT with an ARM_JOINT_STATE carrying its seq."""
    link = open_link(f"fd://{fd}", source_system=1, source_component=1, heartbeat=False).open()
    answered = 0
    while answered < rounds:
        rx = link.recv(timeout=10)
        if rx is None:
            return 1
        if rx.msg.get_msgId() == armlink.MAVLINK_MSG_ID_ARM_SETPOINT:
            st = joint_state(rx.msg.seq)
            st.setpoint_seq = rx.msg.seq
            link.send(st)
            answered += 1
    sys.stdin.read()  # keep the PTY master open until the parent has read the last answer
    link.close()
    return 0


def bench_round_trip(rounds: int) -> tuple[float, float, float]:
    master, path = open_pty()
    link = open_link(path, heartbeat=False).open()
    child = subprocess.Popen([sys.executable, __file__, "--echo", str(master), "--rounds", str(rounds)],
                             pass_fds=(master,), stdin=subprocess.PIPE)
    os.close(master)
    lat = []
    for i in range(rounds):
        sp = armlink.MAVLink_arm_setpoint_message(i, i, [0.1] * 6, i, i, 1, 1)
        t0 = time.perf_counter_ns()
        link.send(sp)
        while True:
            rx = link.recv(timeout=5)
            if rx is None:
                raise RuntimeError(f"no answer in round {i}")
            if rx.msg.get_msgId() == armlink.MAVLINK_MSG_ID_ARM_JOINT_STATE and rx.msg.setpoint_seq == i:
                break
        lat.append((time.perf_counter_ns() - t0) / 1e3)
    child.stdin.close()
    child.wait(10)
    link.close()
    lat.sort()
    return lat[len(lat) // 2], lat[int(len(lat) * 0.99) - 1], lat[-1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--frames", type=int, default=20000)
    ap.add_argument("--pty-frames", type=int, default=5000)
    ap.add_argument("--rounds", type=int, default=2000)
    ap.add_argument("--echo", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.echo is not None:
        return echo_main(args.echo, args.rounds)

    buf = build_buffer(args.frames)
    pty_buf = build_buffer(args.pty_frames)
    keys = ("dec", "dec_nogc", "dec_chunked", "dec_plain", "enc", "pty_link", "pty_mavutil", "pty_link_wall",
            "pty_mavutil_wall")
    res: dict[str, list] = {k: [] for k in keys}
    res["rt"] = []
    for _ in range(args.reps):
        res["dec"].append(bench_decode(buf, args.frames, ArmlinkMAVLink))
        res["dec_nogc"].append(bench_decode(buf, args.frames, ArmlinkMAVLink, no_gc=True))
        res["dec_chunked"].append(bench_decode(buf, args.frames, ArmlinkMAVLink, chunk=4096))
        res["dec_plain"].append(bench_decode(buf, args.frames, armlink.MAVLink))
        res["enc"].append(bench_encode(args.frames))
        res["pty_link"].append(bench_pty_link(pty_buf, args.pty_frames))
        res["pty_mavutil"].append(bench_pty_mavutil(pty_buf, args.pty_frames))
        res["pty_link_wall"].append(bench_pty_link(pty_buf, args.pty_frames, cpu=False))
        res["pty_mavutil_wall"].append(bench_pty_mavutil(pty_buf, args.pty_frames, cpu=False))
        res["rt"].append(bench_round_trip(args.rounds))
    med = {k: statistics.median(res[k]) for k in keys}
    rt = tuple(statistics.median(r[i] for r in res["rt"]) for i in range(3))
    # Ratios per repetition (measured back to back under the same load), then the median.
    ratio = lambda a, b: statistics.median(x / y for x, y in zip(res[a], res[b]))  # noqa: E731
    frame_len = len(buf) // args.frames
    print(f"armlink link benchmark: ARM_JOINT_STATE ({frame_len} B/frame), median of {args.reps} repetitions; "
          f"msgs per CPU-second of this process unless marked wall")
    print(f"  decode, ArmlinkMAVLink.parse_buffer, one {len(buf) // 1024} KiB buffer:     {med['dec']:>9,.0f} msgs/s")
    print(f"  decode, the same with the cyclic GC off ({args.frames} live messages):   {med['dec_nogc']:>9,.0f} msgs/s")
    print(f"  decode, ArmlinkMAVLink.parse_buffer, same buffer in 4 KiB reads:  {med['dec_chunked']:>9,.0f} msgs/s")
    print(f"  decode, armlink.MAVLink.parse_buffer (generated, unmodified):    {med['dec_plain']:>9,.0f} msgs/s")
    print(f"  encode, msg.pack:                                                {med['enc']:>9,.0f} msgs/s")
    print(f"  over a PTY, armbridge.drivers.link recv():                                 {med['pty_link']:>9,.0f} msgs/s"
          f"  (wall {med['pty_link_wall']:,.0f})")
    print(f"  over a PTY, mavutil recv_match(type='ARM_JOINT_STATE'):          {med['pty_mavutil']:>9,.0f} msgs/s"
          f"  (wall {med['pty_mavutil_wall']:,.0f})")
    print(f"  ratio parse_buffer / recv_match: {ratio('dec', 'pty_mavutil'):.1f}x one buffer "
          f"({ratio('dec_nogc', 'pty_mavutil'):.1f}x GC off), "
          f"{ratio('dec_chunked', 'pty_mavutil'):.1f}x 4 KiB reads (target >= 5x); "
          f"link recv() / recv_match over the PTY: {ratio('pty_link', 'pty_mavutil'):.1f}x "
          f"(wall {ratio('pty_link_wall', 'pty_mavutil_wall'):.1f}x)")
    print(f"  round trip ARM_SETPOINT -> ARM_JOINT_STATE over a PTY (echo in a child process), "
          f"{args.rounds} rounds: p50 {rt[0]:.0f} us, p99 {rt[1]:.0f} us, max {rt[2]:.0f} us (wall)")
    print(f"  (per repetition: decode {[round(x) for x in res['dec']]}, recv_match "
          f"{[round(x) for x in res['pty_mavutil']]}, rt p50 {[round(r[0]) for r in res['rt']]} us)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
