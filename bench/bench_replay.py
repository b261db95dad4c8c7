"""Replay throughput: the batch path against a per-tick loop over the same recorded inputs.

    .venv/bin/python bench/bench_replay.py [FILE.mcap] [--repeat 20] [--reps 5]

Without FILE it records one `armbridge demo` session first (~20 s). The recorded ticks' inputs are
reconstructed once (armbridge.offline.replay.reconstruct_ticks), tiled `--repeat` times, and run through
(a) `step_batch` in one call and (b) a Python loop of `step`, in the same run; both results are
checked to be bit-identical. Also timed: the whole `armbridge replay` path (load + decode + batch +
compare) on the file itself.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from armbridge import synergy as syn  # noqa: E402
from armbridge.offline.replay import replay  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("file", nargs="?")
    ap.add_argument("--repeat", type=int, default=20, help="tile the recorded ticks this many times")
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args()
    tmp = None
    path = args.file
    if path is None:
        tmp = tempfile.TemporaryDirectory()
        subprocess.run([sys.executable, "-m", "armbridge.cli", "demo", "--out", tmp.name], check=True,
                       stdout=subprocess.DEVNULL)
        path = str(next(Path(tmp.name).glob("*.mcap")))
    syn.warmup()
    t0 = time.perf_counter()
    res, session, config, ticks = replay(path)
    full_s = time.perf_counter() - t0
    print(f"armbridge replay {Path(path).name}: {res.compared} ticks in {full_s:.2f} s "
          f"({res.compared / full_s:,.0f} ticks/s end to end), identical={res.identical}")

    sp = session.topics["/arm/setpoint"]
    batch = {k: np.tile(v, (args.repeat,) + (1,) * (np.ndim(v) - 1)) for k, v in ticks.batch.items()}
    batch["active"] = np.tile(~np.asarray(sp["zero"], dtype=bool)[: len(ticks.state_seq)], args.repeat)
    n = len(batch["dt_s"])
    cfg = config.synergy
    t_batch, t_loop = [], []
    for _ in range(args.reps):
        t0 = time.perf_counter()
        outs, _ = syn.step_batch(cfg, syn.SynergyState.initial(), batch)
        t_batch.append(time.perf_counter() - t0)
    loop_n = min(n, 50_000)
    inputs = [syn.SynergyInputs(dt_s=float(batch["dt_s"][i]), q_measured=tuple(batch["q_measured"][i].tolist()),
                                qdot_measured=tuple(batch["qdot_measured"][i].tolist()),
                                s4_measured=float(batch["s4_measured"][i]),
                                raw_channels=tuple(batch["raw_channels"][i].tolist()),
                                sample_age_s=float(batch["sample_age_s"][i]), selector=int(batch["selector"][i]),
                                active=bool(batch["active"][i])) for i in range(loop_n)]
    for _ in range(max(1, args.reps // 2)):
        st = syn.SynergyState.initial()
        cmds = []
        t0 = time.perf_counter()
        for inp in inputs:
            out, st = syn.step(cfg, st, inp)
            cmds.append(out.qdot_cmd)
        t_loop.append(time.perf_counter() - t0)
    same = np.array_equal(np.asarray(cmds), outs["qdot_cmd"][:loop_n])
    b = n / statistics.median(t_batch)
    lp = loop_n / statistics.median(t_loop)
    print(f"batch step_batch over {n:,} ticks: median {statistics.median(t_batch):.3f} s -> {b:,.0f} ticks/s")
    print(f"per-tick loop of step over {loop_n:,} ticks: median {statistics.median(t_loop):.3f} s -> {lp:,.0f} ticks/s")
    print(f"batch / loop: {b / lp:.1f}x; loop and batch bit-identical: {same}")
    print(f"one hour at 1 kHz (3.6 M ticks): batch {3.6e6 / b:.1f} s, loop {3.6e6 / lp:.0f} s")
    if tmp:
        tmp.cleanup()
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
