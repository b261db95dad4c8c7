"""Fault campaign: the daemon against the simulator, both as real processes over a real PTY, in lockstep,
with every fault the simulator can inject, alone and combined, at a seeded random time while ACTIVE.

    .venv/bin/python bench/fault_campaign.py --runs 200 --seed 1 [--duration 4] [--keep DIR]
    .venv/bin/python bench/fault_campaign.py --runs 12 --only enc_stuck   # one fault kind

Each run: `armbridge sim --pty --lockstep --scenario reach` + `armbridge run --duration D`; the fault(s)
are scheduled with `--at T:NAME=VALUE` (or `--disconnect T:D`, `--garbage N@T`) at scenario time T drawn
in [3.0, 5.3] s, while the reach moves the arm. The verdict comes from the recording (reference mcap
reader, seeking; `armbridge recover` first if it was not finished) and the processes' exit codes:

  (a) from the fault's deadline on (device time; see EXPECT), the set-points are zero or decaying
      (|v| non-increasing per joint), or, for a fault that may be harmless, the daemon stayed ACTIVE with
      no limit violation and no unexplained zero set-point;
  (b) the daemon ran to its --duration and exited 0;
  (c) after every FAULT transition no non-zero set-point until a later ACTIVE transition;
  (d) every recording part reads with the seeking reader (summary present), nothing dropped by the recorder.

Lockstep timing (why the config is relaxed): device time advances one stream period per set-point, so
the simulator runs ~3-6x faster than wall time while the daemon answers, but only one period per
--lockstep-timeout (here 20 ms) of wall time when it cannot (frames dropped or delayed). The daemon's
staleness and arming thresholds are wall-clock: `arm_neutral_hold_s` is set to 0.05 s (the scenario's
0.5 s ARM press lasts ~0.1 s of wall time in lockstep) and the stale/heartbeat thresholds are relaxed as
in tests/e2e.py so that the lockstep's own pacing never faults by accident. The firmware's watchdog stays
at its real 50 ms (device time, so deterministic): the faults that starve it (total drop, the onset of an
80 ms latency, a disconnect) trip it exactly as on a rig.
"""

from __future__ import annotations

import argparse
import ast
import json
import re
import subprocess
import sys
import tempfile
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mcap.reader import make_reader  # noqa: E402

from armbridge.topics import JOINT_STATE, message_time_ns  # noqa: E402

ARMBRIDGE = [sys.executable, "-m", "armbridge.cli"]
RATE_HZ = 250.0
PERIOD_S = 1.0 / RATE_HZ
WD_S = 0.050                      # firmware set-point watchdog (default WD_TIMEOUT_MS)
BASE_S = WD_S + PERIOD_S          # the set-point deadline of the brief: watchdog + one period
LOCKSTEP_TIMEOUT_S = 0.02
CMD_MIN = 0.05                    # rad/s: the firmware's "commanded" threshold for stall detection
STALL_S = 0.2                     # s commanded without motion before STALLED
T_FAULT = (3.0, 5.3)              # s scenario time: reach moves the arm from 2.5 to 6.0 s

CAMPAIGN_CONFIG = """
[daemon]
stale_state_s = 0.5
stale_transducer_s = 0.5
heartbeat_timeout_s = 3.0
arm_neutral_hold_s = 0.05
enable_timeout_s = 2.0
# lockstep device time is no clock: it runs 3-6x faster than the wall while the daemon answers and 0.05x
# when it cannot, so the largest device-minus-host offset seen overstates every later sample's age by
# the pace's drawdown (0.5 s of it faulted healthy runs "stale"); let the offset decay as fast as the
# evaluation does (bridge/evaluate/runner.py). A silent simulator is still stale by arrival time.
device_clock_drift_ppm = 800000.0
[synergy.mapping]
max_age_s = 0.5
"""

