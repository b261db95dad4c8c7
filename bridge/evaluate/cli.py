"""`armbridge evaluate`: the simulated patient doing standard tasks under each control scheme.

    armbridge evaluate [--scheme synergy,sequential,c0] [--task tac,feeding,fitts] [--trials N] [--seed S]
                       [--jobs J] [--out DIR] [--config FILE] [--json] [--report OUT.md]
                       [--plant builtin|mujoco] [--scene]

For every scheme x task, N trials: the real daemon against the simulator with the simulated patient
(armbridge.firmware_sim.patient), in lockstep, one MCAP recording per trial in DIR (default
logs/evaluate-<UTC>/); per-trial and aggregate figures computed from those recordings
(armbridge.evaluate.metrics; `armbridge analyze` on a trial's recording prints the same). docs/evaluation.md
has the model, the schemes, the tasks and every formula.

Exit 0 every trial ran (a failed target is a result), 1 a trial could not run (the simulator or the
daemon failed, or its recording could not be read), 2 bad arguments, an unusable output folder or config.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from armbridge.firmware_sim.patient import SCHEMES, TASKS


def _list(value: str, allowed: tuple, what: str) -> list[str]:
    items = [v.strip() for v in value.split(",") if v.strip()]
    bad = [v for v in items if v not in allowed]
    if bad or not items:
        raise argparse.ArgumentTypeError(f"unknown {what} {', '.join(bad) or '(none)'} (choose from {', '.join(allowed)})")
    return list(dict.fromkeys(items))


def _f(x, fmt=".2f"):
    return "-" if x is None else format(x, fmt)


def trial_line(r: dict) -> str:
    if r.get("error"):
        return f"{r['trial_id']:<24} ERROR {r['error']}"
    return (f"{r['trial_id']:<24} {'ok  ' if r.get('completed') else 'fail'} t={_f(r.get('completion_time_s'))}s "
            f"eff={_f(r.get('path_efficiency'))} over={r.get('overshoots', '-')} "
            f"tp={_f(r.get('throughput_bps'))}bit/s dir={_f(r.get('direction_error_deg'), '.1f')}deg "
            f"tilt={_f(r.get('max_tilt_deg'), '.1f')}deg sw={r.get('selector_switches', '-')} "
            f"travel={_f(r.get('joint_travel_rad'))}rad" + (f" FAULT {'; '.join(r['faults'])}" if r.get("faults") else ""))


COLUMNS = (("trials", "trials", "d"), ("completion_rate", "done", ".0%"), ("completion_time_s", "time s", ".2f"),
           ("path_efficiency", "path eff", ".2f"), ("overshoots", "overshoots", ".2f"),
           ("throughput_bps", "bit/s", ".2f"), ("direction_error_deg", "dir err deg", ".1f"),
           ("max_tilt_deg", "max tilt deg", ".1f"), ("spill_rate", "spilled", ".0%"),
           ("selector_switches", "switches", ".0f"), ("joint_travel_rad", "travel rad", ".2f"))


def aggregate_table(agg: dict) -> list[str]:
    """The aggregate as a Markdown table (medians; see docs/evaluation.md)."""
    head = ["task", "scheme"] + [c[1] for c in COLUMNS] + ["time per type s"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for task, by in agg.items():
        for scheme, a in by.items():
            cells = [task, scheme] + [_f(a.get(k), fmt) for k, _, fmt in COLUMNS]
            cells.append(", ".join(f"{k} {v:.1f}" for k, v in sorted(a["time_per_type_s"].items())))
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def ratio_table(agg: dict) -> list[str]:
    """Synergy against each other scheme per task: the ratio of median completion times and throughputs."""
    lines = ["| task | vs | completion time synergy / other | throughput synergy / other | completion rate synergy, other |",
             "|---|---|---|---|---|"]
    for task, by in agg.items():
        s = by.get("synergy")
        if not s:
            continue
        for other, o in by.items():
            if other == "synergy":
                continue
            tr = (s["completion_time_s"] / o["completion_time_s"]) if s["completion_time_s"] and o["completion_time_s"] \
                else None
            tp = (s["throughput_bps"] / o["throughput_bps"]) if s["throughput_bps"] and o["throughput_bps"] else None
            lines.append(f"| {task} | {other} | {_f(tr)} | {_f(tp)} | {_f(s['completion_rate'], '.0%')}, "
                         f"{_f(o['completion_rate'], '.0%')} |")
    return lines


def cli(argv: list[str], prog: str = "armbridge evaluate") -> int:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scheme", type=lambda v: _list(v, SCHEMES, "scheme"), default=list(SCHEMES),
                    help="comma-separated schemes (default: all)")
    ap.add_argument("--task", type=lambda v: _list(v, TASKS, "task"), default=list(TASKS),
                    help="comma-separated tasks (default: all)")
    ap.add_argument("--trials", type=int, default=10, help="trials per scheme and task (default 10)")
    ap.add_argument("--seed", type=int, default=1, help="base seed of the patients (trial i: seed*1000 + i)")
    ap.add_argument("--jobs", type=int, default=1, help="trials run in parallel (default 1)")
    ap.add_argument("--out", metavar="DIR", help="folder for the recordings (default logs/evaluate-<UTC>)")
    ap.add_argument("--config", metavar="FILE", help="daemon config to start from (default: built-in)")
    ap.add_argument("--json", action="store_true", help="one JSON object on stdout: trials and aggregate")
    ap.add_argument("--report", metavar="OUT.md", help="a Markdown report with plots beside it")
    ap.add_argument("--rate", type=float, default=None, metavar="HZ", help="joint-state rate (default 100)")
    from armbridge.firmware_sim.controller import PLANTS

    ap.add_argument("--plant", choices=PLANTS, default="builtin",
                    help="the simulator's plant (armbridge sim --plant; mujoco needs the armbridge[mujoco] extra)")
    ap.add_argument("--scene", action="store_true",
                    help="with --plant mujoco: the simulator's table, cup in the hand, mouth and targets, recorded as "
                         "/scene (foxglove.SceneUpdate) and the cup's tilt as /scene/cup")
    args = ap.parse_args(argv)
    from armbridge.evaluate.runner import RATE_HZ, TrialJob, eval_config, run_trials

    bad = []
    if args.trials < 1:
        bad.append(f"--trials must be >= 1 (got {args.trials})")
    if args.jobs < 1:
        bad.append(f"--jobs must be >= 1 (got {args.jobs})")
    rate = args.rate or RATE_HZ
    if not 10.0 <= rate <= 1000.0:
        bad.append(f"--rate must be within 10..1000 Hz (got {rate:g})")
    if args.scene and args.plant != "mujoco":
        bad.append("--scene needs --plant mujoco")
    if args.plant == "mujoco":
        try:
            import mujoco  # noqa: F401 - the optional extra, said here rather than in every trial
        except ImportError:
            bad.append("--plant mujoco needs the mujoco package: pip install 'armbridge[mujoco]'")
    if args.report and not Path(args.report).resolve().parent.is_dir():
        bad.append(f"--report {args.report}: its folder does not exist")
    try:
        for s in args.scheme:
            eval_config(s, args.config)
    except Exception as err:  # ConfigError, a missing or unreadable file
        bad.append(f"--config: {err}")
    out = Path(args.out or Path("logs") / time.strftime("evaluate-%Y%m%dT%H%M%SZ", time.gmtime()))
    try:
        out.mkdir(parents=True, exist_ok=True)
        if not os.access(out, os.W_OK):
            raise OSError("not writable")
    except OSError as err:
        bad.append(f"--out {out}: {err.strerror if hasattr(err, 'strerror') and err.strerror else err}")
    if bad:
        for m in bad:
            print(f"{prog}: error: {m}", file=sys.stderr)
        return 2
    jobs = [TrialJob(task, scheme, i, args.seed * 1000 + i)
            for task in args.task for scheme in args.scheme for i in range(args.trials)]
    t0 = time.monotonic()

    def progress(k, n, r):
        el = time.monotonic() - t0
        line = f"[{k}/{n}] {el:6.1f} s  " + trial_line(r)
        print(line, file=sys.stderr, flush=True)

    print(f"{prog}: {len(jobs)} trials ({', '.join(args.scheme)} x {', '.join(args.task)} x {args.trials}), "
          f"{args.jobs} job(s), recordings in {out}", file=sys.stderr, flush=True)
    results = run_trials(jobs, out, n_jobs=args.jobs, config_path=args.config, rate_hz=rate, progress=progress,
                         plant=args.plant, scene=args.scene)
    wall = time.monotonic() - t0
    from armbridge.evaluate.metrics import aggregate
    agg = aggregate(results)
    errors = [r for r in results if r.get("error")]
    summary = {"wall_s": wall, "trials": len(jobs), "jobs": args.jobs, "rate_hz": rate, "seed": args.seed,
               "out": str(out), "errors": len(errors) + len(jobs) - len(results),
               # trials re-run because a loaded host stalled them (armbridge.evaluate.runner.STALE_FAULTS)
               "stall_retries": sum(r.get("stall_retries", 0) for r in results)}
    if args.json:
        print(json.dumps({"summary": summary, "aggregate": agg, "trials": results}, default=float))
    else:
        print(f"\n{len(results)} trials in {wall:.1f} s wall ({args.jobs} job(s), {rate:g} Hz lockstep, "
              f"{summary['stall_retries']} re-run after a host stall)")
        print("\n".join(aggregate_table(agg)))
        print()
        print("\n".join(ratio_table(agg)))
    if args.report:
        from armbridge.evaluate.report import write_report
        try:
            write_report(Path(args.report), results, agg, summary, argv)
        except OSError as err:
            print(f"{prog}: error: cannot write the report {args.report}: {err.strerror or err}", file=sys.stderr)
            return 2
    return 1 if summary["errors"] else 0
