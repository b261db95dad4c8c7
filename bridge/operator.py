"""Operator commands to a running daemon: `armbridge arm` and `armbridge disarm`.

    armbridge arm    [--to udp://127.0.0.1:14560] [--timeout S]
    armbridge disarm [--to udp://127.0.0.1:14560]

Sends COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM to the daemon (sysid 1, compid 191) on its operator
link (`armbridge run --operator udp://127.0.0.1:14560?listen=1`), waits for the COMMAND_ACK and prints
the daemon's STATUSTEXT replies (the outcome of the arming checks). Any ground station can do the same.
"""

from __future__ import annotations

import argparse
import sys
import time

from drivers import armlink

DEFAULT_URL = "udp://127.0.0.1:14560"
DAEMON = (1, 191)
RESULTS = {v: k for k, v in vars(armlink).items() if k.startswith("MAV_RESULT_") and isinstance(v, int)}


def send_arm_command(url: str, arm: bool, timeout_s: float = 2.0) -> tuple[int | None, list[str]]:
    """Send an arm (or disarm) request; return the ACK result (None on timeout) and status texts."""
    from drivers.link import open_link

    texts: list[str] = []
    with open_link(url, source_system=255, source_component=190, heartbeat=False, name="operator") as link:
        # param3 = 1: "from the armbridge CLI", so [daemon] sources can allow ground stations but not a shell
        cmd = armlink.MAVLink_command_long_message(DAEMON[0], DAEMON[1], armlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                                   0, 1.0 if arm else 0.0, 0, 1.0, 0, 0, 0, 0)
        link.send(cmd)
        result = None
        deadline = time.monotonic() + timeout_s
        settle = None
        while time.monotonic() < (settle or deadline):
            rx = link.recv(timeout=0.05)
            if rx is None:
                continue
            m = rx.msg
            if m.get_type() == "COMMAND_ACK" and m.command == armlink.MAV_CMD_COMPONENT_ARM_DISARM:
                result = m.result
                settle = time.monotonic() + 0.5  # collect the daemon's verdict texts
            elif m.get_type() == "STATUSTEXT":
                texts.append(m.text)
        return result, texts


def cli(argv: list[str], prog: str = "armbridge arm") -> int:
    arm = not prog.endswith("disarm")
    ap = argparse.ArgumentParser(prog=prog, description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--to", default=DEFAULT_URL, metavar="URL", help=f"daemon's operator link (default {DEFAULT_URL})")
    ap.add_argument("--timeout", type=float, default=2.0, metavar="S", help="wait this long for the ACK")
    args = ap.parse_args(argv)
    try:
        result, texts = send_arm_command(args.to, arm, args.timeout)
    except Exception as err:
        print(f"{prog}: {err}", file=sys.stderr)
        return 2
    for t in texts:
        print(f"daemon: {t}")
    if result is None:
        print(f"{prog}: no COMMAND_ACK from the daemon at {args.to} within {args.timeout:g} s", file=sys.stderr)
        return 1
    print(f"{prog}: {RESULTS.get(result, result)}")
    return 0 if result == armlink.MAV_RESULT_ACCEPTED else 1