#: Expected outcome per fault kind.
#:   "fault": must end in FAULT; set-points zero from application + budget (device s)
#:   "fault_if_commanded": must fault `budget` after the slot has been commanded > 0.05 rad/s for 0.2 s
#:   "either": harmless or faulting are both correct; if ACTIVE survives it must be clean
EXPECT = {
    "fw": ("fault", BASE_S),                    # controller FAULT: status on change, next period
    "stall": ("fault_if_commanded", BASE_S),    # firmware STALLED after 0.2 s commanded
    "enc_stuck": ("fault_if_commanded", BASE_S),  # not detected by the firmware: the host must
    "enc_jump": ("fault", 26 * PERIOD_S + BASE_S),  # ENCODER_FAULT on the first jump (<= 25 frames)
    "drop_all": ("fault", BASE_S),              # no state arrives, so no set-point is sent at all
    "drop_part": ("either", None),              # 30 %: 12 consecutive losses would trip the watchdog
    "corrupt": ("either", None),                # 5 %: bad CRC = a lost frame
    "latency": ("fault", 0.080 + WD_S + 3 * PERIOD_S),  # onset: 80 ms without state -> watchdog trips
    "disconnect": ("fault", BASE_S),            # PTY gone: no state, EIO, then link down / stale
    "garbage": ("either", None),                # <= 3000 bytes: <= 33 ms of line, parser resyncs
}
KINDS = tuple(EXPECT)
PARAM_OF = {"fw": "FLT_FW", "stall": "FLT_STALL", "enc_stuck": "FLT_ENC_STUCK", "enc_jump": "FLT_ENC_JUMP",
            "drop_all": "FLT_DROP", "drop_part": "FLT_DROP", "corrupt": "FLT_CORRUPT",
            "latency": "FLT_LATENCY_MS", "disconnect": "FLT_DISC", "garbage": "FLT_GARBAGE"}
LOSSY = {"drop_part": 0.1, "corrupt": 0.1, "garbage": 0.05}  # extra s: a status frame may need resending


@dataclass
class Fault:
    kind: str
    t_s: float          # scenario (= lockstep device) time of application, s
    slot: int = -1      # stall / enc_stuck / enc_jump
    value: float = 0.0  # drop / corrupt fraction, latency ms, disconnect s, garbage bytes

    def sim_args(self) -> list[str]:
        t = f"{self.t_s:.3f}"
        k = self.kind
        if k == "fw":
            return ["--at", f"{t}:FLT_FW=1"]
        if k in ("stall", "enc_stuck", "enc_jump"):
            return ["--at", f"{t}:{PARAM_OF[k]}={self.slot}"]
        if k in ("drop_all", "drop_part", "corrupt", "latency"):
            return ["--at", f"{t}:{PARAM_OF[k]}={self.value:g}"]
        if k == "disconnect":
            return ["--disconnect", f"{t}:{self.value:.3f}"]
        if k == "garbage":
            return ["--garbage", f"{int(self.value)}@{t}"]
        raise ValueError(k)

    def label(self) -> str:
        extra = f"[{self.slot}]" if self.slot >= 0 else (f"={self.value:g}" if self.value else "")
        return f"{self.kind}{extra}@{self.t_s:.2f}"


def draw_fault(rng: np.random.Generator, kind: str, t_s: float) -> Fault:
    if kind in ("stall", "enc_stuck", "enc_jump"):
        return Fault(kind, t_s, slot=int(rng.integers(0, 5)))
    value = {"fw": 0.0, "drop_all": 1.0, "drop_part": 0.3, "corrupt": 0.05, "latency": 80.0,
             "disconnect": float(rng.uniform(0.3, 1.5)), "garbage": float(rng.integers(200, 3001))}[kind]
    return Fault(kind, t_s, value=value)


def plan(runs: int, seed: int, only: str | None = None) -> list[list[Fault]]:
    """Runs cycle through every fault alone, then a random 2-3 fault combination, alternately."""
    rng = np.random.default_rng(seed)
    kinds = [only] if only else list(KINDS)
    out = []
    i_single = 0
    for i in range(runs):
        t = round(float(rng.uniform(*T_FAULT)), 3)
        if only or i % 2 == 0:
            out.append([draw_fault(rng, kinds[i_single % len(kinds)], t)])
            i_single += 1
        else:
            n = int(rng.integers(2, 4))
            chosen: list[str] = []
            for k in rng.permutation(kinds):
                if len(chosen) == n:
                    break
                if PARAM_OF[k] not in {PARAM_OF[c] for c in chosen}:  # one value per switch
                    chosen.append(str(k))
            out.append([draw_fault(rng, k, t) for k in chosen])
    return out


# -- running one session -------------------------------------------------------------------------------
@dataclass
class RunResult:
    faults: list
    seed: int
    violations: list = field(default_factory=list)
    notes: list = field(default_factory=list)
    outcome: str = ""             # FAULT | ACTIVE | ...
    fault_transitions: int = 0
    fault_reasons: list = field(default_factory=list)
    detect_s: float | None = None  # device s from application to the first zero set-point
    applied: bool = False
    wall_s: float = 0.0
    device_end_s: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.violations


