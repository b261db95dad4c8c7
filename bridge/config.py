"""The daemon's TOML configuration: dataclasses, and a loader that validates before anything moves.

Every error names the file and the key (`rig.toml: [daemon] stale_state_s: must be >= 0.005, got 0`).
Validation is driven by the dataclasses themselves: field types, and `metadata={"min", "max", "unit",
"doc", "choices"}` on numeric fields, so a new option is validated by declaring it.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from armbridge.drivers import names
from armbridge.drivers.dialect import JOINT_SLOTS


class ConfigError(ValueError):
    """A configuration file or value is invalid. The message names the file and the key."""


def _f(default, *, unit: str = "", min=None, max=None, doc: str = "", choices=None):  # noqa: A002
    return field(default=default, metadata={"unit": unit, "min": min, "max": max, "doc": doc,
                                            "choices": choices})


@dataclass(frozen=True)
class LinksConfig:
    arm: str = _f("", doc="URL of the motor-controller link (the transducer board may share it)")
    transducer: str = _f("", doc="URL of a separate transducer-board link; empty: same as arm")
    operator: str = _f("", doc="URL on which operator tools send COMMAND_LONG arm/disarm, e.g. "
                              "udp://127.0.0.1:14560?listen=1; empty: none")


@dataclass(frozen=True)
class DaemonConfig:
    stale_state_s: float = _f(0.05, unit="s", min=0.005, max=1.0,
                              doc="joint state older than this while ACTIVE -> FAULT")
    stale_transducer_s: float = _f(0.1, unit="s", min=0.005, max=2.0,
                                   doc="transducer sample older than this while ACTIVE -> FAULT")
    heartbeat_timeout_s: float = _f(3.0, unit="s", min=0.5, max=30.0,
                                    doc="a peer whose HEARTBEAT is older than this is lost")
    arm_neutral_hold_s: float = _f(0.3, unit="s", min=0.0, max=10.0,
                                   doc="transducer inputs must rest at neutral this long before arming")
    neutral_tolerance: float = _f(0.08, min=0.0, max=0.5,
                                  doc="|u| below this (normalised units) counts as neutral for arming")
    enable_timeout_s: float = _f(0.5, unit="s", min=0.05, max=5.0,
                                 doc="the controller must report ENABLED within this after arming")
    late_deadline_s: float = _f(0.001, unit="s", min=1e-5, max=1.0,
                                doc="a tick whose receive->send latency exceeds this is late")
    position_tolerance_rad: float = _f(0.02, unit="rad", min=0.0, max=0.5,
                                       doc="measured position beyond a limit by more than this -> FAULT")
    sources: tuple = _f(("button", "command", "cli"),
                        doc="arm-request sources accepted: button (the patient's), command (a sender in "
                            "[commands] command_senders), cli (a sender in [commands] cli_senders)")
    device_time_jump_s: float = _f(0.05, unit="s", min=0.001, max=10.0,
                                   doc="a device time running ahead of the host clock by more than this "
                                       "is a jump: the frame is not fresh")
    device_clock_drift_ppm: float = _f(200.0, unit="ppm", min=0.0, max=900000.0,
                                       doc="how much slower than the host's clock a device clock may run "
                                           "before its samples count as ageing (the staleness bounds); a "
                                           "lockstep simulator on a loaded host runs slower than real time")
    stream_restart_frames: int = _f(5, min=2, max=1000,
                                    doc="consecutive self-consistent frames after an anomaly that start a "
                                        "new stream baseline (a rebooted device); FAULT while ACTIVE")
    velocity_tolerance_factor: float = _f(2.0, min=1.0, max=20.0,
                                          doc="a measured |velocity| above this times the joint's vel_max "
                                              "(+ 0.5 rad/s) is implausible -> FAULT")
    direction_window_s: float = _f(0.15, unit="s", min=0.02, max=2.0,
                                   doc="commanded and measured joint displacement are compared over this")
    direction_min_rad: float = _f(0.02, unit="rad", min=0.001, max=1.0,
                                  doc="a joint commanded at least this far in a window that moved the "
                                      "other way by half as much -> FAULT (sign/gear mismatch)")
    disable_confirm_s: float = _f(0.5, unit="s", min=0.05, max=10.0,
                                  doc="the controller must confirm a disable within this; else an alarm "
                                      "(disable repeated every 0.1 s, zero set-points continue)")
    operator_command_rate_hz: float = _f(20.0, unit="Hz", min=1.0, max=1000.0,
                                         doc="COMMAND_LONG acted on per second per link (burst as many); "
                                             "beyond it counted and dropped, except disarm (stop wins)")
    stats_period_s: float = _f(1.0, unit="s", min=0.1, max=60.0, doc="period of /link/stats records")
    tf_rate_hz: float = _f(50.0, unit="Hz", min=0.0, max=1000.0, doc="rate of the /tf 3D pose topic")
    check_calibration: bool = _f(True, doc="read the motor controller's ENC_* parameters back and refuse to "
                                          "arm until they match [encoders] (false: a controller without "
                                          "them, at the operator's own risk; a warning at start-up)")
    realtime_priority: int = _f(50, min=0, max=99,
                                doc="SCHED_FIFO priority of the control loop, 1..99 (0: normal scheduling); "
                                    "needs root, CAP_SYS_NICE or LimitRTPRIO, else a warning and normal "
                                    "scheduling")
    lock_memory: bool = _f(True, doc="lock the daemon's memory (mlockall): no tick waits on a page the "
                                     "kernel paged out; needs root or LimitMEMLOCK=infinity, else a warning")
    cpus: tuple[int, ...] = _f((), min=0, max=1023,
                               doc="CPUs the control thread may run on (empty: any); e.g. [1] on a rig "
                                   "whose CPU 1 is kept free of other work")


#: Links a COMMAND_LONG may arrive on, by the daemon's names for them.
COMMAND_LINKS = ("operator", "arm", "transducer")


@dataclass(frozen=True)
class CommandsConfig:
    """Who may command the daemon: the link a COMMAND_LONG arrived on and its sender's ids (signed, when
    signing is on) decide; nothing inside the command does. armbridge.daemon.authority applies it."""

    links: tuple = _f(("operator",), doc="links on which an arm request is obeyed (operator, arm, transducer); "
                                         "from any other link it is refused, counted and logged")
    cli_senders: tuple = _f((names.CLI,), doc="[sysid, compid] pairs whose arm requests are source 'cli' "
                                              f"(`armbridge arm` sends as {names.CLI.sysid}, {names.CLI.compid})")
    command_senders: tuple = _f((names.GROUND_STATION,), doc="[sysid, compid] pairs whose arm requests are "
                                f"source 'command' (a ground station: {names.GROUND_STATION.sysid}, "
                                f"{names.GROUND_STATION.compid})")


@dataclass(frozen=True)
class RecordingConfig:
    enabled: bool = _f(True, doc="record to MCAP")
    dir: str = _f("logs", doc="folder for recordings (relative to the working directory)")
    rotate_bytes: int = _f(512 * 1024 * 1024, unit="bytes", min=1024 * 1024, max=2**50,
                           doc="start a new part when a file reaches this size")
    rotate_seconds: float = _f(3600.0, unit="s", min=1.0, max=7 * 86400.0,
                               doc="start a new part after this long")
    queue_size: int = _f(65536, min=256, max=2**24, doc="recorder queue length (items)")
    min_free_bytes: int = _f(64 * 1024 * 1024, unit="bytes", min=0, max=2**50,
                             doc="stop recording (and stop the arm) below this much free disk")
    process_priority: str = _f("auto", choices=("auto", "idle", "batch", "normal"),
                               doc="CPU policy of the recorder process: auto (normal when the control loop "
                                   "runs SCHED_FIFO, else idle), idle (SCHED_IDLE, only spare CPU), "
                                   "batch (SCHED_BATCH, nice 10) or normal")

    def __post_init__(self):
        if not str(self.dir).strip():
            # "" is the working directory, wherever the daemon was started: recordings strewn there
            raise ValueError('dir is empty: name the recordings folder (e.g. "logs", "/var/lib/armbridge/logs")')


@dataclass(frozen=True)
class SigningConfig:
    key_file: str = _f("", doc="path of the 32-byte MAVLink 2 signing key (mode 0600); empty: off")
    allow_unsigned: tuple = _f(("HEARTBEAT",), doc="message names accepted unsigned while signing is on")


@dataclass(frozen=True)
class EncoderConfig:
    counts_per_rev: int = _f(4096, unit="counts/rev", min=1, max=2**31 - 1, doc="encoder counts per revolution")
    gear_ratio: float = _f(100.0, min=1e-3, max=1e5, doc="motor revolutions per joint revolution")
    sign: int = _f(1, choices=(1, -1), doc="+1 or -1")
    zero_offset: int = _f(0, unit="counts", min=-(2**31), max=2**31 - 1, doc="counts at the joint's zero")


def _encoders_default() -> dict:
    return {name: EncoderConfig() for name in JOINT_SLOTS}


@dataclass(frozen=True)
class Config:
    links: LinksConfig = field(default_factory=LinksConfig)
    daemon: DaemonConfig = field(default_factory=DaemonConfig)
    commands: CommandsConfig = field(default_factory=CommandsConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    signing: SigningConfig = field(default_factory=SigningConfig)
    encoders: dict = field(default_factory=_encoders_default)  # slot name -> EncoderConfig
    synergy: Any = None  # armbridge.synergy.SynergyConfig
    source: str = ""     # the file it came from ("" for defaults)
    text: str = ""       # the file's text, recorded in every recording


def to_toml(config: Config) -> str:
    """The effective configuration as TOML: every key of every section, defaults included, so
    `from_mapping(tomllib.loads(to_toml(c)))` equals `c` (but for `source` and `text`). This is the text
    every recording carries (metadata `config_toml`, attachment `config.toml`), whether the run had a
    file or the built-in defaults."""
    import tomlkit

    doc = tomlkit.document()
    doc.add(tomlkit.comment(f"armbridge effective configuration (source: {config.source or '<defaults>'}); "
                            "every key, defaults included"))
    for f in dataclasses.fields(Config):
        if f.name in ("source", "text"):
            continue
        doc[f.name] = _toml_value(getattr(config, f.name))
    return tomlkit.dumps(doc)


def _toml_value(value):
    import tomlkit

    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        table = tomlkit.table()
        for f in dataclasses.fields(value):
            table[f.name] = _toml_value(getattr(value, f.name))
        return table
    if isinstance(value, dict):
        table = tomlkit.table()
        for k, v in value.items():
            table[str(k)] = _toml_value(v)
        return table
    if isinstance(value, (list, tuple)):
        return [_toml_value(v) for v in value]
    if isinstance(value, enum.Enum):
        return value.name  # build() accepts an Enum member by name
    if isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"cannot write a config value of type {type(value).__name__} as TOML")


def load_config(path: str | Path | None) -> Config:
    """Read and validate a TOML config file; None gives the built-in defaults (the simulator's)."""
    if path is None:
        return from_mapping({}, source="<defaults>", text="")
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError as err:
        raise ConfigError(f"{p}: config file not found") from err
    except OSError as err:
        raise ConfigError(f"{p}: cannot read config file: {err.strerror}") from err
    try:
        text = raw.decode("utf-8")
        data = tomllib.loads(text)
    except UnicodeDecodeError as err:
        raise ConfigError(f"{p}: not UTF-8 text ({err.reason} at byte {err.start})") from err
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{p}: invalid TOML: {err}") from err
    return from_mapping(data, source=str(p), text=text)


@dataclass(frozen=True)
class RunPlan:
    """What `armbridge run` will use, checked before anything opens (see validate_for_run)."""

    links: tuple          # ((name, url), ...): "arm" first, then "transducer", "link2", ...
    operator_url: str     # "" for none
    signing: Any          # armbridge.drivers.signing.SigningConfig, or None when signing is off
    warnings: tuple       # things that are allowed but probably not meant, one line each


def validate_for_run(config: Config, link_urls: list[str], operator_url: str = "",
                     out_dir: str | Path | None = None) -> RunPlan:
    """Everything `run` checks before it opens anything, for `run` (Daemon.__init__) and `--check-config`
    alike, so the two cannot disagree: at least one link; each URL through its link handler's own parsing
    (scheme, declared options and their values); the signing key file (exists, regular file, mode 0600,
    size, followed through symlinks) loaded by the code the links use; the recording folder `out_dir`
    (None: nothing is recorded) by armbridge.recorder.check_out_dir, which creates it if missing. Raises
    ConfigError naming the key (`rig.toml: [signing] key_file: ...`, `--link: ...`); returns the plan."""
    from armbridge.drivers.link import LinkError, check_url
    from armbridge.drivers.signing import SigningConfig, SigningError

    src = config.source or "<config>"
    if not link_urls:
        raise ConfigError(f"{src}: [links] arm: no link: give --link URL or [links] arm in the config")
    names = ["arm", "transducer"] + [f"link{i}" for i in range(2, len(link_urls))]
    from_config = {"arm": config.links.arm, "transducer": config.links.transducer}
    links = tuple(zip(names, link_urls))
    checks = [(f"{src}: [links] {name}" if from_config.get(name) == url else "--link", url) for name, url in links]
    if operator_url:
        checks.append((f"{src}: [links] operator" if operator_url == config.links.operator else "--operator",
                       operator_url))
    for where, url in checks:
        try:
            check_url(url)
        except LinkError as err:
            raise ConfigError(f"{where}: {err}") from err
    signing = None
    if config.signing.key_file:
        try:
            signing = SigningConfig.from_key_file(config.signing.key_file,
                                                  allow_unsigned=set(config.signing.allow_unsigned))
        except SigningError as err:
            raise ConfigError(f"{src}: [signing] key_file: {err}") from err
    if out_dir is not None:
        from armbridge.recorder import OutDirError, check_out_dir
        try:
            check_out_dir(out_dir, config.recording.min_free_bytes)
        except OutDirError as err:
            where = f"{src}: [recording] dir" if str(out_dir) == config.recording.dir else "--out"
            raise ConfigError(f"{where}: {err}") from err
    return RunPlan(links=links, operator_url=operator_url, signing=signing,
                   warnings=tuple(_authority_warnings(config, operator_url, signing is not None)))


def _authority_warnings(config: Config, operator_url: str, signed: bool) -> list[str]:
    out = []
    cmd, sources = config.commands, config.daemon.sources
    for source, key in (("cli", "cli_senders"), ("command", "command_senders")):
        if source in sources and not getattr(cmd, key):
            out.append(f"[daemon] sources allows {source!r} but [commands] {key} is empty: no sender has it")
    if operator_url and "operator" in cmd.links and not signed:
        from armbridge.drivers.link import parse_url
        host = parse_url(operator_url).netloc.rpartition(":")[0].strip("[]")
        if host not in ("127.0.0.1", "localhost", "::1", ""):
            out.append(f"the operator link {operator_url} is not on loopback and signing is off: anyone who "
                       "can reach it and claims a listed sender's ids can arm")
    return out


def from_mapping(data: dict, source: str = "<config>", text: str = "") -> Config:
    from armbridge.synergy import SynergyConfig  # the synergy level owns its own option set

    if not isinstance(data, dict):
        raise ConfigError(f"{source}: the top level must be a table")
    known = {"links", "daemon", "commands", "recording", "signing", "encoders", "synergy"}
    _reject_unknown(data, known, source, "")
    links = build(LinksConfig, data.get("links", {}), source, "links")
    daemon = build(DaemonConfig, data.get("daemon", {}), source, "daemon")
    if not all(type(c) is int for c in daemon.cpus):
        raise ConfigError(f"{source}: [daemon] cpus: CPU numbers are integers, got {list(daemon.cpus)}")
    for s in daemon.sources:
        if not isinstance(s, str) or s not in ("button", "command", "cli"):
            raise ConfigError(f"{source}: [daemon] sources: unknown source {s!r} "
                              "(choose from 'button', 'command', 'cli')")
    commands = _check_commands(build(CommandsConfig, data.get("commands", {}), source, "commands"), source)
    recording = build(RecordingConfig, data.get("recording", {}), source, "recording")
    signing = build(SigningConfig, data.get("signing", {}), source, "signing")
    _check_message_names(signing.allow_unsigned, source)
    enc_data = data.get("encoders", {})
    if not isinstance(enc_data, dict):
        raise ConfigError(f"{source}: [encoders] must be a table of joint tables")
    _reject_unknown(enc_data, set(JOINT_SLOTS), source, "encoders")
    encoders = {name: build(EncoderConfig, enc_data.get(name, {}), source, f"encoders.{name}")
                for name in JOINT_SLOTS}
    synergy = build(SynergyConfig, data.get("synergy", {}), source, "synergy",
                    default=SynergyConfig.default())
    return Config(links=links, daemon=daemon, commands=commands, recording=recording, signing=signing,
                  encoders=encoders, synergy=synergy, source=source, text=text)


#: Never accepted unsigned while signing is on, whatever `[signing] allow_unsigned` says: every message
#: whose content the daemon or its operator tools act on. Unsigned frames of other types still drive
#: nothing in the daemon (it uses them for liveness only); this makes a config that asks otherwise an error.
NEVER_UNSIGNED = {
    "ARM_SETPOINT": "set-points move the arm",
    "ARM_JOINT_STATE": "joint state drives every tick and the freshness and plausibility checks",
    "ARM_TRANSDUCER": "the patient's signals and arm/stop buttons drive the arm",
    "ARM_CONTROLLER_STATUS": "the controller's enable and fault state drives arming and FAULT",
    "COMMAND_LONG": "commands arm and disarm",
    "COMMAND_INT": "commands arm and disarm",
    "COMMAND_ACK": "acknowledgements confirm enable/disable and operator commands",
    "PARAM_VALUE": "parameters read back are checked against the calibration",
    "PARAM_SET": "parameters change how the arm moves",
}


def _check_message_names(names, source: str) -> None:
    from armbridge.drivers import armlink

    for i, name in enumerate(names):
        key = f"[signing] allow_unsigned[{i}]"
        if not isinstance(name, str):
            raise ConfigError(f"{source}: {key}: expected a message name, got {name!r}")
        if f"MAVLINK_MSG_ID_{name.upper()}" not in vars(armlink):
            raise ConfigError(f"{source}: {key}: unknown message {name!r}")
        why = NEVER_UNSIGNED.get(name.upper())
        if why:
            raise ConfigError(f"{source}: {key}: {name.upper()} is never accepted unsigned while signing is "
                              f"on ({why})")


def _check_commands(cmd: CommandsConfig, source: str) -> CommandsConfig:
    """Link names known, senders [sysid, compid] pairs of 1..255, no sender in both lists; as tuples."""
    for i, name in enumerate(cmd.links):
        if name not in COMMAND_LINKS:
            raise ConfigError(f"{source}: [commands] links[{i}]: unknown link {name!r} "
                              f"(choose from {', '.join(map(repr, COMMAND_LINKS))})")
    lists = {}
    for key in ("cli_senders", "command_senders"):
        out = []
        for i, pair in enumerate(getattr(cmd, key)):
            if (not isinstance(pair, (list, tuple)) or len(pair) != 2
                    or not all(isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 255 for v in pair)):
                raise ConfigError(f"{source}: [commands] {key}[{i}]: expected [sysid, compid], each 1..255, "
                                  f"got {pair!r}")
            out.append(tuple(pair))
        lists[key] = tuple(out)
    both = set(lists["cli_senders"]) & set(lists["command_senders"])
    if both:
        sysid, compid = sorted(both)[0]
        raise ConfigError(f"{source}: [commands] sender [{sysid}, {compid}] is in both cli_senders and "
                          "command_senders: its arm source would be ambiguous")
    return dataclasses.replace(cmd, links=tuple(cmd.links), **lists)


def _reject_unknown(data: dict, known: set, source: str, section: str) -> None:
    for key in data:
        if key not in known:
            where = f"[{section}] " if section else ""
            raise ConfigError(f"{source}: {where}unknown key {key!r} (known: {', '.join(sorted(known))})")


def build(cls, data: Any, source: str, section: str, default: Any = None):
    """Build dataclass `cls` from a TOML table, validating every key against the field declarations.

    `default` (an instance) supplies values for missing keys; otherwise the fields' own defaults do.
    """
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: [{section}] must be a table, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    _reject_unknown(data, set(fields), source, section)
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for name, f in fields.items():
        key = f"[{section}] {name}"
        base = getattr(default, name) if default is not None else _field_default(f)
        if name not in data:
            if base is dataclasses.MISSING:
                raise ConfigError(f"{source}: {key}: missing value")
            kwargs[name] = base
            continue
        kwargs[name] = _convert(hints[name], data[name], f, base, source, f"{section}.{name}", key)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{source}: [{section}]: {err}") from err


def _field_default(f):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _convert(hint, value, f, base, source, dotted, key):
    meta = f.metadata or {}
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint) and isinstance(hint, type):
        return build(hint, value, source, dotted, default=base if base is not dataclasses.MISSING else None)
    if dataclasses.is_dataclass(base) and not isinstance(base, type):
        return build(type(base), value, source, dotted, default=base)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1:
            return _convert(args[0], value, f, base, source, dotted, key)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: {key}: expected true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{source}: {key}: expected an integer, got {value!r}")
        _check_range(value, meta, source, key)
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{source}: {key}: expected a number, got {value!r}")
        try:
            value = float(value)
        except OverflowError as err:  # TOML integers have no size limit
            raise ConfigError(f"{source}: {key}: number too large, got {str(value)[:20]}...") from err
        if not math.isfinite(value):
            raise ConfigError(f"{source}: {key}: must be finite, got {value!r}")
        _check_range(value, meta, source, key)
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{source}: {key}: expected a string, got {value!r}")
        _check_choices(value, meta, source, key)
        return value
    if hint is tuple or origin is tuple or hint is list or origin is list:
        if not isinstance(value, list):
            raise ConfigError(f"{source}: {key}: expected an array, got {value!r}")
        args = typing.get_args(hint)
        if base is not dataclasses.MISSING and base is not None and isinstance(base, tuple) \
                and args and args[-1] is not Ellipsis and len(args) != len(value):
            raise ConfigError(f"{source}: {key}: expected {len(args)} values, got {len(value)}")
        elem = args[0] if args else None
        out = []
        for i, v in enumerate(value):
            if elem in (float, int):
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not _finite_number(v):
                    raise ConfigError(f"{source}: {key}[{i}]: expected a finite number, got {v!r}")
                v = float(v) if elem is float else v
                _check_range(v, meta, source, f"{key}[{i}]")
            out.append(v)
        return tuple(out) if (hint is tuple or origin is tuple) else out
    if hasattr(hint, "__members__"):  # an Enum: accept its member name
        if not isinstance(value, str) or value.upper() not in hint.__members__:
            raise ConfigError(f"{source}: {key}: expected one of {', '.join(hint.__members__)}, got {value!r}")
        return hint.__members__[value.upper()]
    return value


def _finite_number(v) -> bool:
    try:
        return math.isfinite(float(v))
    except OverflowError:
        return False


def _check_range(value, meta, source, key):
    lo, hi = meta.get("min"), meta.get("max")
    unit = f" {meta['unit']}" if meta.get("unit") else ""
    if lo is not None and value < lo:
        raise ConfigError(f"{source}: {key}: must be >= {lo}{unit}, got {value}")
    if hi is not None and value > hi:
        raise ConfigError(f"{source}: {key}: must be <= {hi}{unit}, got {value}")
    _check_choices(value, meta, source, key)


def _check_choices(value, meta, source, key):
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(f"{source}: {key}: must be one of {', '.join(map(repr, choices))}, got {value!r}")
