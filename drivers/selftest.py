"""`armbridge selftest`: the link layer end to end over a real PTY pair, without hardware.

One link opens the PTY slave by path (as the daemon opens the simulator's device), another sits on the
master (as the firmware would); each armlink message goes across in both directions, HEARTBEATs make
both sides `is_up()`, and the counters of both links are printed. Exit status 0 when every message
arrived with exactly its fields and no counter shows an error.
"""

from __future__ import annotations

import argparse
import os
import time
import tty

from armbridge.drivers import armlink
from armbridge.drivers.link import Link, open_link
from armbridge.drivers.names import HOST, MOTOR_CONTROLLER
from armbridge.drivers.signing import SigningConfig, KEY_LEN


def sample_messages() -> list[armlink.MAVLink_message]:
    return [
        armlink.MAVLink_arm_joint_state_message(1_000_000, 999_000, [1, -2, 3, -4, 5, -6],
                                                [0.5, -0.5, 1.5, -1.5, 2.5, 0.0], 10, 9, [1] * 6),
        armlink.MAVLink_arm_setpoint_message(2_000_000, 1_000_000, [0.25, -0.25, 0.5, -0.5, 0.75, 0.0],
                                             11, 10, *MOTOR_CONTROLLER),
        armlink.MAVLink_arm_transducer_message(3_000_000, [32768, 49152, 16384, 0], 12, 1, 1),
        armlink.MAVLink_arm_controller_status_message(4_000_000, 0, 0, 0, 1, [1] * 6),
    ]


def _fields(m) -> dict:
    d = m.to_dict()
    d.pop("mavpackettype", None)
    return d


def _expect(link: Link, want: armlink.MAVLink_message, timeout: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        rx = link.recv(timeout=left)
        if rx is not None and rx.msg.get_type() == want.get_type():
            return _fields(rx.msg) == _fields(want) and rx.raw == bytes(rx.msg.get_msgbuf())
    return False


def _print_stats(name: str, link: Link) -> None:
    s = link.stats
    print(f"{name}: bytes in/out {s.bytes_in}/{s.bytes_out}, frames in/out {s.frames_in}/{s.frames_out}, "
          f"crc_errors {s.crc_errors}, bytes_discarded {s.bytes_discarded}, seq_gaps {s.seq_gaps}, "
          f"signature_rejects {s.signature_rejects}, unsigned_rejected {s.unsigned_rejected}, "
          f"tx_dropped {s.tx_dropped}, link_down {s.link_down_events}, reconnects {s.reconnects}, "
          f"up {link.is_up()}")


def run(signed: bool = False) -> int:
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    os.close(slave)
    signing = SigningConfig(os.urandom(KEY_LEN)) if signed else None
    host = open_link(path, source_system=HOST.sysid, source_component=HOST.compid, signing=signing,
                     name="host")
    firmware = open_link(f"fd://{master}", source_system=MOTOR_CONTROLLER.sysid,
                         source_component=MOTOR_CONTROLLER.compid, signing=signing,
                         name="firmware")
    ok = True
    with host, firmware:
        print(f"PTY slave {path}; signing {'on' if signed else 'off'}; "
              f"low latency {host.low_latency} ({host.low_latency_reason})")
        for msg in sample_messages():
            for src, dst, label in ((firmware, host, "firmware -> host"), (host, firmware, "host -> firmware")):
                src.send(msg)
                good = _expect(dst, msg)
                ok &= good
                print(f"  {msg.get_type():<22} {label:<17} {'ok' if good else 'FAILED'}")
        deadline = time.monotonic() + 3.0
        while not (host.is_up() and firmware.is_up()) and time.monotonic() < deadline:
            host.recv(timeout=0.02)
            firmware.recv(timeout=0.02)
        up = host.is_up() and firmware.is_up()
        print(f"  heartbeats: host sees firmware {host.is_up()}, firmware sees host {firmware.is_up()}")
        ok &= up
        _print_stats("host", host)
        _print_stats("firmware", firmware)
        for link in (host, firmware):
            s = link.stats
            ok &= not (s.crc_errors or s.bytes_discarded or s.signature_rejects or s.unsigned_rejected
                       or s.link_down_events or s.tx_dropped or s.seq_gaps)
    print("selftest", "passed" if ok else "FAILED")
    return 0 if ok else 1


def cli(argv: list[str], prog: str) -> int:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--signed", action="store_true", help="run with MAVLink 2 signing (a random key)")
    args = ap.parse_args(argv)
    return run(signed=args.signed)


if __name__ == "__main__":
    import sys
    raise SystemExit(cli(sys.argv[1:], "selftest"))