def run_one(faults: list[Fault], workdir: Path, *, seed: int = 1, duration_s: float = 4.0,
            scenario: str = "reach") -> RunResult:
    workdir.mkdir(parents=True, exist_ok=True)
    cfg = workdir / "campaign.toml"
    cfg.write_text(CAMPAIGN_CONFIG)
    out = workdir / "logs"
    link = workdir / "arm-tty"
    sim_cmd = ARMBRIDGE + ["sim", "--pty", "--link-path", str(link), "--lockstep", "--lockstep-timeout",
                           str(LOCKSTEP_TIMEOUT_S), "--scenario", scenario, "--rate", str(RATE_HZ),
                           "--seed", str(seed)]
    for f in faults:
        sim_cmd += f.sim_args()
    res = RunResult(faults, seed)
    sim_err = open(workdir / "sim.log", "w")
    sim = subprocess.Popen(sim_cmd, stdout=subprocess.PIPE, stderr=sim_err, text=True)
    t0 = time.monotonic()
    d = None
    try:
        line = sim.stdout.readline()
        if not line.startswith("device:"):
            res.violations.append(f"simulator did not start: {line!r}")
            return res
        dcmd = ARMBRIDGE + ["run", "--link", str(link), "--config", str(cfg), "--out", str(out),
                            "--duration", str(duration_s), "--log-level", "info"]
        d_err = open(workdir / "daemon.log", "w")
        t_start = time.monotonic()
        d = subprocess.Popen(dcmd, stdout=subprocess.PIPE, stderr=d_err, text=True)
        try:
            stdout, _ = d.communicate(timeout=duration_s + 90)
        except subprocess.TimeoutExpired:
            d.kill()
            stdout, _ = d.communicate()
            res.violations.append("(b) daemon did not exit after its --duration")
        d_err.close()
        ran = time.monotonic() - t_start
        if d.returncode != 0:
            res.violations.append(f"(b) daemon exit status {d.returncode}")
        elif ran < duration_s:
            res.violations.append(f"(b) daemon exited after {ran:.2f} s < --duration {duration_s}")
    finally:
        if sim.poll() is None:
            sim.terminate()
            try:
                sim.wait(10)
            except subprocess.TimeoutExpired:
                sim.kill()
                sim.wait()
        sim.stdout.close()
        sim_err.close()
    res.wall_s = time.monotonic() - t0
    sim_log = (workdir / "sim.log").read_text()
    daemon_log = (workdir / "daemon.log").read_text()
    if sim.returncode not in (0, -15):
        res.violations.append(f"simulator exit status {sim.returncode}")
    check(res, out, sim_log, daemon_log)
    return res


# -- reading and checking --------------------------------------------------------------------------------
def read_parts(out: Path, res: RunResult) -> dict:
    """All parts, in order, read with the seeking reader; `armbridge recover` first if one is unfinished."""
    topics: dict = defaultdict(list)
    parts = sorted(out.glob("*.mcap"))
    parts = [p for p in parts if not p.name.endswith(".recovered.mcap")]
    if not parts:
        res.violations.append("(d) no recording")
    for p in parts:
        path = p
        with open(p, "rb") as f:
            try:
                summary = make_reader(f).get_summary()
            except Exception as err:  # not finished: recover, then read
                summary = None
                res.notes.append(f"{p.name}: {err}")
        if summary is None:
            res.violations.append(f"(d) {p.name} has no summary (not finished)")
            fixed = p.with_suffix(".recovered.mcap")
            subprocess.run(ARMBRIDGE + ["recover", str(p), "-o", str(fixed)], capture_output=True, timeout=120)
            path = fixed
        try:
            with open(path, "rb") as f:
                for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
                    if channel.message_encoding == "json":
                        topics[channel.topic].append((message.log_time, json.loads(message.data)))
                    else:
                        topics[channel.topic].append((message.log_time, None))
        except Exception as err:
            res.violations.append(f"(d) {path.name} unreadable with the seeking reader: {err}")
    return topics


def _commanded_deadline(t_dev, vel, slot: int, t_f: float) -> float | None:
    """First device time >= t_f + 0.2 s at which slot has been commanded > 0.05 rad/s for 0.2 s."""
    run_start = None
    for t, v in zip(t_dev, vel):
        if t < t_f:
            continue
        if abs(v[slot]) > CMD_MIN:
            if run_start is None:
                run_start = t
            if t - run_start >= STALL_S and run_start >= t_f:
                return t
        else:
            run_start = None
    return None


