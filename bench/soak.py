"""Soak: long operation of the daemon against the simulator (both real processes over a PTY), recording
with small rotation limits, no faults injected; samples the daemon's RSS and open fds, and at the end
counts frames the simulator sent against frames recorded on /mavlink/rx/* over every rotated part.

    .venv/bin/python bench/soak.py                         # lockstep, 0.05 simulated hours (default)
    .venv/bin/python bench/soak.py --sim-hours 4           # the long one: 4 h of simulated operation
    .venv/bin/python bench/soak.py --realtime-minutes 10   # real time instead of lockstep

The patient scenario (written to the work folder) arms once and then repeats a 10 s cycle of
translatory reaches down/up and left/right for the whole soak. In lockstep the end is found exactly:
a no-op parameter set is scheduled at the target scenario time (`--at T:STATUS_HZ=10`), and the
simulator's log line for it tells the driver to stop the daemon (SIGINT), so --sim-hours is device time.

Loss accounting: `sent` is the simulator's final `tx_frames`; `recorded` is the number of messages on
/mavlink/rx/* over all parts (the summary statistics). The difference includes frames the daemon could
not have read: heartbeats sent before it opened the PTY and frames sent between its exit and the
simulator's; so the loss *inside* the session is also counted from the MAVLink sequence numbers of the
recorded frames per (sysid, compid): `seq gaps` = frames missing between consecutive recorded frames.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mcap.reader import make_reader  # noqa: E402

from armbridge import topics  # noqa: E402
from armbridge.drivers.codec import parse_header  # noqa: E402

ARMBRIDGE = [sys.executable, "-m", "armbridge.cli"]

CONFIG = """
[daemon]
stale_state_s = 0.5
stale_transducer_s = 0.5
heartbeat_timeout_s = 3.0
arm_neutral_hold_s = 0.05
enable_timeout_s = 2.0
[synergy.mapping]
max_age_s = 0.5
[recording]
rotate_seconds = {rotate_s}
rotate_bytes = {rotate_b}
"""


def cycle_scenario(total_s: float) -> list[dict]:
    """Arm at 1 s, then 10 s cycles: down, up, left, right at u1 = 0.4 in translatory mode."""
    s = [{"t_s": 0.0, "u1": 0, "u2": 0, "u3": 0, "buttons": 0, "selector": 0},
         {"t_s": 1.0, "u1": 0, "u2": 0, "u3": 0, "buttons": 1, "selector": 0},
         {"t_s": 1.5, "u1": 0, "u2": 0, "u3": 0, "buttons": 0, "selector": 2}]
    moves = [(0.0, 0.4), (0.0, -0.4), (0.5, 0.0), (-0.5, 0.0)]
    t = 2.0
    while t < total_s + 10:
        for u2, u3 in moves:
            s += [{"t_s": t, "u1": 0, "u2": u2, "u3": u3, "buttons": 0, "selector": 2},
                  {"t_s": t + 0.3, "u1": 0.4, "u2": u2, "u3": u3, "buttons": 0, "selector": 2},
                  {"t_s": t + 1.7, "u1": 0.4, "u2": u2, "u3": u3, "buttons": 0, "selector": 2},
                  {"t_s": t + 2.0, "u1": 0, "u2": u2, "u3": u3, "buttons": 0, "selector": 2}]
            t += 2.5
    return s


def count_recorded(parts: list[Path]) -> tuple[int, int, dict]:
    """(frames on /mavlink/rx/*, seq gaps per component summed, last /link/stats of the arm link)."""
    recorded = 0
    gaps = 0
    last_seq: dict = {}
    seen: dict = {}
    last_stats: dict = {}
    for p in parts:
        with open(p, "rb") as f:
            reader = make_reader(f)
            for _, channel, message in reader.iter_messages(log_time_order=False):
                if channel.topic.startswith(topics.MAVLINK_RX_PREFIX):
                    recorded += 1
                    h = parse_header(message.data)
                    key = h.source
                    seen[key] = seen.get(key, 0) + 1
                    # the first 100 frames per component are skipped: the stream restarts its sequence
                    # when the simulator's streaming gate opens, which looks like a gap and is not one
                    if key in last_seq and seen[key] > 100:
                        gaps += (h.seq - last_seq[key] - 1) % 256
                    last_seq[key] = h.seq
                elif channel.topic == topics.LINK_STATS:
                    d = json.loads(message.data)
                    if d["link"] == "arm":
                        last_stats = d
    return recorded, gaps, last_stats


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sim-hours", type=float, default=0.05, help="lockstep: simulated hours (default 0.05)")
    ap.add_argument("--realtime-minutes", type=float, help="run in real time for this long instead")
    ap.add_argument("--rate", type=float, default=250.0, help="joint-state rate, Hz")
    ap.add_argument("--rotate-seconds", type=float, default=60.0)
    ap.add_argument("--rotate-bytes", type=int, default=4 * 1024 * 1024)
    ap.add_argument("--sample-s", type=float, default=5.0, help="RSS / fd sampling period, s")
    ap.add_argument("--out", metavar="DIR", help="work folder (default: a temporary one, removed)")
    args = ap.parse_args(argv)

    realtime = args.realtime_minutes is not None
    device_s = args.realtime_minutes * 60 if realtime else args.sim_hours * 3600
    work = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="soak-"))
    work.mkdir(parents=True, exist_ok=True)
    logs = work / "logs"
    scen = work / "cycle.json"
    scen.write_text(json.dumps(cycle_scenario(device_s)))
    cfg = work / "soak.toml"
    cfg.write_text(CONFIG.format(rotate_s=args.rotate_seconds, rotate_b=args.rotate_bytes))
    link = work / "arm-tty"
    sim_cmd = ARMBRIDGE + ["sim", "--pty", "--link-path", str(link), "--scenario", str(scen),
                           "--rate", str(args.rate), "--seed", "1", "-v"]  # -v: the final stats line
    if not realtime:
        # the firmware watchdog relaxed as in tests/e2e.py: a loaded machine can hold the daemon off for
        # tens of ms, which lockstep turns into device time after --lockstep-timeout
        sim_cmd += ["--lockstep", "--lockstep-timeout", "0.05", "--param", "WD_TIMEOUT_MS=400",
                    "--at", f"{device_s:.3f}:STATUS_HZ=10"]
    else:
        sim_cmd += ["--param", "WD_TIMEOUT_MS=400"]
    sim_log = work / "sim.log"
    sim_err = open(sim_log, "w")
    sim = subprocess.Popen(sim_cmd, stdout=subprocess.PIPE, stderr=sim_err, text=True)
    line = sim.stdout.readline()
    if not line.startswith("device:"):
        print(f"simulator did not start: {line!r}", file=sys.stderr)
        return 2
    dcmd = ARMBRIDGE + ["run", "--link", str(link), "--config", str(cfg), "--out", str(logs)]
    if realtime:
        dcmd += ["--duration", str(device_s)]
    d_log = work / "daemon.log"
    d_err = open(d_log, "w")
    d = subprocess.Popen(dcmd, stdout=subprocess.PIPE, stderr=d_err, text=True)
    proc = psutil.Process(d.pid)
    samples = []  # (wall s, rss bytes, fds, parts)
    t0 = time.monotonic()
    stop_re = re.compile(r"\(scenario\): STATUS_HZ = 10 \(scheduled\)")
    stopped_by = "duration"
    try:
        next_sample = t0
        while d.poll() is None:
            now = time.monotonic()
            if now >= next_sample and any(logs.glob("*.mcap")):  # sample once the daemon is up
                next_sample += args.sample_s
                try:
                    samples.append((now - t0, proc.memory_info().rss, len(os.listdir(f"/proc/{d.pid}/fd")),
                                    len(list(logs.glob("*.mcap")))))
                except (psutil.Error, OSError):
                    pass
            if not realtime and stop_re.search(sim_log.read_text()[-4000:]):
                stopped_by = "scheduled marker"
                d.send_signal(signal.SIGINT)
                break
            time.sleep(0.5)
        rc = d.wait(120)
    finally:
        if d.poll() is None:
            d.kill()
        d_err.close()
        sim.send_signal(signal.SIGTERM)
        try:
            sim.wait(15)
        except subprocess.TimeoutExpired:
            sim.kill()
        sim_err.close()
    wall = time.monotonic() - t0
    sim_text = sim_log.read_text()
    m = re.search(r"stopped at t=([\d.]+) s; stats (\{.*?\}); faults injected (\{.*\})", sim_text)
    sim_t = float(m.group(1)) if m else float("nan")
    stats = ast.literal_eval(m.group(2)) if m else {}
    parts = sorted(p for p in logs.glob("*.mcap"))
    recorded, gaps, last = count_recorded(parts)
    dlog = d_log.read_text()
    drops_logged = len(re.findall(r"recorder dropped", dlog))
    faults = re.findall(r"-> FAULT \(fault\): (.*)", dlog)
    sent = stats.get("tx_frames", 0)

    def row(name, xs, fmt):
        return f"{name:<22} {fmt(xs[0]):>12} {fmt(xs[-1]):>12} {fmt(max(xs)):>12}"

    print(f"soak: {'real time' if realtime else 'lockstep'}, {sim_t:.0f} s device time "
          f"({sim_t / 3600:.3f} h) in {wall:.0f} s wall, stopped by {stopped_by}, daemon exit {rc}")
    if samples:
        print(f"{'':<22} {'first':>12} {'last':>12} {'max':>12}")
        print(row("daemon RSS (MiB)", [s[1] / 2**20 for s in samples], lambda x: f"{x:.1f}"))
        print(row("daemon open fds", [s[2] for s in samples], lambda x: f"{x:d}"))
        rss = [s[1] / 2**20 for s in samples]
        q = [rss[int(i * (len(rss) - 1) / 4)] for i in range(5)]
        print(f"{'RSS at 0/25/50/75/100 %':<22} " + " ".join(f"{x:.1f}" for x in q) + " MiB")
        print(f"{'samples':<22} {len(samples):>12}")
        (work / "samples.csv").write_text("wall_s,rss_bytes,fds,parts\n" + "".join(
            f"{a:.1f},{b},{c},{e}\n" for a, b, c, e in samples))
    print(f"{'files (parts)':<22} {len(parts):>12}   (rotated {max(len(parts) - 1, 0)} times)")
    print(f"{'frames sent (sim)':<22} {sent:>12}")
    print(f"{'frames recorded rx':<22} {recorded:>12}")
    print(f"{'sent - recorded':<22} {sent - recorded:>12}   (includes pre-open heartbeats and post-exit frames)")
    print(f"{'seq gaps in session':<22} {gaps:>12}")
    print(f"{'link crc_errors':<22} {last.get('crc_errors', 'n/a'):>12}")
    print(f"{'dropped_by_recorder':<22} {last.get('dropped_by_recorder', 'n/a'):>12}   "
          f"(recorder-drop log lines: {drops_logged})")
    print(f"{'tx_overflow (sim)':<22} {stats.get('tx_overflow_frames', 0):>12}")
    print(f"{'FAULT transitions':<22} {len(faults):>12}   {'; '.join(faults)[:80]}")
    if not args.out:
        import shutil
        shutil.rmtree(work, ignore_errors=True)
    return 0 if rc == 0 and gaps == 0 and not last.get("dropped_by_recorder") else 1


if __name__ == "__main__":
    sys.exit(main())
