"""`armbridge sim`: run the loopback firmware simulator until SIGINT/SIGTERM.

Prints exactly one line `device: <path>` (or `device: udp://127.0.0.1:PORT`, `device: tcp://...`) on
stdout, flushed, once the link is ready; logs go to stderr. Exit 0 on SIGINT/SIGTERM, 1 when the simulator
stopped on an error, 2 on bad options.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys

from armbridge.drivers.names import MOTOR_CONTROLLER, TRANSDUCER_BOARD
from armbridge.firmware_sim.controller import PLANTS
from armbridge.firmware_sim.params import ParamError
from armbridge.firmware_sim.rig import profile_names
from armbridge.firmware_sim.scenarios import ScenarioError, scenario_names
from armbridge.firmware_sim.signing import DEFAULT_ALLOW_UNSIGNED, KeyFileError, check_allow_unsigned, load_key
from armbridge.firmware_sim.simulator import DEFAULT_POSE, SimConfig, Simulator
from armbridge.firmware_sim.transport import TransportError


def _name_value(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    try:
        return name.strip(), float(value)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{name}: not a number: {value!r}") from err


def _t_d(text: str) -> tuple[float, float]:
    t, sep, d = text.partition(":")
    try:
        return float(t), float(d) if sep else 1.0
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected T[:D] in seconds, got {text!r}") from err


def _at(text: str) -> tuple[float, str, float]:
    t, sep, rest = text.partition(":")
    if not sep:
        raise argparse.ArgumentTypeError(f"expected T:NAME=VALUE, got {text!r}")
    try:
        t_s = float(t)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected T:NAME=VALUE with T in seconds, got {text!r}") from err
    name, value = _name_value(rest)
    return t_s, name, value


def _n_at_t(text: str) -> tuple[int, float]:
    n, sep, t = text.partition("@")
    try:
        return int(n), float(t) if sep else 0.0
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected N[@T] (bytes, seconds), got {text!r}") from err


def _pose(text: str) -> tuple[float, ...]:
    try:
        q = tuple(float(x) for x in text.split(","))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected 5 comma-separated angles in rad, got {text!r}") from err
    if len(q) != 5:
        raise argparse.ArgumentTypeError(f"expected 5 angles (gamma_s,beta_s,alpha_s,gamma_e,gamma_w), got {len(q)}")
    return q


def build_parser(prog: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog, description="Loopback firmware simulator: motor controller "
                                 f"{MOTOR_CONTROLLER} and transducer board {TRANSDUCER_BOARD} (sysid, compid) over one paced link. "
                                 "Exit 0 stopped by SIGINT/SIGTERM, 1 stopped on an error, 2 bad options.")
    link = ap.add_mutually_exclusive_group()
    link.add_argument("--pty", action="store_true", help="a PTY pair (default)")
    link.add_argument("--udp", type=int, metavar="PORT", help="listen on udp 127.0.0.1:PORT (0 = any free)")
    link.add_argument("--tcp", type=int, metavar="PORT", help="listen on tcp 127.0.0.1:PORT (0 = any free)")
    ap.add_argument("--link-path", metavar="PATH", help="pty: stable symlink to the slave, re-created on reconnect")
    ap.add_argument("--baud", type=int, default=921600, help="emulated UART rate, 8N1 (0 = unpaced; default 921600)")
    ap.add_argument("--rate", type=float, default=500.0, metavar="HZ", help="joint-state rate (default 500)")
    ap.add_argument("--transducer-rate", type=float, metavar="HZ", help="transducer rate (default: the state rate)")
    ap.add_argument("--regulator-rate", type=float, default=1000.0, metavar="HZ", help="internal rate, 1000..2000")
    ap.add_argument("--lockstep", action="store_true", help="advance one period per set-point received")
    ap.add_argument("--lockstep-timeout", type=float, default=0.2, metavar="S",
                    help="lockstep: advance anyway after this much wall time without a set-point")
    ap.add_argument("--lockstep-spin", type=float, default=0.0, metavar="US",
                    help="lockstep: poll the link for the next set-point this many microseconds before "
                         "sleeping in select (faster lockstep, burns CPU while it waits; default 0)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenario", default="demo", metavar="NAME|FILE",
                    help=f"built-in ({', '.join(scenario_names())}) or a CSV/JSON file (default demo)")
    ap.add_argument("--pose", type=_pose, default=DEFAULT_POSE, metavar="GS,BS,AS,GE,GW",
                    help="initial pose, rad (default %s)" % ",".join(str(x) for x in DEFAULT_POSE))
    ap.add_argument("--s4-actuated", action="store_true", help="S4 is its own regulated joint (default coupled)")
    ap.add_argument("--plant", choices=PLANTS, default="builtin",
                    help="the arm's mechanics: builtin (independent joints, compiled; the default) or mujoco "
                         "(one multibody in MuJoCo: coupled inertia, gravity on the bodies; needs the "
                         "armbridge[mujoco] extra; docs/simulator.md)")
    ap.add_argument("--render", metavar="DIR",
                    help="with --plant mujoco: write offscreen frames of the arm (PNG, --render-fps of device time) "
                         "into DIR; needs EGL (libegl1) or OSMesa (libosmesa6, MUJOCO_GL=osmesa)")
    ap.add_argument("--render-fps", type=float, default=10.0, metavar="FPS", help="frames per second (default 10)")
    ap.add_argument("--scene", action="store_true",
                    help="with --plant mujoco: a table, a cup in the hand, the patient's mouth and target markers; "
                         "the hand or cup touching the table is reported (ARM_JOINT_FLAGS_CONTACT, ARM_FAULT_CONTACT)")
    r = ap.add_argument_group("rig profile (the encoders as mounted; docs/simulator.md)")
    r.add_argument("--rig-profile", default="plain", metavar="NAME|FILE",
                   help=f"built-in ({', '.join(profile_names())}) or a TOML file (default plain)")
    r.add_argument("--flash", type=_name_value, action="append", default=[], metavar="ENC_NAME=VALUE",
                   help="the controller's own calibration differs from the rig (mis-flashed), e.g. "
                        "--flash ENC_SIGN_S2=1; reported by ENC_* and used by the firmware (repeatable)")
    r.add_argument("--no-enc-params", action="store_true",
                   help="no ENC_* parameters (firmware that predates the calibration check)")
    ap.add_argument("--noise", type=float, default=0.003, help="transducer white noise, normalised units")
    ap.add_argument("--tremor-amp", type=float, help="tremor amplitude, normalised units (default: scenario's)")
    ap.add_argument("--tremor-hz", type=float, help="tremor frequency, Hz")
    ap.add_argument("--param", type=_name_value, action="append", default=[], metavar="NAME=VALUE",
                    help="set any parameter (repeatable), e.g. --param KP_S1=40")
    s = ap.add_argument_group("MAVLink 2 signing")
    s.add_argument("--key-file", metavar="PATH",
                   help="32-byte signing key (armbridge keygen; mode 0600): sign every frame sent, accept only "
                        "correctly signed frames")
    s.add_argument("--allow-unsigned", metavar="NAMES", default=",".join(sorted(DEFAULT_ALLOW_UNSIGNED)),
                   help="with --key-file: comma-separated message types accepted unsigned (default "
                        "%(default)s; never ARM_SETPOINT, COMMAND_LONG, PARAM_SET; empty: none)")
    f = ap.add_argument_group("fault injection (also FLT_* parameters at run time)")
    f.add_argument("--drop", type=float, default=0.0, metavar="P", help="fraction of outgoing frames dropped")
    f.add_argument("--corrupt", type=float, default=0.0, metavar="P", help="fraction of frames with a corrupted byte")
    f.add_argument("--latency-ms", type=float, default=0.0, help="added outgoing latency")
    f.add_argument("--disconnect", type=_t_d, metavar="T[:D]", help="link disappears at T s for D s")
    slots = "SLOT 0..5 = S1, S2, S3, E, W, S4 (the joint slots of docs/interfaces.md)"
    f.add_argument("--enc-stuck", type=int, default=-1, metavar="SLOT",
                   help=f"the encoder of joint {slots} reports a frozen count while the joint moves "
                        "(FLT_ENC_STUCK; the host must detect it)")
    f.add_argument("--enc-jump", type=int, default=-1, metavar="SLOT",
                   help=f"the encoder of joint {slots} jumps (FLT_ENC_JUMP; the firmware flags ENCODER_FAULT)")
    f.add_argument("--stall", type=int, default=-1, metavar="SLOT",
                   help=f"joint {slots} is mechanically blocked (FLT_STALL; the firmware flags STALLED)")
    f.add_argument("--firmware-fault", action="store_true",
                   help="the controller is in FAULT from the start, torque off (FLT_FW=1)")
    f.add_argument("--at", type=_at, action="append", default=[], metavar="T:NAME=VALUE",
                   help="set parameter NAME at scenario time T s (e.g. --at 4:FLT_FW=1); repeatable")
    f.add_argument("--garbage", type=_n_at_t, metavar="N[@T]", help="burst of N garbage bytes at T s")
    u = ap.add_argument_group("USB-serial adapter between the UART and the host (real time only; docs/simulator.md)")
    u.add_argument("--adapter", choices=("ftdi", "cdc"),
                   help="ftdi: bytes held until a USB packet is full or the latency timer expires; cdc: bytes "
                        "delivered at the end of each USB frame (default: none, as the UART delivers them)")
    u.add_argument("--latency-timer", type=float, default=16.0, metavar="MS",
                   help="ftdi: latency timer, 1..255 ms (default 16, the chip's default)")
    u.add_argument("--ftdi-packet", type=int, default=62, metavar="BYTES",
                   help="ftdi: data bytes per USB packet (default 62; 510 for high-speed FT232H/FT2232H)")
    u.add_argument("--usb-frame-us", type=float, default=1000.0, metavar="US",
                   help="cdc: USB frame, 125..10000 us (default 1000, full speed)")
    t = ap.add_argument_group("timing (docs/simulator.md, \"Loop timing\")")
    t.add_argument("--realtime-priority", type=int, default=0, metavar="N",
                   help="run the simulator under SCHED_FIFO at priority N (1..99; needs root or CAP_SYS_NICE; "
                        "0 = normal scheduling, the default): a real controller is never held up by the host's "
                        "other processes, and this keeps the simulator from being one")
    t.add_argument("--stats-json", metavar="PATH",
                   help="at exit, write the counters and the timing status (per-period answers, stalls, "
                        "lateness) to PATH as JSON")
    ap.add_argument("-v", "--verbose", action="count", default=0)
    return ap


def set_realtime(priority: int, log: logging.Logger) -> bool:
    """SCHED_FIFO for this process at `priority` (0: leave it); False, with a log line saying why, where
    the OS refuses."""
    if priority <= 0:
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError, ValueError) as err:
        log.warning("--realtime-priority %d: cannot switch to SCHED_FIFO (%s); running with normal scheduling "
                    "(needs root or CAP_SYS_NICE)", priority, err)
        return False
    log.info("simulator runs SCHED_FIFO, priority %d", priority)
    return True


def config_from_args(args: argparse.Namespace) -> SimConfig:
    kind, port = ("udp", args.udp) if args.udp is not None else (("tcp", args.tcp) if args.tcp is not None else ("pty", 0))
    disc_t, disc_d = args.disconnect if args.disconnect else (-1.0, 1.0)
    g_n, g_t = args.garbage if args.garbage else (0, -1.0)
    return SimConfig(
        transport=kind, link_path=args.link_path, port=port, baud=args.baud, rate_hz=args.rate,
        transducer_rate_hz=args.transducer_rate, regulator_hz=args.regulator_rate, lockstep=args.lockstep,
        lockstep_timeout_s=args.lockstep_timeout, lockstep_spin_s=args.lockstep_spin * 1e-6, seed=args.seed, scenario=args.scenario,
        initial_pose=args.pose, s4_actuated=args.s4_actuated, plant=args.plant, scene=args.scene,
        render_dir=args.render, render_fps=args.render_fps,
        rig_profile=args.rig_profile,
        flash=dict(args.flash), enc_params=not args.no_enc_params, noise_std=args.noise,
        tremor_amp=args.tremor_amp, tremor_hz=args.tremor_hz, drop_rate=args.drop, corrupt_rate=args.corrupt,
        latency_ms=args.latency_ms, disconnect_at_s=disc_t, disconnect_for_s=disc_d, enc_stuck=args.enc_stuck,
        enc_jump=args.enc_jump, stall_joint=args.stall, firmware_fault=args.firmware_fault,
        garbage_bytes=g_n, garbage_at_s=g_t, params=dict(args.param), schedule=tuple(args.at),
        signing_key=load_key(args.key_file) if args.key_file else None,
        signing_allow_unsigned=check_allow_unsigned(n for n in args.allow_unsigned.split(",") if n.strip()),
        adapter=args.adapter, latency_timer_ms=args.latency_timer, ftdi_packet_bytes=args.ftdi_packet,
        usb_frame_us=args.usb_frame_us,
    )


def cli(argv: list[str], prog: str = "armbridge sim") -> int:
    ap = build_parser(prog)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING - 10 * min(args.verbose, 2), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.link_path and (args.udp is not None or args.tcp is not None):
        ap.error("--link-path only applies to --pty")
    if not 0 <= args.realtime_priority <= 99:
        ap.error(f"--realtime-priority must be within 0..99 (got {args.realtime_priority})")
    try:
        sim = Simulator(config_from_args(args))
        device = sim.open()
    except (ParamError, ScenarioError, TransportError, KeyFileError, ValueError) as err:
        print(f"{prog}: {err}", file=sys.stderr)
        return 2

    def _stop(signum, _frame):
        sim.request_stop()

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    log = logging.getLogger(__name__)
    set_realtime(args.realtime_priority, log)
    try:
        print(f"device: {device}", flush=True)
        sim.run()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        sim.stop()
        counts = sim.fault_counts
        log.log(logging.WARNING if counts else logging.INFO,
                "stopped at t=%.3f s; stats %s; faults injected %s", sim.time_s, dict(sim.stats), counts)
        timing = sim.timing_status()
        a = timing["answers"]
        log.log(logging.WARNING if a["late"] or a["unanswered"] or timing["stalls"] else logging.INFO,
                "loop timing: %d periods judged, %d with the answer to the previous state in force, %d late "
                "(longest lag %s periods), %d states never answered; watchdog trips %d; simulator stalls %d "
                "(%d periods skipped), states sent late by p99 %s us, max %.0f us; loop turns worked p99.9 %s us, "
                "max %.0f us", a["periods"], a["in_time"],
                a["late"], a["lag_max"], a["unanswered"], timing["watchdog_trips"], timing["stalls"],
                timing["stall_periods"], timing["tick_late_us"]["p99"], timing["tick_late_us"]["max"],
                timing["work_us"]["p999"], timing["work_us"]["max"])
        if args.stats_json:
            try:
                with open(args.stats_json, "w") as fh:
                    json.dump({"stats": dict(sim.stats), "faults": counts, "timing": timing}, fh)
            except OSError as err:
                log.error("cannot write --stats-json %s: %s", args.stats_json, err.strerror or err)
    if sim.error is not None:
        return 1
    return 0