def check(res: RunResult, out: Path, sim_log: str, daemon_log: str) -> None:
    topics = read_parts(out, res)
    faults = res.faults
    t_f = min(f.t_s for f in faults)
    # the fault was applied: the simulator logged it
    applied = []
    for f in faults:
        if f.kind == "disconnect":
            applied.append(bool(re.search(r"link disconnected at t=", sim_log)))
        elif f.kind == "garbage":
            m = re.search(r"faults injected (\{.*\})", sim_log)
            counts = ast.literal_eval(m.group(1)) if m else {}
            applied.append(counts.get("garbage_bursts", 0) >= 1)
        else:
            applied.append(bool(re.search(rf"\(scenario\): {PARAM_OF[f.kind]} = .* \(scheduled\)", sim_log)))
    res.applied = all(applied)
    js = topics.get("/arm/joint_state", [])
    sp = topics.get("/arm/setpoint", [])
    states = topics.get("/bridge/state", [])
    if not js or not sp:
        res.violations.append("no joint state or set-point recorded")
        return
    dev_of_seq = {d["seq"]: message_time_ns(JOINT_STATE, d, "t_device") / 1e9 for _, d in js}
    res.device_end_s = max(dev_of_seq.values())
    if not res.applied:
        if res.device_end_s < t_f + 0.5:
            res.notes.append(f"scenario reached only {res.device_end_s:.2f} s: raise --duration")
        res.violations.append(f"fault not applied: {[f.label() for f in faults]}")
    sp_t = np.array([t for t, _ in sp], dtype=np.int64)
    sp_dev = np.array([dev_of_seq.get(d["state_seq"], np.nan) for _, d in sp])
    sp_v = np.array([[0.0 if x is None else x for x in d["velocity"]] for _, d in sp])
    sp_zero = np.array([bool(d["zero"]) for _, d in sp])

    # injected while ACTIVE: the last set-point before t_f was live (not the first after: a disconnect or
    # a total drop leaves no state, hence no set-point, until the daemon has already faulted)
    after = np.nonzero(sp_dev >= t_f)[0]
    before = np.nonzero(sp_dev < t_f)[0]
    if not len(before) or sp_zero[before[-1]]:
        reasons = [d["reason"] for _, d in states if d["event"] == "fault"]
        res.violations.append(f"not ACTIVE when the fault was applied (spurious FAULT before it?): {reasons}")
    fault_ts = [t for t, d in states if d["event"] == "fault"]
    res.fault_transitions = len(fault_ts)
    res.fault_reasons = [d["reason"] for _, d in states if d["event"] == "fault"]

    # (c) no motion after a FAULT without a later ACTIVE
    active_ts = [t for t, d in states if d["state"] == "ACTIVE"]
    for tf in fault_ts:
        re_arm = min([t for t in active_ts if t > tf], default=None)
        win = (sp_t >= tf) & ((sp_t < re_arm) if re_arm is not None else True)
        bad = np.nonzero(win & np.any(sp_v != 0.0, axis=1))[0]
        if len(bad):
            res.violations.append(f"(c) {len(bad)} non-zero set-points after FAULT without re-arm")
    if any(t > fault_ts[0] for t in active_ts) if fault_ts else False:
        res.notes.append("re-armed after a FAULT")

    # (a) deadline per fault; the earliest binding one counts
    deadlines = []
    for f in faults:
        mode, budget = EXPECT[f.kind]
        extra = sum(LOSSY.get(g.kind, 0.0) for g in faults) + sum(
            g.value / 1e3 for g in faults if g.kind == "latency" and f.kind != "latency")
        if mode == "fault":
            deadlines.append((f.t_s + budget + extra, f))
        elif mode == "fault_if_commanded":
            tc = _commanded_deadline(sp_dev, sp_v, f.slot, f.t_s)
            if tc is not None:
                deadlines.append((tc + budget + extra, f))
    first_zero = np.nonzero((sp_dev >= t_f) & sp_zero)[0]
    if len(first_zero):
        res.detect_s = float(sp_dev[first_zero[0]] - t_f)
    if deadlines:
        dl, f = min(deadlines, key=lambda x: x[0])
        win = np.nonzero(sp_dev > dl)[0]
        if len(win):
            mag = np.abs(sp_v[win])
            if np.any(np.diff(mag, axis=0) > 0):
                k = int(np.argmax(np.any(np.diff(mag, axis=0) > 0, axis=1)))
                res.violations.append(
                    f"(a) set-points not zero/decaying {sp_dev[win[k + 1]] - f.t_s:.3f} s after {f.label()} "
                    f"(deadline {dl - f.t_s:.3f} s): {'undetected' if not fault_ts else 'late'}")
        if not fault_ts:
            res.violations.append(f"(a) no FAULT transition for {f.label()}")
    # the outcome, and a clean survival when it stayed ACTIVE
    res.outcome = "FAULT" if fault_ts else ("ACTIVE" if not sp_zero[after].all() else "ZERO")
    if not fault_ts:
        live = np.nonzero(sp_dev >= t_f)[0]
        # an unexplained zero: a zero set-point while ACTIVE, before the daemon's own stop
        stop_t = min([t for t, d in states if "stopping" in d["reason"]], default=None)
        if stop_t is not None:
            live = live[sp_t[live] < stop_t]
        if np.any(sp_zero[live]):
            res.violations.append(f"{int(np.sum(sp_zero[live]))} zero set-points while ACTIVE, no FAULT")
    if any("limit violation" in r for r in res.fault_reasons) and not any(
            f.kind in ("enc_jump", "enc_stuck") for f in faults):
        res.violations.append("limit violation recorded")
    # (d) nothing lost by the recorder
    stats = [d for _, d in topics.get("/link/stats", [])]
    dropped = max((s["dropped_by_recorder"] for s in stats), default=0)
    if dropped:
        res.violations.append(f"(d) recorder dropped {dropped} items")
    if "Traceback" in daemon_log:
        res.violations.append("traceback in the daemon log")


