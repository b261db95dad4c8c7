"""Cost of the simulator's signature check (armbridge.firmware_sim.signing.SignatureVerifier) per incoming frame.

Prints checks per CPU-second (median of --reps) for genuine ARM_SETPOINT frames (accepted: hash +
timestamp) and for forged ones (bad signature: hash only), against 1 kHz of set-points."""

from __future__ import annotations

import argparse
import statistics
import time

from armbridge.drivers import armlink as al
from armbridge.firmware_sim.signing import SignatureVerifier, configure_outgoing

KEY = bytes(range(32))


def frames(n: int, key: bytes) -> list[bytes]:
    mav = al.MAVLink(None, 1, 191)
    configure_outgoing(mav, key)
    msg = al.MAVLink_arm_setpoint_message(0, 0, [0.5, 0.1, 0, 0, 0, 0], 0, 0, 1, 1)
    out = []
    for i in range(n):
        msg.seq = i
        out.append(msg.pack(mav))
    return out


def rate(fr: list[bytes]) -> float:
    v = SignatureVerifier(KEY)
    t0 = time.process_time()
    for f in fr:
        v.check(f)
    return len(fr) / (time.process_time() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=50000)
    ap.add_argument("--reps", type=int, default=5)
    a = ap.parse_args()
    good, bad = frames(a.n, KEY), frames(a.n, bytes(reversed(KEY)))
    g = statistics.median(rate(good) for _ in range(a.reps))
    b = statistics.median(rate(bad) for _ in range(a.reps))
    print(f"SignatureVerifier.check, genuine ARM_SETPOINT: median {g:,.0f} checks/CPU-s "
          f"({1e6 / g:.2f} us each; {100 * 1000 / g:.2f} % of a core at 1 kHz)")
    print(f"SignatureVerifier.check, forged (bad signature): median {b:,.0f} checks/CPU-s ({1e6 / b:.2f} us each)")


if __name__ == "__main__":
    main()
