"""The evaluation's Markdown report: the command, the aggregate and ratio tables, and plots (wrist paths
per scheme and task, time per target, the Fitts regression), each PNG beside the report."""

from __future__ import annotations

import shlex
from pathlib import Path

import numpy as np

from armbridge.offline.analysis import _save  # the same figure finish as analyze's report

COLOURS = {"synergy": "tab:blue", "sequential": "tab:orange", "c0": "tab:green"}


def _wrist_paths(results: list[dict], limit: int = 12) -> dict:
    """{(task, scheme): [wrist path (n, 3)]} of the first `limit` trials of each, from their recordings."""
    from armbridge import topics
    from armbridge.offline.recording import load_session
    from armbridge.synergy.geometry import wrist_position

    paths: dict = {}
    for r in results:
        key = (r["task"], r["scheme"])
        if not r.get("recording") or len(paths.get(key, [])) >= limit:
            continue
        s = load_session(r["recording"], topics=(topics.JOINT_STATE,))
        js = s.topics.get(topics.JOINT_STATE)
        if js is not None and len(js["log_time_ns"]):
            paths.setdefault(key, []).append(wrist_position(np.asarray(js["position"], float)[:, :5]))
    return paths


def make_plots(results: list[dict], agg: dict, out_dir: Path, stem: str) -> dict[str, str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files: dict[str, str] = {}
    tasks = list(agg)
    paths = _wrist_paths(results)
    if paths:
        schemes = sorted({s for _, s in paths})
        fig, axs = plt.subplots(len(tasks), len(schemes), figsize=(4 * len(schemes), 3.6 * len(tasks)), squeeze=False)
        for i, task in enumerate(tasks):
            for j, scheme in enumerate(schemes):
                ax = axs[i][j]
                for p in paths.get((task, scheme), []):
                    ax.plot(p[:, 1], p[:, 2], lw=0.8, color=COLOURS.get(scheme))
                    ax.plot(p[-1, 1], p[-1, 2], "k.", ms=3)
                ax.set_title(f"{task}: {scheme}"), ax.set_xlabel("y (m, medial +)"), ax.set_ylabel("z (m, up +)")
                ax.set_aspect("equal", adjustable="datalim"), ax.grid(True)
        fig.suptitle("wrist paths (front view, FK of the recorded q)")
        files["paths"] = _save(fig, out_dir / f"{stem}-paths.png", plt)
    fig, axs = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 3.6), squeeze=False)
    for i, task in enumerate(tasks):
        ax = axs[0][i]
        schemes = list(agg[task])
        data = [[m["completion_time_s"] for r in results if r["task"] == task and r["scheme"] == s
                 for m in (r.get("targets") or [])[1 if task == "fitts" else 0:] if m["acquired"]] for s in schemes]
        if any(data):
            ax.boxplot([d or [np.nan] for d in data])
            ax.set_xticks(range(1, len(schemes) + 1), schemes)
        ax.set_title(f"{task}: time per acquired target"), ax.set_ylabel("s"), ax.grid(True, axis="y")
    files["times"] = _save(fig, out_dir / f"{stem}-times.png", plt)
    if "fitts" in agg:
        fig, ax = plt.subplots(figsize=(6, 4))
        for scheme, a in agg["fitts"].items():
            moves = [m for r in results if r["task"] == "fitts" and r["scheme"] == scheme
                     for m in (r.get("targets") or [])[1:] if m["acquired"]]
            x = np.array([m["id_bits"] for m in moves])
            y = np.array([m["completion_time_s"] for m in moves])
            ax.plot(x, y, ".", color=COLOURS.get(scheme), alpha=0.5, label=scheme)
            f = a.get("fitts") or {}
            if f.get("slope_s_per_bit") is not None:
                xs = np.linspace(x.min(), x.max(), 2)
                ax.plot(xs, f["intercept_s"] + f["slope_s_per_bit"] * xs, color=COLOURS.get(scheme),
                        label=f"{scheme}: MT = {f['intercept_s']:.2f} + {f['slope_s_per_bit']:.2f} ID (r2 {f['r2']:.2f})")
        ax.set_xlabel("ID = log2(D/W + 1) (bits)"), ax.set_ylabel("movement time (s)"), ax.grid(True)
        ax.legend(fontsize=7), ax.set_title("Fitts regression")
        files["fitts"] = _save(fig, out_dir / f"{stem}-fitts.png", plt)
    return files


def write_report(path: Path, results: list[dict], agg: dict, summary: dict, argv: list[str]) -> None:
    from armbridge.evaluate.cli import aggregate_table, ratio_table, trial_line

    out_dir = path.resolve().parent
    files = make_plots(results, agg, out_dir, path.stem)
    md = ["# armbridge evaluation", "",
          f"`armbridge evaluate {shlex.join(argv)}`: {summary['trials']} trials in {summary['wall_s']:.0f} s wall, "
          f"{summary['jobs']} job(s), {summary['rate_hz']:g} Hz lockstep, {summary.get('stall_retries', 0)} re-run "
          f"after a host stall; recordings in `{summary['out']}`. "
          "Medians over trials (completion time: over completed trials); docs/evaluation.md defines every column.",
          "", *aggregate_table(agg), "", *ratio_table(agg), ""]
    for name, f in files.items():
        md += [f"![{name}]({Path(f).name})", ""]
    md += ["## Trials", "", "```", *[trial_line(r) for r in results], "```", ""]
    path.write_text("\n".join(md), encoding="utf-8")
