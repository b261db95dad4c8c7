"""The `armbridge` command: a thin dispatcher to one module per subcommand.

Each subcommand lives in the module named for what it does and exposes `cli(argv, prog) -> int`, which
builds its own argparse parser. The top level imports a module only when its subcommand runs, so
`armbridge --help` stays fast and one broken subsystem cannot take the others down.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from armbridge import __version__

#: name -> (module, one-line help). Order is the order shown by --help.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("armbridge.demo", "run the simulator and the daemon with a scripted patient, record to logs/"),
    "run": ("armbridge.daemon.cli", "the daemon: links -> synergy level -> set-points, with recording"),
    "sim": ("armbridge.firmware_sim.cli", "the loopback firmware simulator (motor controller + transducer board)"),
    "arm": ("armbridge.daemon.operator", "ask a running daemon to arm (COMMAND_LONG on its operator link)"),
    "disarm": ("armbridge.daemon.operator", "ask a running daemon to disarm"),
    "console": ("armbridge.console.server", "the operator's console: a local web page for a running daemon"),
    "calibrate": ("armbridge.calibrate", "guide a neutral hold and excursions, write the calibration"),
    "replay": ("armbridge.offline.replay", "re-run the synergy level over a recording and compare"),
    "analyze": ("armbridge.offline.analysis", "per-session figures, plots and a report"),
    "evaluate": ("armbridge.evaluate.cli", "a simulated patient doing standard tasks under each control scheme"),
    "view": ("armbridge.offline.view", "a Rerun recording of a session (3D arm, trails, time series)"),
    "export": ("armbridge.offline.export", "one Parquet table per topic"),
    "recover": ("armbridge.recorder.recover", "restore a valid, indexed MCAP from a truncated recording"),
    "keygen": ("armbridge.drivers.signing", "create a MAVLink 2 signing key file (mode 0600)"),
    "dialect": ("armbridge.drivers.dialect", "install the armlink dialect for pymavlink's tools and MAVProxy"),
    "selftest": ("armbridge.drivers.selftest", "loopback self-test of the link layer over a PTY pair"),
}


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="armbridge",
        description="Host software for the armbridge assistive-arm rig.",
        epilog="Run 'armbridge COMMAND --help' for a command's options.",
    )
    ap.add_argument("--version", action="version", version=f"armbridge {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_module, help_text) in SUBCOMMANDS.items():
        # add_help=False: the subcommand's own parser answers --help.
        sub.add_parser(name, help=help_text, add_help=False)
    return ap


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = _parser()
    if not argv or argv[0].startswith("-"):
        ap.parse_args(argv)  # handles --help / --version, errors on unknown options
        ap.print_help()
        return 2
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        ap.parse_args([name])  # argparse prints "invalid choice" and exits 2
        return 2
    module_name = SUBCOMMANDS[name][0]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        if err.name == module_name:
            print(f"armbridge {name}: not available in this version", file=sys.stderr)
            return 2
        raise
    try:
        return int(module.cli(rest, prog=f"armbridge {name}") or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
