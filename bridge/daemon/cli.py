"""The bridge daemon: read -> update -> write, one tick per joint-state frame, with the safety state.

    armbridge run --link URL [--link URL] [--config rig.toml] [--operator URL] [--out DIR]

Each ARM_JOINT_STATE frame triggers one synergy step and one ARM_SETPOINT that carries the sequence
number and device time of the state it answers. The set-point is zero unless the safety supervisor is
ACTIVE. Every frame in and out goes to the recorder (raw bytes, host times in ns, the link's read id)
from one place: the recorder is each link's tap (armbridge.drivers.link.Link.add_tap), registered once per link,
so the link's own HEARTBEATs are recorded like every other frame; plus the typed topics of
logs/README.md. The control loop never waits on disk: the recorder runs in its own process
(armbridge.recorder.process); the loop only appends encoded records to a buffer that it hands to a
non-blocking pipe once per loop turn.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys

from armbridge.config import Config, ConfigError, load_config, validate_for_run
from armbridge.daemon.loop import Daemon

log = logging.getLogger("armbridge.daemon")


def setup_logging(level: str) -> None:
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO), stream=sys.stderr,
                        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s")
    for h in logging.getLogger().handlers:
        h.addFilter(ForeignLogLimit())


class ForeignLogLimit(logging.Filter):
    """At most one line per `period_s` from each third-party logger and level (the Foxglove SDK logs every
    failed WebSocket handshake: ~1000 ERROR lines/s from anyone who connects and hangs up, which would
    bury the daemon's own FAULT lines and run into journald's rate limit). The next line let through says
    how many were held back. armbridge's own loggers rate-limit where they need to and pass untouched."""

    def __init__(self, period_s: float = 5.0, prefixes: tuple[str, ...] = ("foxglove",)) -> None:
        from armbridge.drivers.link import RateLimitedLog

        super().__init__()
        self.period_s, self.prefixes = period_s, prefixes
        self._gate = RateLimitedLog(log, period_s)

    def filter(self, record: logging.LogRecord) -> bool:
        if not record.name.startswith(self.prefixes):
            return True
        held = self._gate.admit((record.name, record.levelno), record.created)
        if held is None:
            return False
        if held:
            record.msg = f"{record.getMessage()} ({held} similar line(s) held back in {self.period_s:g} s)"
            record.args = None
        return True


def build_parser(prog: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--link", action="append", default=[], metavar="URL",
                    help="link URL (first: motor controller; second: transducer board if separate); "
                         "overrides [links] in the config")
    ap.add_argument("--config", metavar="FILE", help="TOML config (default: built-in simulator defaults)")
    ap.add_argument("--operator", metavar="URL", help="operator command link, e.g. udp://127.0.0.1:14560?listen=1")
    ap.add_argument("--out", metavar="DIR", help="recording folder (default: [recording] dir, logs/)")
    ap.add_argument("--no-record", action="store_true", help="do not record")
    ap.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    ap.add_argument("--rerun", metavar="ADDR", help="stream a decimated live view to a Rerun viewer")
    ap.add_argument("--foxglove", nargs="?", const="127.0.0.1:8765", metavar="HOST:PORT",
                    help="serve the session live to Foxglove over its WebSocket protocol, view only "
                         "(default address 127.0.0.1:8765)")
    ap.add_argument("--foxglove-rate", type=float, default=30.0, metavar="HZ",
                    help="per-tick topics served to Foxglove at most this often (default 30)")
    ap.add_argument("--check-config", action="store_true", help="validate the config and exit")
    ap.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    return ap


def _out_dir(config: Config, args) -> str | None:
    """The recording folder `run` will use, or None when it records nothing."""
    if args.no_record or not config.recording.enabled:
        return None
    return args.out or config.recording.dir


def install_signal_handlers(daemon: Daemon) -> None:
    def _stop(signum, frame):
        log.info("signal %s: stopping", signal.Signals(signum).name)
        daemon.stop()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    if hasattr(signal, "SIGHUP"):
        signal.signal(signal.SIGHUP, lambda s, f: daemon.rotate())


def cli(argv: list[str], prog: str = "armbridge run") -> int:
    args = build_parser(prog).parse_args(argv)
    setup_logging(args.log_level)
    try:
        config = load_config(args.config)
    except ConfigError as err:
        print(f"{prog}: {err}", file=sys.stderr)
        return 2
    urls = args.link or [u for u in (config.links.arm, config.links.transducer) if u]
    operator_url = args.operator or config.links.operator
    if args.check_config:
        # the very checks Daemon() makes before it opens anything (armbridge.config.validate_for_run)
        try:
            plan = validate_for_run(config, urls, operator_url, out_dir=_out_dir(config, args))
        except ConfigError as err:
            print(f"{prog}: {err}", file=sys.stderr)
            return 2
        for w in plan.warnings:
            print(f"{config.source}: warning: {w}")
        print(f"{config.source}: OK")
        return 0
    try:
        daemon = Daemon(config, urls, operator_url=operator_url,
                        record=False if args.no_record else None, out_dir=args.out, rerun=args.rerun,
                        foxglove=args.foxglove, foxglove_rate_hz=args.foxglove_rate)
    except Exception as err:  # bad URL, unreadable key file, ...: a clear error, no traceback
        print(f"{prog}: {err}", file=sys.stderr)
        return 2
    install_signal_handlers(daemon)
    from armbridge.recorder import RecorderError
    try:
        summary = daemon.run(duration_s=args.duration)
    except RecorderError as err:  # the folder went bad between the check and the start: links are closed
        print(f"{prog}: recording could not start: {err}", file=sys.stderr)
        return 2
    for path in summary.recording:
        print(f"recording: {path}")
    if summary.recording:
        print(f"recorder: {summary.recorder_dropped} dropped, queue high water {summary.recorder_high_water}")
    print(f"ticks: {summary.ticks}, late {summary.late_ticks}, coalesced {summary.coalesced_states} "
          f"(stale joint states skipped: a newer one had arrived in the same read)")
    print(f"commands refused: {summary.commands_refused}, unsigned frames ignored: {summary.unsigned_ignored}")
    return 0
