"""Benchmark of the synergy level: per-tick step, batch throughput, closed-form C0 vs a generic solve.

    .venv/bin/python bench/bench_synergy.py [--ticks N] [--calls N]

Targets: step <= 20 µs median; closed-form C0 >= 20x faster than the generic solve (numeric Jacobian
of the wrist position by central differences of the rotation-chain FK + numpy.linalg.pinv; and, when
installed, roboticstoolbox-python's jacob0 + pinv); batch >= 2 M ticks/s.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time

import numpy as np

from armbridge.synergy import (
    ArmGeometry, SynergyConfig, SynergyInputs, SynergyState, c0, frames, step, step_batch,
    step_batch_raw, warmup,
)
from armbridge.synergy.converters import c0_scalar

GEO = ArmGeometry()


def _median_us(fn, calls: int) -> float:
    t = []
    for _ in range(calls):
        t0 = time.perf_counter_ns()
        fn()
        t.append(time.perf_counter_ns() - t0)
    return statistics.median(t) / 1e3


def generic_rates(q, v_w, phi, theta, h=1e-6):
    """The generic way: central-difference Jacobian of the FK wrist over (gamma_s, beta_s, gamma_e), pinv.

    Vectorised over leading axes of q. FK composes the chain's rotations (geometry.frames).
    """
    q = np.asarray(q, dtype=float)
    cols = []
    for j in (0, 1, 3):
        dq = np.zeros(5)
        dq[j] = h
        wp = frames(q + dq, GEO)[0][..., 5, :]
        wm = frames(q - dq, GEO)[0][..., 5, :]
        cols.append((wp - wm) / (2 * h))
    jac = np.stack(cols, -1)                                     # (..., 3, 3)
    v = np.asarray(v_w, dtype=float)[..., None] * np.stack([np.cos(phi) * np.cos(theta), np.sin(phi) * np.cos(theta), -np.sin(theta)], -1)
    return (np.linalg.pinv(jac) @ v[..., None])[..., 0]


def rtb_solver():
    """roboticstoolbox-python's ETS jacob0 + pinv, or None if it is not installed."""
    try:
        import roboticstoolbox as rtb
    except Exception:  # noqa: BLE001 - optional
        return None
    et = rtb.ET
    a, l = GEO.a, GEO.l
    # joints: gamma_s, beta_s, alpha_s, S4, gamma_e (S4 = -gamma_e/2 enters by the chain rule)
    ets = et.Rz() * et.tx(a) * et.Ry() * et.tx(a) * et.Rx() * et.tx(a) * et.Rz() * et.tx(l) * et.Rz() * et.tx(l)

    def solve(q, v_w, phi, theta):
        qq = np.array([q[0], q[1], q[2], -q[3] / 2, q[3]])
        jv = ets.jacob0(qq)[:3]
        jac = np.column_stack([jv[:, 0], jv[:, 1], jv[:, 4] - 0.5 * jv[:, 3]])
        v = v_w * np.array([math.cos(phi) * math.cos(theta), math.sin(phi) * math.cos(theta), -math.sin(theta)])
        return np.linalg.pinv(jac) @ v
    return solve


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=1_000_000, help="batch length (default 1e6)")
    ap.add_argument("--calls", type=int, default=20_000, help="per-call samples for medians")
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    warmup()
    print(f"warmup (compile or load numba cache): {time.perf_counter() - t0:.2f} s")

    cfg = SynergyConfig.default()
    st = SynergyState.initial()
    inp = SynergyInputs(dt_s=0.001, q_measured=(0.1, -0.3, 0.4, 1.6, 0.2), raw_channels=(41000, 36000, 30000,
                        32768), sample_age_s=0.001, selector=1, active=True)
    box = [st]

    def one():
        _, box[0] = step(cfg, box[0], inp)
    step_us = _median_us(one, args.calls)
    print(f"step (per tick, dataclasses in/out):  median {step_us:7.2f} µs   target <= 20 µs  "
          f"{'OK' if step_us <= 20 else 'MISSED'}")

    # batch: a recorded-looking session, prepacked rows (the replay path) and with packing
    n = args.ticks
    rng = np.random.default_rng(0)
    t = np.arange(n) * 0.001
    u = np.stack([0.5 + 0.5 * np.sin(0.7 * t), 0.4 * np.cos(0.5 * t), 0.3 * np.sin(0.3 * t)], 1)
    raw = np.column_stack([32768 + u * 16384 + rng.normal(0, 30, u.shape), np.full(n, 32768.0)])
    q = np.tile([0.1, -0.3, 0.4, 1.6, 0.2], (n, 1)) + 0.2 * np.sin(t)[:, None]
    batch = {"dt_s": np.full(n, 0.001), "q_measured": q, "raw_channels": raw, "sample_age_s": np.full(n, 0.001),
             "selector": np.repeat([1, 2, 3, 1], n // 4 + 1)[:n], "active": np.ones(n, bool)}
    from armbridge.synergy.step import pack_batch
    rows = pack_batch(batch)
    step_batch_raw(cfg, SynergyState.initial(), rows[:1000])
    # 5 runs on a shared machine: best (least disturbed) and median; each run allocates its output
    runs = [_time(lambda: step_batch_raw(cfg, SynergyState.initial(), rows)) for _ in range(5)]
    kern, kern_med = n / min(runs), n / statistics.median(runs)
    full = n / statistics.median(_time(lambda: step_batch(cfg, SynergyState.initial(), batch)) for _ in range(3))
    try:
        load = f"{os.getloadavg()[0]:.1f}"
    except OSError:
        load = "?"
    print(f"batch kernel ({n} ticks, packed rows): best {kern / 1e6:5.2f} M ticks/s, median "
          f"{kern_med / 1e6:5.2f} M ticks/s  target >= 2 M/s  {'OK' if kern >= 2e6 else 'MISSED'}  "
          f"(load average {load} on {os.cpu_count()} cores)")
    print(f"batch incl. pack/unpack to named arrays: {full / 1e6:5.2f} M ticks/s")

    # closed-form C0 vs generic numeric Jacobian + pinv (same problem, same answer)
    m = 20_000
    qs = np.column_stack([rng.uniform(-1, 1, m), rng.uniform(-0.8, 0.8, m), rng.uniform(-2, 2, m),
                          rng.uniform(0.5, 2.8, m), rng.uniform(-1, 1, m)])
    vw, ph, th = rng.uniform(0.01, 0.15, m), rng.uniform(-1.5, 1.5, m), rng.uniform(-1.4, 1.4, m)
    ref = c0(qs, vw, ph, th, GEO)
    gen = generic_rates(qs, vw, ph, th)
    err = np.max(np.abs(gen - ref) / (np.abs(ref) + 1e-3))
    print(f"agreement closed form vs generic: max rel err {err:.1e}")
    c0(qs, vw, ph, th, GEO)
    cf_vec = min(_time(lambda: c0(qs, vw, ph, th, GEO)) for _ in range(5)) / m * 1e9
    gen_vec = min(_time(lambda: generic_rates(qs, vw, ph, th)) for _ in range(3)) / m * 1e9
    print(f"vectorised over {m}: closed-form c0 {cf_vec:8.1f} ns/sample, generic numpy FD-Jacobian+pinv "
          f"{gen_vec:8.1f} ns/sample, ratio {gen_vec / cf_vec:7.1f}x  target >= 20x "
          f"{'OK' if gen_vec / cf_vec >= 20 else 'MISSED'}")
    q1 = qs[0]
    a, l = GEO.a, GEO.l
    cf_one = _median_us(lambda: c0_scalar(q1[0], q1[1], q1[3], 0.1, 0.3, 0.2, a, l), args.calls)
    cf_pub = _median_us(lambda: c0(q1, 0.1, 0.3, 0.2, GEO), args.calls // 4)
    gen_one = _median_us(lambda: generic_rates(q1, 0.1, 0.3, 0.2), args.calls // 10)
    print(f"single sample: c0 kernel {cf_one:6.2f} µs (public c0() wrapper {cf_pub:6.2f} µs), generic numpy "
          f"{gen_one:7.2f} µs, ratio {gen_one / cf_one:7.1f}x (wrapper {gen_one / cf_pub:5.1f}x)")
    solve = rtb_solver()
    if solve is None:
        print("roboticstoolbox-python not installed: the numpy numeric Jacobian is the generic baseline")
    else:
        np.testing.assert_allclose(solve(q1, 0.1, 0.3, 0.2), c0(q1, 0.1, 0.3, 0.2, GEO), rtol=1e-6, atol=1e-9)
        rtb_one = _median_us(lambda: solve(q1, 0.1, 0.3, 0.2), args.calls // 10)
        print(f"single sample: roboticstoolbox ETS.jacob0 + pinv {rtb_one:7.2f} µs, ratio vs c0 kernel "
              f"{rtb_one / cf_one:7.1f}x (vs wrapper {rtb_one / cf_pub:5.1f}x)")
    return 0


def _time(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


if __name__ == "__main__":
    sys.exit(main())
