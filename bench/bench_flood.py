"""The control loop under a flood on the operator link, judged from the wire (issue 11 item 10).

    .venv/bin/python bench/bench_flood.py [--seconds 3] [--reps 3]

A scripted rig (tests/fake_rig.py: pymavlink on the far end of a real PTY, 500 Hz joint states) and the
daemon in-process, ACTIVE and moving; then a UDP flood of COMMAND_LONG at the operator link from another
process. Printed per phase (quiet, flood), as medians over the repetitions: set-points per delivered
state, the longest gap between set-points on the wire, and the time from stop() to the daemon's final
disable on the wire. Figures, not a test: tests/test_daemon_safety.py holds the pass/fail version.
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from armbridge.drivers import armlink as al  # noqa: E402
from tests.fake_rig import FakeRig  # noqa: E402
from tests.test_daemon_safety import ARM_AT, MOVE_AT, Session, _move_after, _press, _wait  # noqa: E402

FLOOD = r"""
import socket, sys, time
port, seconds, frame = int(sys.argv[1]), float(sys.argv[2]), bytes.fromhex(sys.argv[3])
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
end = time.monotonic() + seconds
n = 0
while time.monotonic() < end:
    try:
        s.sendto(frame, ("127.0.0.1", port)); n += 1
    except OSError:
        pass
print(n)
"""


def _window(rig, t0, t1):
    sp = [s[0] for s in rig.setpoints if t0 <= s[0] <= t1]
    gaps = [b - a for a, b in zip(sp, sp[1:])]
    return len(sp) / ((t1 - t0) / rig.period_s), max(gaps) if gaps else float("nan")


def one(seconds: float) -> dict:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mav = al.MAVLink(None, 255, 190)
    frame = al.MAVLink_command_long_message(1, 191, al.MAV_CMD_DO_SET_MODE, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav)
    with tempfile.TemporaryDirectory() as tmp, FakeRig() as rig:
        rig.buttons = _press(ARM_AT, al.ARM_BUTTONS_ARM)
        rig.signals = _move_after(MOVE_AT)
        sess = Session(rig, Path(tmp), operator_url=f"udp://127.0.0.1:{port}?listen=1")
        with sess:
            _wait(lambda: rig.now() > MOVE_AT + 0.3, 20)
            q0 = rig.now()
            time.sleep(seconds)
            q1 = rig.now()
            flood = subprocess.Popen([sys.executable, "-c", FLOOD, str(port), str(seconds + 1.0), frame.hex()],
                                     stdout=subprocess.PIPE, text=True)
            time.sleep(0.3)
            f0 = rig.now()
            time.sleep(seconds)
            f1 = rig.now()
            sess.daemon.stop()
            _wait(lambda: rig.disables(f1) > 0, 5)
            stop_ms = (min([t for t, c, p in rig.commands if t >= f1 and c == al.MAV_CMD_COMPONENT_ARM_DISARM
                            and p < 0.5] or [float("nan")]) - f1) * 1e3
            sess.stop()
            sent = int(flood.communicate()[0] or 0)
        quiet = _window(rig, q0, q1)
        flooded = _window(rig, f0, f1)
        return {"quiet_share": quiet[0], "quiet_gap_ms": quiet[1] * 1e3, "flood_share": flooded[0],
                "flood_gap_ms": flooded[1] * 1e3, "stop_ms": stop_ms, "flood_frames_per_s": sent / (seconds + 1.0),
                "rate_limited": getattr(sess.summary, "rate_limited", float("nan"))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    runs = [one(args.seconds) for _ in range(args.reps)]
    print(f"load average {os.getloadavg()[0]:.2f}; {args.reps} runs of {args.seconds:g} s per phase; medians")
    for k in runs[0]:
        print(f"  {k:<20} {statistics.median(r[k] for r in runs):10.2f}   runs: "
              + " / ".join(f"{r[k]:.2f}" for r in runs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
