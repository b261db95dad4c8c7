"""`armbridge calibrate`: a guided neutral hold and one excursion per mapped channel -> the transducer
calibration under [synergy.mapping.chN] of the daemon's TOML.

    armbridge calibrate --link URL [--config rig.toml] [--write | --out NEW.toml]
                        [--quiet-s 3] [--excursion-s 4] [--wait-s 5] [--yes]

Phases: the operator holds still at neutral for --quiet-s (all channels recorded), then moves the
source of u1, u2, u3 (their raw channels from [synergy.mapping]) through its full range, one channel at
a time, for --excursion-s each. On a TTY each phase waits for Enter; with --yes or without a TTY the
phases run back to back on a timer (that is how it runs against `armbridge sim --scenario calibration`).
The numbers come from the synergy level's own routine (`armbridge.synergy.calibrate_channel`); this module
adds the checks an operator needs (no samples, channel not moving, railed, neutral outside the
excursion), the table and the TOML edit (tomlkit: comments and layout kept). docs/calibration.md.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import stat
import sys
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from armbridge.drivers.names import HOST, TRANSDUCER_BOARD

log = logging.getLogger("armbridge.calibrate")

#: fraction of excursion samples at/beyond the valid range (a rail) above which a channel is rejected
RAIL_FRACTION = 0.01
#: keys written per channel; the others (gain, cutoff, saturation, valid range) are kept as configured
WRITTEN_KEYS = ("neutral", "deadband", "full_scale")
#: default phase lengths, s: the neutral hold and each channel's excursion (`armbridge sim --scenario
#: calibration` plays its sweeps to fit these)
QUIET_S, EXCURSION_S = 3.0, 4.0


class CalibrationError(ValueError):
    """A channel's recorded samples cannot give a usable calibration; the message says why."""


@dataclass(frozen=True)
class ChannelResult:
    """One channel's outcome: `calibration` (a ChannelCalibration) or `error` (the reason), plus the
    figures shown in the table (counts)."""

    channel: int
    role: str                 # "u1", "u2", "u3" (several when one raw channel feeds more than one)
    n_quiet: int
    n_excursion: int
    noise_sigma: float
    calibration: object = None
    error: str = ""


def calibrate_checked(channel: int, quiet, excursion, base) -> object:
    """The calibration of one raw channel, or CalibrationError with an operator-readable reason.

    quiet, excursion: raw counts (1-D); base: the configured ChannelCalibration (gain, cutoff, valid
    range are kept). Checks, in order: enough samples; not railed (more than RAIL_FRACTION of the samples
    outside [valid_min, valid_max]: a broken wire or a gain too high); moving (calibrate_channel's own
    check, excursion > 1.5 deadband); the neutral inside the excursion's span (otherwise the hold was
    not at rest or the channel drifted between phases).
    """
    from armbridge.synergy import calibrate_channel

    quiet = np.asarray(quiet, dtype=float).ravel()
    exc = np.asarray(excursion, dtype=float).ravel()
    quiet, exc = quiet[np.isfinite(quiet)], exc[np.isfinite(exc)]
    name = f"channel {channel}"
    if quiet.size == 0 and exc.size == 0:
        raise CalibrationError(f"{name}: no samples")
    if quiet.size < 10:
        raise CalibrationError(f"{name}: only {quiet.size} samples in the neutral hold (need >= 10)")
    if exc.size < 10:
        raise CalibrationError(f"{name}: only {exc.size} samples in the excursion (need >= 10)")
    for what, x in (("neutral hold", quiet), ("excursion", exc)):
        railed = float(np.mean((x <= base.valid_min) | (x >= base.valid_max)))
        if railed > RAIL_FRACTION:
            raise CalibrationError(
                f"{name}: saturated at the rails in the {what} ({100 * railed:.1f}% of samples outside "
                f"[{base.valid_min:g}, {base.valid_max:g}] counts): check the wiring or reduce the "
                "transducer's gain")
    try:
        cal = calibrate_channel(quiet, exc, base=base)
    except ValueError as err:
        raise CalibrationError(f"{name}: not moving: {err}") from err
    lo, hi = float(exc.min()), float(exc.max())
    if not lo - cal.deadband <= cal.neutral <= hi + cal.deadband:
        raise CalibrationError(
            f"{name}: neutral {cal.neutral:.0f} counts lies outside the excursion [{lo:.0f}, {hi:.0f}]: "
            "the hold was not at rest, or the channel drifted; repeat the calibration")
    return cal