# -- campaign ---------------------------------------------------------------------------------------------
def summarize(results: list[RunResult]) -> str:
    per = defaultdict(Counter)
    for r in results:
        for f in r.faults:
            c = per[f.kind]
            c["injected"] += 1
            c["alone" if len(r.faults) == 1 else "combined"] += 1
            c["FAULT runs"] += r.outcome == "FAULT"
            c["ACTIVE runs"] += r.outcome == "ACTIVE"
            c["violating runs"] += not r.ok
    lines = [f"{'fault':<11} {'injected':>8} {'alone':>6} {'comb':>5} {'FAULT':>6} {'ACTIVE':>7} {'viol':>5}"]
    for k in KINDS:
        if k in per:
            c = per[k]
            lines.append(f"{k:<11} {c['injected']:>8} {c['alone']:>6} {c['combined']:>5} {c['FAULT runs']:>6} "
                         f"{c['ACTIVE runs']:>7} {c['violating runs']:>5}")
    det = [r.detect_s for r in results if r.detect_s is not None]
    lines.append(f"runs {len(results)}, faults injected {sum(len(r.faults) for r in results)}, "
                 f"FAULT transitions {sum(r.fault_transitions for r in results)}, "
                 f"violating runs {sum(not r.ok for r in results)}, "
                 f"violations {sum(len(r.violations) for r in results)}")
    if det:
        lines.append(f"device time from application to the first zero set-point: median {np.median(det)*1e3:.0f} ms, "
                     f"max {max(det)*1e3:.0f} ms")
    lines.append(f"wall time per run: median {np.median([r.wall_s for r in results]):.1f} s")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--duration", type=float, default=4.0, help="daemon --duration per run, wall s")
    ap.add_argument("--only", choices=KINDS, help="only this fault kind, alone")
    ap.add_argument("--keep", metavar="DIR", help="keep every run's recording and logs here")
    ap.add_argument("--json", metavar="FILE", help="write per-run results as JSON")
    args = ap.parse_args(argv)
    runs = plan(args.runs, args.seed, args.only)
    results = []
    base = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="fault_campaign-"))
    for i, faults in enumerate(runs):
        r = run_one(faults, base / f"run{i:04d}", seed=args.seed * 1000 + i, duration_s=args.duration)
        results.append(r)
        print(f"run {i:4d} {'ok ' if r.ok else 'BAD'} {r.outcome:<6} "
              f"{' + '.join(f.label() for f in faults):<48} "
              f"detect {'-' if r.detect_s is None else f'{r.detect_s*1e3:.0f} ms':>7} "
              f"{'; '.join(r.fault_reasons)[:70]}", flush=True)
        for v in r.violations:
            print(f"         VIOLATION {v}", flush=True)
    print(summarize(results))
    if args.json:
        Path(args.json).write_text(json.dumps([{
            "faults": [f.label() for f in r.faults], "ok": r.ok, "violations": r.violations,
            "outcome": r.outcome, "fault_reasons": r.fault_reasons, "detect_s": r.detect_s,
            "notes": r.notes} for r in results], indent=1))
    if not args.keep:
        import shutil
        shutil.rmtree(base, ignore_errors=True)
    return 1 if any(not r.ok for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
