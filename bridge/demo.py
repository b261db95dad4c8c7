"""The demo: the simulator on a PTY, the daemon against it, a scripted patient, a recording in logs/.

    armbridge demo [--duration S] [--scenario NAME] [--out DIR] [--rate HZ] [--config FILE]
                   [--rig-profile NAME|FILE]

The simulator runs as its own process (`armbridge sim`), exactly as it would beside a real rig; the
scripted patient presses the arm button at neutral, reaches in tangential mode, switches to
translatory and makes a feeding move. The summary is computed from the recording itself.
"""

from __future__ import annotations

import argparse
import logging
import os
import selectors
import signal
import subprocess
import sys
import time

log = logging.getLogger("armbridge.demo")


class SimulatorProcess:
    """`armbridge sim` as a child process; `device` is the PTY path it announced."""

    def __init__(self, *, scenario: str, rate_hz: float, baud: int, seed: int, lockstep: bool = False,
                 extra: list[str] | None = None, startup_timeout_s: float = 20.0):
        cmd = [sys.executable, "-m", "armbridge.cli", "sim", "--pty", "--scenario", scenario,
               "--rate", str(rate_hz), "--baud", str(baud), "--seed", str(seed)]
        if lockstep:
            cmd.append("--lockstep")
        cmd += extra or []
        self.cmd = cmd
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=None, text=True, bufsize=1)
        self.device = self._wait_device(startup_timeout_s)

    def _wait_device(self, timeout_s: float) -> str:
        sel = selectors.DefaultSelector()
        sel.register(self.proc.stdout, selectors.EVENT_READ)
        deadline = time.monotonic() + timeout_s
        try:
            while time.monotonic() < deadline:
                if not sel.select(timeout=0.2):
                    if self.proc.poll() is not None:
                        break
                    continue
                line = self.proc.stdout.readline()
                if not line:
                    break
                if line.startswith("device:"):
                    return line.split(":", 1)[1].strip()
        finally:
            sel.close()
        self.stop()
        raise RuntimeError(f"simulator did not announce its device within {timeout_s:.0f} s "
                           f"(exit status {self.proc.returncode}): {' '.join(self.cmd)}")

    def stop(self, timeout_s: float = 5.0) -> int | None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc.stdout:
            self.proc.stdout.close()
        return self.proc.returncode

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


def cli(argv: list[str], prog: str = "armbridge demo") -> int:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, metavar="S", help="run for S seconds (default: the scenario's length)")
    ap.add_argument("--scenario", default="demo", help="scripted patient scenario (default: demo)")
    ap.add_argument("--out", default=None, metavar="DIR", help="recording folder (default: logs/)")
    ap.add_argument("--rate", type=float, default=500.0, metavar="HZ", help="joint-state rate (default 500)")
    ap.add_argument("--baud", type=int, default=921600, help="emulated UART baud (default 921600)")
    ap.add_argument("--seed", type=int, default=1, help="scripted patient's noise seed")
    ap.add_argument("--config", metavar="FILE", help="daemon config (default: built-in simulator defaults)")
    ap.add_argument("--rig-profile", default="plain", metavar="NAME|FILE",
                    help="the simulated rig's encoders (armbridge sim --rig-profile); the daemon's [encoders] "
                         "must match, e.g. bench-rig with --config bridge/configs/bench-rig-sim.toml")
    ap.add_argument("--plant", default="builtin", choices=("builtin", "mujoco"),
                    help="the simulated arm's mechanics (armbridge sim --plant): builtin (the default) or mujoco "
                         "(the arm as one MuJoCo multibody; needs the armbridge[mujoco] extra)")
    ap.add_argument("--log-level", default="warning", choices=["debug", "info", "warning", "error"])
    args = ap.parse_args(argv)

    from armbridge.config import ConfigError, load_config
    from armbridge.daemon import Daemon
    from armbridge.daemon.cli import install_signal_handlers, setup_logging

    setup_logging(args.log_level)
    try:
        config = load_config(args.config)
    except ConfigError as err:
        print(f"{prog}: {err}", file=sys.stderr)
        return 2
    duration = args.duration
    if duration is None:
        duration = _scenario_duration(args.scenario)
    if not duration or duration <= 0:
        print(f"{prog}: --duration must be > 0", file=sys.stderr)
        return 2
    from armbridge.recorder import OutDirError, check_out_dir
    try:
        out_dir = check_out_dir(args.out or config.recording.dir, config.recording.min_free_bytes)
    except OutDirError as err:
        print(f"{prog}: {err}", file=sys.stderr)
        return 2
    print(f"starting the simulator (scenario {args.scenario!r}, {args.plant} plant, {args.rate:g} Hz, "
          f"{args.baud} baud) ...",
          flush=True)
    try:
        sim = SimulatorProcess(scenario=args.scenario, rate_hz=args.rate, baud=args.baud, seed=args.seed,
                               extra=["--rig-profile", args.rig_profile, "--plant", args.plant])
    except RuntimeError as err:
        print(f"{prog}: {err}", file=sys.stderr)
        return 1
    with sim:
        print(f"simulator on {sim.device}; running the daemon for {duration:g} s ...", flush=True)
        daemon = Daemon(config, [sim.device], out_dir=out_dir)
        install_signal_handlers(daemon)
        summary = daemon.run(duration_s=duration)
    _print_summary(summary)
    return 0 if summary.recording and not summary.recorder_error else 1


def _scenario_duration(name: str) -> float:
    try:
        from armbridge.firmware_sim.scenarios import get_scenario
        return float(get_scenario(name).duration_s) + 0.5  # + the time to connect
    except Exception:  # unknown scenario or bad file: the simulator will say so; run a default time
        return 20.0


def _print_summary(s) -> None:
    p50, p99, pmax = s.latency_percentiles_us()
    states = [f"{prev}->{new}" for new, prev, event, _ in s.transitions if event != "arm_refused"]
    print()
    print("armbridge demo summary")
    print(f"  duration        {s.duration_s:.1f} s")
    print(f"  ticks           {s.ticks} ({s.active_ticks} active; {s.coalesced_states} stale states skipped)")
    print(f"  latency         p50 {p50:.0f} us, p99 {p99:.0f} us, max {pmax:.0f} us; "
          f"late ticks {s.late_ticks}")
    print(f"  wrist path      {s.wrist_path_m:.3f} m")
    print(f"  mode changes    {s.mode_changes}")
    print(f"  states          {', '.join(states) or 'none'} (final {s.final_state})")
    print(f"  faults          {len(s.faults)}" + (": " + "; ".join(s.faults) if s.faults else ""))
    print(f"  recorder        dropped {s.recorder_dropped}, queue high-water {s.recorder_high_water}"
          + (f", ERROR {s.recorder_error}" if s.recorder_error else ""))
    for path in s.recording:
        print(f"  recording       {os.path.abspath(path)}")