def mapped_channels(mapping) -> dict[int, str]:
    """raw channel -> the role(s) it feeds ("u1", or "u1+u2" when shared), in u order."""
    out: dict[int, str] = {}
    for role in ("u1", "u2", "u3"):
        ch = int(getattr(mapping, f"channel_{role}"))
        out[ch] = f"{out[ch]}+{role}" if ch in out else role
    return out


def format_table(results: list[ChannelResult]) -> str:
    rows = [f"{'ch':>2}  {'role':<8} {'neutral':>9} {'deadband':>9} {'full_scale':>10} {'sigma':>7}  result"]
    for r in results:
        c = r.calibration
        if c is not None:
            rows.append(f"{r.channel:>2}  {r.role:<8} {c.neutral:9.1f} {c.deadband:9.1f} {c.full_scale:10.1f} "
                        f"{r.noise_sigma:7.2f}  ok")
        else:
            rows.append(f"{r.channel:>2}  {r.role:<8} {'-':>9} {'-':>9} {'-':>10} {r.noise_sigma:7.2f}  "
                        f"REJECTED: {r.error}")
    return "\n".join(rows)


def updated_config_text(text: str, calibrations: dict[int, object], stamp: str = "") -> str:
    """`text` (a TOML document) with neutral, deadband, full_scale set under [synergy.mapping.chN] for
    each channel; everything else (comments, order, other keys) as it was. Tables are created if absent."""
    import tomlkit

    doc = tomlkit.parse(text)
    syn = doc.get("synergy")
    if syn is None:
        syn = tomlkit.table(is_super_table=True)
        doc["synergy"] = syn
    mapping = syn.get("mapping")
    if mapping is None:
        mapping = tomlkit.table()
        syn["mapping"] = mapping
    for ch in sorted(calibrations):
        cal = calibrations[ch]
        key = f"ch{ch}"
        table = mapping.get(key)
        if table is None:
            table = tomlkit.table()
            if stamp:
                table.comment(stamp)
        new = key not in mapping
        for k in WRITTEN_KEYS:
            value = round(float(getattr(cal, k)), 1)
            if k in table:  # keep the key's own trailing comment
                old = table[k]
                item = tomlkit.item(value)
                item.trivia.comment_ws, item.trivia.comment = old.trivia.comment_ws, old.trivia.comment
                table[k] = item
            else:
                table[k] = value
        if new:
            table.add(tomlkit.nl())
            mapping[key] = table
    return tomlkit.dumps(doc)


class _Collector:
    """ARM_TRANSDUCER samples from the transducer board, read off a link."""

    def __init__(self, link, source=TRANSDUCER_BOARD):
        from armbridge.drivers import armlink
        self.link = link
        self.source = source
        self.msg_id = armlink.MAVLINK_MSG_ID_ARM_TRANSDUCER
        self.rejected = 0

    def _sample(self, rx):
        m = rx.msg
        if m.get_msgId() != self.msg_id:
            return None
        h = m.get_header()
        if (h.srcSystem, h.srcComponent) != self.source:
            return None
        ch = list(m.channels)
        if len(ch) != 4:
            self.rejected += 1
            return None
        return ch

    def wait_first(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            rx = self.link.recv(timeout=min(left, 0.1))
            if rx is not None and self._sample(rx) is not None:
                return True
        return False

    def drain(self) -> None:
        """Drop what queued up while the operator was reading the prompt."""
        while self.link.recv(timeout=0) is not None:
            pass

    def collect(self, duration_s: float) -> np.ndarray:
        out = []
        deadline = time.monotonic() + duration_s
        while (left := deadline - time.monotonic()) > 0:
            rx = self.link.recv(timeout=min(left, 0.05))
            if rx is not None and (s := self._sample(rx)) is not None:
                out.append(s)
        return np.asarray(out, dtype=float).reshape(-1, 4)


def _parser(prog: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog, description=(
        "Guide a neutral hold and one excursion per mapped transducer channel; compute neutral, deadband "
        "and full scale; write them under [synergy.mapping.chN]."))
    ap.add_argument("--link", required=True, metavar="URL", help=f"link to the transducer board {TRANSDUCER_BOARD}")
    ap.add_argument("--config", metavar="FILE", help="the daemon's TOML (mapping and base values); "
                    "default: the built-in defaults")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--write", action="store_true", help="edit --config in place (the old file kept as FILE.bak)")
    g.add_argument("--out", metavar="FILE", help="write the updated config to FILE")
    ap.add_argument("--quiet-s", type=float, default=QUIET_S, metavar="S", help=f"neutral hold (default {QUIET_S:g} s)")
    ap.add_argument("--excursion-s", type=float, default=EXCURSION_S, metavar="S",
                    help=f"excursion per channel (default {EXCURSION_S:g} s)")
    ap.add_argument("--wait-s", type=float, default=5.0, metavar="S",
                    help="give up if no transducer sample arrives within this (default 5 s)")
    ap.add_argument("--yes", action="store_true", help="do not wait for Enter: run the phases on a timer")
    ap.add_argument("--log-level", default="warning")
    return ap


def cli(argv: list[str], prog: str = "armbridge calibrate") -> int:
    args = _parser(prog).parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s: %(message)s")
    from armbridge.config import ConfigError, load_config
    from armbridge.drivers.link import LinkError, open_link

    if args.write and not args.config:
        print(f"{prog}: --write needs --config FILE", file=sys.stderr)
        return 2
    for name in ("quiet_s", "excursion_s", "wait_s"):
        v = getattr(args, name)
        if not 0.1 <= v <= 600:
            print(f"{prog}: --{name.replace('_', '-')} must be within 0.1 .. 600 s, got {v}", file=sys.stderr)
            return 2
    try:
        cfg = load_config(args.config)
    except ConfigError as err:
        print(f"{prog}: {err}", file=sys.stderr)
        return 2
    mapping = cfg.synergy.mapping
    roles = mapped_channels(mapping)
    interactive = sys.stdin.isatty() and not args.yes

    def phase(prompt: str) -> None:
        if interactive:
            input(f"{prompt}. Press Enter to start ")
            collector.drain()
        else:
            print(prompt, flush=True)

    try:
        link = open_link(args.link, source_system=HOST[0], source_component=HOST[1], name="calibrate")
        link.open()
    except (LinkError, OSError) as err:
        print(f"{prog}: cannot open {args.link}: {err}", file=sys.stderr)
        return 1
    try:
        collector = _Collector(link)
        print(f"waiting for transducer samples from {TRANSDUCER_BOARD} on {args.link} ...", flush=True)
        if not collector.wait_first(args.wait_s):
            print(f"{prog}: no samples: no ARM_TRANSDUCER from {TRANSDUCER_BOARD} within {args.wait_s:g} s "
                  "(is the board powered and the link right?)", file=sys.stderr)
            return 1
        phase(f"Hold still: neutral for {args.quiet_s:g} s")
        quiet = collector.collect(args.quiet_s)
        excursions = {}
        for ch, role in roles.items():
            phase(f"Move the {role} source (channel {ch}) through its full range ({args.excursion_s:g} s)")
            excursions[ch] = collector.collect(args.excursion_s)
    except (EOFError, KeyboardInterrupt):
        print(f"{prog}: interrupted, nothing written", file=sys.stderr)
        return 130
    finally:
        link.close()

    results = channel_results(mapping, quiet, excursions)
    print(format_table(results), flush=True)
    bad = [r for r in results if r.calibration is None]
    if bad:
        for r in bad:
            print(f"{prog}: rejected: {r.error}", file=sys.stderr)
        print(f"{prog}: calibration rejected, nothing written", file=sys.stderr)
        return 1
    if not (args.write or args.out):
        print("(not written: give --write or --out FILE)")
        return 0

    src = Path(args.config) if args.config else None
    text = src.read_text(encoding="utf-8") if src else ""
    dest = src if args.write else Path(args.out)
    try:
        new_text = checked_config_text(text, results, str(dest), "armbridge calibrate")
    except CalibrationError as err:
        print(f"{prog}: {err}", file=sys.stderr)
        return 1
    try:
        write_config(dest, new_text, backup=args.write)
    except OSError as err:
        print(f"{prog}: cannot write {dest}: {err}", file=sys.stderr)
        return 1
    print(f"wrote {dest}" + (f" (previous version: {src.name}.bak)" if args.write else ""))
    return 0


def channel_results(mapping, quiet, excursions: dict) -> list[ChannelResult]:
    """Each mapped raw channel's calibration or rejection, in u order. Pure.

    mapping: the configured SignalMapping; quiet: the neutral hold, counts (N x 4); excursions: raw channel
    -> that channel's excursion, counts (M x 4, only its own column is used)."""
    results = []
    for ch, role in mapped_channels(mapping).items():
        q = np.asarray(quiet, dtype=float).reshape(-1, 4)[:, ch]
        e = np.asarray(excursions.get(ch, ()), dtype=float).reshape(-1, 4)[:, ch]
        sigma = float(np.std(q)) if q.size else float("nan")
        try:
            cal = calibrate_checked(ch, q, e, mapping.channels()[ch])
            results.append(ChannelResult(ch, role, q.size, e.size, sigma, calibration=cal))
        except CalibrationError as err:
            results.append(ChannelResult(ch, role, q.size, e.size, sigma, error=str(err)))
    return results


def checked_config_text(text: str, results: list[ChannelResult], source: str, writer: str) -> str:
    """`text` with the accepted calibrations written in (updated_config_text), validated with the daemon's
    own loader; CalibrationError when a channel was rejected or the result would not load. Pure."""
    from armbridge.config import ConfigError, from_mapping

    bad = [r for r in results if r.calibration is None]
    if bad:
        raise CalibrationError("calibration rejected, nothing written: " + "; ".join(r.error for r in bad))
    stamp = f"written by {writer} {time.strftime('%Y-%m-%dT%H:%M:%S')}"
    new_text = updated_config_text(text, {r.channel: r.calibration for r in results}, stamp)
    try:  # the result must load exactly as the daemon will load it
        from_mapping(tomllib.loads(new_text), source=source, text=new_text)
    except (ConfigError, tomllib.TOMLDecodeError) as err:
        raise CalibrationError(f"the updated config would not load, nothing written: {err}") from err
    return new_text


def write_config(dest: Path, new_text: str, backup: bool) -> None:
    """Write `new_text` to `dest` atomically (temporary file + rename: never a half-written config);
    with `backup`, the previous file is kept as DEST.bak first. OSError when it cannot.

    A `dest` that is a symlink is followed: the file it points to is rewritten, keeping its mode (a
    rename over the link would replace it with a new file of the umask's mode, and leave the target
    stale). The backup and the temporary file are created new (O_EXCL, never through an existing
    name): a symlink planted at DEST.bak cannot make the copy overwrite the file it points to."""
    dest = Path(os.path.realpath(dest))
    try:
        mode: int | None = stat.S_IMODE(os.stat(dest).st_mode)
    except FileNotFoundError:
        mode = None   # a new config: the umask decides, as for any new file
    if backup:
        bak = dest.with_name(dest.name + ".bak")
        if bak.is_symlink() or (bak.exists() and not bak.is_file()):
            raise OSError(f"{bak}: exists and is not a regular file (a symlink?): not overwritten")
        with contextlib.suppress(FileNotFoundError):
            bak.unlink()
        _write_new(bak, dest.read_bytes(), mode)
    tmp = dest.with_name(f".{dest.name}.tmp{os.getpid()}")
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    _write_new(tmp, new_text.encode("utf-8"), mode)
    os.replace(tmp, dest)


def _write_new(path: Path, data: bytes, mode: int | None) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC,
                 0o666 if mode is None else mode)
    try:
        if mode is not None:
            os.fchmod(fd, mode)   # the umask may have narrowed it
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        os.fsync(fd)
    finally:
        os.close(fd)


__all__ = ["CalibrationError", "ChannelResult", "calibrate_checked", "channel_results", "checked_config_text",
           "cli", "format_table", "mapped_channels", "updated_config_text", "write_config"]
