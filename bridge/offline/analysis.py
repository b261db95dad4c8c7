"""Per-session figures of a recording (`armbridge analyze`), plots and a Markdown report.

    from armbridge.offline.recording import load_session
    from armbridge.offline.analysis import analyze
    figures = analyze(load_session("logs/x.mcap", topics=ANALYSIS_TOPICS))

`analyze` is pure and vectorised over the loaded columns; every figure, its definition and unit is in
docs/analysis.md. The CLI runs one process per file (--jobs), prints text (default) or JSON Lines
(--json, one object per file), and writes a report with PNG plots (--report OUT.md).

Exit status: 0 all files read cleanly; 1 some file was truncated/corrupt (its readable part is analysed
and printed, the damage is named on stderr and in the output's "read_errors"); 2 bad arguments (a
missing or non-MCAP file, an unwritable report path) — nothing is analysed then.
"""

from __future__ import annotations

import argparse
import json
import logging
from types import SimpleNamespace
import math
import os
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from armbridge.offline import loop_timing
from armbridge.offline.recording import MAGIC, RecordingError, Session, load_session
from armbridge import topics
from armbridge.topics import normalize_times
from armbridge.drivers.names import MovementType

log = logging.getLogger(__name__)

#: The topics analysis needs: typed ones, and the arm link's raw frames (the loop as the controller saw
#: it, armbridge.offline.loop_timing); the other links' raw frames are skipped.
ANALYSIS_TOPICS = (topics.JOINT_STATE, topics.SETPOINT, topics.PATIENT_SIGNALS, topics.SYNERGY_STATUS,
                   topics.BRIDGE_STATE, topics.BRIDGE_TIMING, topics.LINK_STATS,
                   topics.raw_topic("arm", "rx"), topics.raw_topic("arm", "tx"))
DEFAULT_BAUD = 921600  # the floor's line rate when neither --baud nor the recorded [links] arm URL says
#: The fields analysis reads (load_session decodes only these; the other topics are read whole).
ANALYSIS_FIELDS = {
    # t_device: the time object; t_device_ns: the integer of recordings made before it (topics.TIME_FIELDS)
    topics.JOINT_STATE: ["seq", "t_device", "t_device_ns", "position", "velocity", "s4_velocity"],
    topics.SETPOINT: ["state_seq", "velocity", "zero"],
    topics.PATIENT_SIGNALS: ["u", "v_w", "phi", "theta"],
    topics.SYNERGY_STATUS: ["mode", "limit"],
    topics.BRIDGE_TIMING: ["latency_ns", "late"],
}
SLOTS = ("S1", "S2", "S3", "E", "W", "S4")
Q_NAMES = ("gamma_s", "beta_s", "alpha_s", "gamma_e", "gamma_w")
LINK_COUNTERS = ("bytes_in", "bytes_out", "frames_in", "frames_out", "crc_errors", "seq_gaps",
                 "signature_rejects", "reconnects", "dropped_by_recorder")
HIST_BIN_US = 50.0
HIST_MAX_US = 5000.0
DEFAULT_SPEED_THRESHOLD = 0.01  # m/s: below it the wrist velocity direction is noise


def forward_kinematics(q: np.ndarray, a: float, l: float) -> tuple[np.ndarray, np.ndarray]:
    """Wrist position (m) and unit hand direction for q (n, 5), from armbridge.synergy's closed forms (one
    source of truth for the arm). A recorded geometry the synergy level rejects (a < 0, l <= 0) is still
    analysed with the same formulas, which do not depend on those checks."""
    from armbridge.synergy.geometry import ArmGeometry, hand_direction, wrist_position

    try:
        geom = ArmGeometry(a=a, l=l)
    except (TypeError, ValueError) as err:
        log.warning("recorded geometry a=%r l=%r is not a valid arm (%s): analysed as recorded", a, l, err)
        geom = SimpleNamespace(a=float(a), l=float(l))
    return wrist_position(q, geom), hand_direction(q)


# ----------------------------------------------------------------------------------------------------
# Figures


def _num(col, n: int | None = None) -> np.ndarray:
    """A column as float64 (n,) or (n, k); values that are not numbers (hostile or broken input) -> NaN."""
    if col is None:
        return np.full(n or 0, np.nan)
    if col.dtype.kind in "iufb" and col.ndim == 1:
        return col.astype(np.float64)
    out = np.full(len(col), np.nan)
    for i, v in enumerate(col):
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            out[i] = v
    return out


def _matrix(col, k: int) -> np.ndarray | None:
    """A column of arrays as float64 (n, >=k); rows of the wrong length or type -> NaN rows; None if absent."""
    if col is None:
        return None
    if col.ndim == 2 and col.dtype.kind in "iuf":
        return col.astype(np.float64) if col.shape[1] >= k else None
    out = np.full((len(col), k), np.nan)
    for i, v in enumerate(col):
        if isinstance(v, (list, tuple, np.ndarray)) and len(v) >= k:
            try:
                out[i] = np.asarray(v[:k], dtype=np.float64)
            except (TypeError, ValueError):
                pass
    return out


def _labels(col, n: int) -> np.ndarray:
    """A column of strings (non-strings shown as their repr, so np.unique can sort them)."""
    if col is None:
        return np.full(n, "", dtype="U1")
    return col if col.dtype.kind == "U" else np.array([v if isinstance(v, str) else repr(v) for v in col], dtype=str)


def _interval_weights(t_ns: np.ndarray) -> np.ndarray:
    """Each sample holds until the next one (s); the last sample holds for 0 s."""
    w = np.zeros(len(t_ns))
    if len(t_ns) > 1:
        w[:-1] = np.diff(t_ns) / 1e9
    return np.maximum(w, 0.0)


def _time_by(labels: np.ndarray, weights: np.ndarray) -> dict[str, float]:
    if len(labels) == 0:
        return {}
    keys, inv = np.unique(labels, return_inverse=True)
    sums = np.bincount(inv, weights=weights, minlength=len(keys))
    return {str(k): float(s) for k, s in zip(keys, sums)}


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index ranges of the True runs of mask."""
    if not len(mask):
        return []
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.nonzero(d == 1)[0].tolist(), np.nonzero(d == -1)[0].tolist()))


def _angle_deg(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Angle between rows of u and v, degrees (rows need not be unit length)."""
    nu = np.linalg.norm(u, axis=1)
    nv = np.linalg.norm(v, axis=1)
    c = np.einsum("ij,ij->i", u, v) / (nu * nv)
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _pct(x: np.ndarray, p: float) -> float | None:
    return float(np.percentile(x, p)) if len(x) else None


def _flag(col, n: int) -> np.ndarray:
    """A boolean column; absent or null entries count as False."""
    if col is None:
        return np.zeros(n, dtype=bool)
    if col.dtype.kind == "b":
        return col
    if col.dtype.kind == "O":
        return np.array([v is True for v in col], dtype=bool)
    if col.dtype.kind in "iuf":
        return np.nan_to_num(col.astype(np.float64), nan=0.0) != 0
    return np.zeros(len(col), dtype=bool)  # strings are not flags


def _latency(session: Session) -> dict:
    tm = session.topics.get(topics.BRIDGE_TIMING)
    if tm is None or not len(tm["log_time_ns"]):
        return {"ticks": 0}
    lat_us = _num(tm.get("latency_ns"), len(tm["log_time_ns"])) / 1e3
    late = _flag(tm.get("late"), len(lat_us))
    edges = np.arange(0.0, HIST_MAX_US + HIST_BIN_US, HIST_BIN_US)
    counts, _ = np.histogram(lat_us, bins=edges)
    finite = lat_us[np.isfinite(lat_us)]
    return {
        "ticks": int(len(lat_us)),
        "latency_us": {"p50": _pct(finite, 50), "p99": _pct(finite, 99),
                       "max": float(finite.max()) if len(finite) else None,
                       "mean": float(finite.mean()) if len(finite) else None},
        "latency_histogram": {"bin_width_us": HIST_BIN_US, "first_edge_us": 0.0,
                              "counts": counts.astype(int).tolist(),
                              "overflow": int(np.count_nonzero(lat_us >= HIST_MAX_US))},
        "late_ticks": {"count": int(late.sum()), "percent": 100.0 * float(late.sum()) / len(late)},
    }


def _links(session: Session) -> dict:
    st = session.topics.get(topics.LINK_STATS)
    out: dict = {}
    if st is None or not len(st["log_time_ns"]):
        return out
    links = _labels(st.get("link"), len(st["log_time_ns"]))
    for name in np.unique(links):
        sel = links == name
        entry: dict = {"messages": int(sel.sum()), "up_at_end": bool(st["up"][sel][-1]) if "up" in st else None}
        final, delta = {}, {}
        for c in LINK_COUNTERS:
            if c not in st:
                continue
            v = np.nan_to_num(_num(st[c][sel]), nan=0.0).astype(np.int64)
            final[c] = int(v[-1])
            d = np.diff(v)
            # A counter that went down was reset (daemon restart): count its new value as the increase.
            delta[c] = int(np.where(d >= 0, d, v[1:]).sum())
        entry["final"], entry["delta"] = final, delta
        out[str(name)] = entry
    return out


def _states(session: Session, t_end: int) -> tuple[dict, list, list]:
    bs = session.topics.get(topics.BRIDGE_STATE)
    if bs is None or not len(bs["log_time_ns"]):
        return {}, [], []
    t = bs["log_time_ns"]
    w = np.zeros(len(t))
    w[:-1] = np.diff(t) / 1e9
    w[-1] = max(t_end - int(t[-1]), 0) / 1e9
    state = _labels(bs.get("state"), len(t))
    times = _time_by(state, w)
    t0 = session.time_range_ns[0]
    ev, reason, prev = (_labels(bs.get(k), len(t)) for k in ("event", "reason", "previous"))
    faults = [{"t_s": (int(t[i]) - t0) / 1e9, "state": str(state[i]), "previous": str(prev[i]),
               "event": str(ev[i]), "reason": str(reason[i])}
              for i in np.nonzero((state == "FAULT") | (ev == "fault"))[0]]
    refused = [{"t_s": (int(t[i]) - t0) / 1e9, "reason": str(reason[i])} for i in np.nonzero(ev == "arm_refused")[0]]
    return times, faults, refused


def _mode_at(status: dict | None, t_ns: np.ndarray) -> np.ndarray:
    """Movement type of the tick that processed each joint state: the first /synergy/status at or after
    the state's log time (the status of a tick is written after its state is received)."""
    if status is None or not len(status["log_time_ns"]):
        return np.full(len(t_ns), "", dtype="U1")
    i = np.searchsorted(status["log_time_ns"], t_ns, side="left")
    i = np.minimum(i, len(status["log_time_ns"]) - 1)
    return _labels(status.get("mode"), len(status["log_time_ns"]))[i]


def _state_time(js: dict) -> np.ndarray:
    """Encoder-sample time of each state: device time where it is usable, else host log time."""
    t = js.get("t_device_ns")
    if t is not None and t.dtype.kind == "i" and len(t) > 1 and np.all(np.diff(t) > 0):
        return t
    return js["log_time_ns"]


def _wrist(session: Session, threshold: float) -> dict:
    js = session.topics.get(topics.JOINT_STATE)
    g = session.geometry
    if js is None or len(js["log_time_ns"]) < 2:
        return {"note": "fewer than 2 joint states"}
    q = _matrix(js.get("position"), 5)
    if q is None:
        return {"note": "no usable joint positions (position must be 5 numbers)"}
    if g.a is None or g.l is None:
        return {"note": "no geometry metadata (a, l): wrist figures need forward kinematics"}
    ok = np.all(np.isfinite(q[:, :5]), axis=1)
    q, t = q[ok][:, :5], _state_time(js)[ok]
    if len(q) < 2:
        return {"note": "fewer than 2 joint states with finite positions"}
    tsec = (t - t[0]) / 1e9
    wrist, hand = forward_kinematics(q, g.a, g.l)
    seg = np.linalg.norm(np.diff(wrist, axis=0), axis=1)
    vel = np.empty_like(wrist)
    n = len(wrist)
    with np.errstate(divide="ignore", invalid="ignore"):  # repeated timestamps: NaN, left out below
        if n >= 3:
            vel[1:-1] = (wrist[2:] - wrist[:-2]) / (tsec[2:] - tsec[:-2])[:, None]
        vel[0] = (wrist[1] - wrist[0]) / (tsec[1] - tsec[0])
        vel[-1] = (wrist[-1] - wrist[-2]) / (tsec[-1] - tsec[-2])
    vel[~np.all(np.isfinite(vel), axis=1)] = np.nan
    speed = np.linalg.norm(vel, axis=1)
    mode = _mode_at(session.topics.get(topics.SYNERGY_STATUS), js["log_time_ns"][ok])
    moving = speed[np.isfinite(speed)]
    out: dict = {"path_length_m": float(seg.sum()),
                 "speed_mps": {"mean": float(moving.mean()) if len(moving) else None,
                               "max": float(moving.max()) if len(moving) else None}}
    tang = (mode == MovementType.TANGENTIAL.name) & (speed > threshold)
    err = _angle_deg(hand[tang], vel[tang])
    out["tangential_colinearity_deg"] = {"median": _pct(err, 50), "p95": _pct(err, 95),
                                         "samples": int(tang.sum()), "speed_threshold_mps": threshold}
    segs = []
    for a0, a1 in _runs(mode == MovementType.TRANSLATORY.name):
        drift = _angle_deg(hand[a0:a1], np.repeat(hand[a0:a0 + 1], a1 - a0, axis=0))
        segs.append({"start_s": float((js["log_time_ns"][ok][a0] - session.time_range_ns[0]) / 1e9),
                     "duration_s": float(tsec[a1 - 1] - tsec[a0]), "max_deg": float(drift.max())})
    out["translatory_drift_deg"] = {"max": max((s["max_deg"] for s in segs), default=None), "segments": segs}
    return out


def _tracking(session: Session) -> dict:
    sp, js = session.topics.get(topics.SETPOINT), session.topics.get(topics.JOINT_STATE)
    if sp is None or js is None or not len(sp["log_time_ns"]) or not len(js["log_time_ns"]):
        return {"pairs": 0}
    use = ~_flag(sp.get("zero"), len(sp["log_time_ns"]))
    sp_vel, js_vel = _matrix(sp.get("velocity"), 5), _matrix(js.get("velocity"), 5)
    if sp_vel is None or js_vel is None or "state_seq" not in sp or "seq" not in js:
        return {"pairs": 0}
    if sp.get("velocity") is not None and sp["velocity"].ndim == 2 and sp["velocity"].shape[1] >= 6:
        sp_vel = sp["velocity"].astype(np.float64)
    state_seq, seqs = _num(sp["state_seq"]), _num(js["seq"])
    use &= np.isfinite(state_seq)
    want = state_seq[use] + 1  # the state measured after the set-point was applied
    order = np.argsort(seqs, kind="stable")
    pos = np.searchsorted(seqs[order], want)
    pos = np.minimum(pos, len(seqs) - 1)
    hit = seqs[order][pos] == want
    meas_idx = order[pos[hit]]
    measured = js_vel[meas_idx][:, :5]
    if "s4_velocity" in js and sp_vel.shape[1] >= 6:
        measured = np.column_stack([measured, _num(js["s4_velocity"])[meas_idx]])
    cmd = sp_vel[use][hit][:, :measured.shape[1]]
    e = cmd - measured
    ok = np.all(np.isfinite(e), axis=1)
    rms = np.sqrt(np.mean(e[ok] ** 2, axis=0)) if ok.any() else np.full(e.shape[1], np.nan)
    return {"pairs": int(ok.sum()), "rms_radps": {SLOTS[i]: float(rms[i]) for i in range(len(rms))}}


def _recorded_baud(session: Session) -> int | None:
    """The baud of the arm link's URL in the recorded config ([links] arm = "serial://...?baud=N")."""
    import tomllib
    try:
        url = tomllib.loads(session.config_toml or "").get("links", {}).get("arm", "")
        q = url.partition("?")[2]
        for kv in q.split("&"):
            k, _, v = kv.partition("=")
            if k == "baud":
                return int(v)
    except (tomllib.TOMLDecodeError, ValueError, AttributeError):
        pass
    return None


def _arrival(rx) -> dict:
    """Inter-arrival statistics of the arm link's reads, from its raw frames (those of one read share a
    read id, or in older recordings a receive time) and the bursty-delivery verdict (armbridge.drivers.arrival)."""
    from armbridge.drivers.arrival import classify
    ids = rx.sequence if rx.read_ids and rx.sequence is not None else rx.log_time_ns
    if len(ids) < 2:
        return {"reads": int(len(ids)), "bursty": False, "message": ""}
    starts = np.nonzero(np.r_[True, ids[1:] != ids[:-1]])[0]
    frames = np.diff(np.r_[starts, len(ids)])[1:]
    nbytes = np.add.reduceat(np.fromiter(map(len, rx.data), np.int64, len(rx.data)), starts)[1:]
    gaps = np.diff(rx.log_time_ns[starts]) / 1e3
    g50 = float(np.median(gaps)) if len(gaps) else None
    f50 = float(np.median(frames)) if len(frames) else None
    cause, ms, msg = classify(len(gaps), g50, f50)
    return {"reads": int(len(gaps)), "gap_p50_us": g50, "gap_p90_us": _pct(gaps, 90), "frames_per_read_p50": f50,
            "bytes_per_read_p50": float(np.median(nbytes)) if len(nbytes) else None, "bursty": cause == "adapter",
            "burst_ms": ms, "message": msg, "source": "raw frames"}


def _recorded_arrival(session: Session) -> dict | None:
    """The arm link's own last verdict (/link/stats.arrival, recorded by the daemon), which also knows how
    long the reading thread waited for a CPU: it tells a late host from a bursty adapter, the raw frames
    alone cannot."""
    st = session.topics.get(topics.LINK_STATS)
    if st is None or "arrival.cause" not in st or not len(st["log_time_ns"]):
        return None
    links = _labels(st.get("link"), len(st["log_time_ns"]))
    sel = np.nonzero(links == "arm")[0]
    if not len(sel):
        return None
    i = sel[-1]
    out = {}
    for k in st:
        if k.startswith("arrival."):
            v = st[k][i]
            out[k[len("arrival."):]] = v.item() if hasattr(v, "item") else v
    if not out.get("reads"):
        return None
    out["source"] = f"{topics.LINK_STATS} (the link's last verdict)"
    return out


def _wire(session: Session, host_s: float | None, baud: int | None) -> dict:
    """The loop from the controller's side (armbridge.offline.loop_timing) and the floor beside it."""
    rx_topic, tx_topic = topics.raw_topic("arm", "rx"), topics.raw_topic("arm", "tx")
    rx, tx = session.raw.get(rx_topic), session.raw.get(tx_topic)
    if rx is None or tx is None:
        return {"note": f"no raw frames of the arm link ({rx_topic}, {tx_topic}) in the recording"}
    w = loop_timing.wire_lag_from_frames(rx.data, tx.data)
    w["arrival"] = _recorded_arrival(session) or _arrival(rx)
    period_us = w.get("period_us")
    if period_us:
        b, source = (baud, "--baud") if baud else (_recorded_baud(session), "recorded [links] arm URL")
        if not b:
            b, source = DEFAULT_BAUD, "assumed (no baud in the recording; --baud)"
        sizes = loop_timing.frame_sizes(signed=bool(w.get("signed")))
        f = loop_timing.loop_floor(1e6 / period_us, b, sizes["state"], sizes["transducer"], sizes["setpoint"],
                                   host_s or 0.0)
        w["floor"] = {**f.as_dict(), "baud_source": source,
                      "host_source": "daemon receive->send p50" if host_s is not None else "none recorded (0)"}
    return w


def analyze(session: Session, speed_threshold: float = DEFAULT_SPEED_THRESHOLD, baud: int | None = None) -> dict:
    """All per-session figures as a JSON-ready dict (SI units; names carry the unit). `baud`: the arm
    link's line rate for the floor (default: the recorded [links] arm URL's, else 921600)."""
    normalize_times(session.topics)  # absolute times as int64 ns columns, whichever form the file has
    rng = session.time_range_ns
    out: dict = {"files": list(session.paths), "version": session.version,
                 "read_errors": [str(e) for e in session.errors],
                 "messages": dict(sorted((session.message_counts or {t: session.count(t) for t in
                                          set(session.topics) | set(session.raw)}).items()))}
    if rng is None:
        out.update({"duration_s": 0.0, "ticks": 0})
        return out
    out["duration_s"] = (rng[1] - rng[0]) / 1e9
    lat = _latency(session)
    out["ticks"] = lat.pop("ticks") or session.count(topics.JOINT_STATE)
    out.update(lat)
    out["wire"] = _wire(session, (lat["latency_us"]["p50"] or 0) / 1e6 if lat.get("latency_us") and
                        lat["latency_us"]["p50"] is not None else None, baud)
    out["links"] = _links(session)
    status = session.topics.get(topics.SYNERGY_STATUS)
    if status is not None and len(status["log_time_ns"]):
        w = _interval_weights(status["log_time_ns"])
        out["time_in_mode_s"] = _time_by(_labels(status.get("mode"), len(w)), w)
        lim = _labels(status["limit"], len(w)) if "limit" in status else np.full(len(w), "none")
        limited = lim != "none"
        out["time_limited_s"] = _time_by(lim[limited], w[limited])
    else:
        out["time_in_mode_s"], out["time_limited_s"] = {}, {}
    out["time_in_state_s"], out["faults"], out["arm_refused"] = _states(session, rng[1])
    out["wrist"] = _wrist(session, speed_threshold)
    out["tracking"] = _tracking(session)
    from armbridge.evaluate.metrics import session_metrics
    evaluation = session_metrics(session)   # an `armbridge evaluate` trial: the figures evaluate reported
    if evaluation is not None:
        out["evaluation"] = evaluation
    return _jsonable(out)


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


# ----------------------------------------------------------------------------------------------------
# Text and report


def _f(x, fmt=".3f", unit=""):
    return "n/a" if x is None else f"{x:{fmt}}{unit}"


def format_text(r: dict) -> str:
    lines = [f"== {', '.join(r['files'])}" + (f" (armbridge {r['version']})" if r.get("version") else "")]
    for e in r["read_errors"]:
        lines.append(f"   READ ERROR: {e}")
    lines.append(f"duration {_f(r['duration_s'], '.3f', ' s')}, ticks {r['ticks']}")
    lines.extend(format_wire(r.get("wire") or {}))
    if "latency_us" in r:
        L = r["latency_us"]
        lines.append(f"daemon receive->send (host side only, not what the controller sees): p50 "
                     f"{_f(L['p50'], '.1f')} us, p99 {_f(L['p99'], '.1f')} us, "
                     f"max {_f(L['max'], '.1f')} us; late ticks {r['late_ticks']['count']} "
                     f"({r['late_ticks']['percent']:.3f} %)")
    for name, s in r.get("links", {}).items():
        d, f = s["delta"], s["final"]
        lines.append(f"link {name}: crc_errors {f.get('crc_errors')} (+{d.get('crc_errors')}), seq_gaps "
                     f"{f.get('seq_gaps')} (+{d.get('seq_gaps')}), reconnects {f.get('reconnects')} "
                     f"(+{d.get('reconnects')}), up at end {s['up_at_end']}")
    for key, title in (("time_in_mode_s", "time in movement type"), ("time_in_state_s", "time in daemon state"),
                       ("time_limited_s", "time limited by")):
        items = r.get(key) or {}
        lines.append(f"{title}: " + (", ".join(f"{k} {v:.3f} s" for k, v in items.items()) or "none"))
    for f in r.get("faults", []):
        lines.append(f"fault at {f['t_s']:.3f} s ({f['previous']} -> {f['state']}): {f['reason']}")
    for f in r.get("arm_refused", []):
        lines.append(f"arm refused at {f['t_s']:.3f} s: {f['reason']}")
    w = r.get("wrist", {})
    if "note" in w:
        lines.append(f"wrist: {w['note']}")
    elif w:
        c, d = w["tangential_colinearity_deg"], w["translatory_drift_deg"]
        lines.append(f"wrist path {w['path_length_m']:.4f} m, speed mean {_f(w['speed_mps']['mean'], '.4f')} "
                     f"m/s, max {_f(w['speed_mps']['max'], '.4f')} m/s")
        lines.append(f"tangential colinearity error: median {_f(c['median'], '.3f')} deg, p95 "
                     f"{_f(c['p95'], '.3f')} deg ({c['samples']} samples above {c['speed_threshold_mps']} m/s)")
        lines.append(f"translatory hand-direction drift: max {_f(d['max'], '.3f')} deg; per segment "
                     + (", ".join(f"{s['max_deg']:.3f} deg @ {s['start_s']:.2f} s" for s in d["segments"]) or "none"))
    ev = r.get("evaluation")
    if ev:
        lines.append(f"evaluation trial {ev.get('trial_id')}: {ev['task']} / {ev['scheme']}, "
                     f"{'completed' if ev.get('completed') else 'not completed'}, completion time "
                     f"{_f(ev.get('completion_time_s'), '.3f', ' s')}, path efficiency {_f(ev.get('path_efficiency'))}, "
                     f"throughput {_f(ev.get('throughput_bps'), '.3f', ' bit/s')} (docs/evaluation.md)")
    t = r.get("tracking", {})
    if t.get("pairs"):
        lines.append(f"set-point tracking RMS ({t['pairs']} pairs): "
                     + ", ".join(f"{k} {v:.5f}" for k, v in t["rms_radps"].items()) + " rad/s")
    return "\n".join(lines)


def format_wire(w: dict) -> list[str]:
    """The loop-from-the-wire lines of the text output (analyze, bench)."""
    if "note" in w:
        return [f"loop from the wire: {w['note']}"]
    if not w:
        return []
    lp, lm, rt, mi = w.get("lag_periods"), w.get("lag_ms") or {}, w.get("round_trip_us"), w["misses"]
    lines = []
    if lp:
        lines.append(f"loop from the wire (the controller's view), {w['judged']} states: lag = 1 period "
                     f"{100 * lp['share_1']:.2f} %, <= 2 {100 * lp['share_le2']:.2f} %, p99 {lp['p99']:g}, "
                     f"p99.9 {lp['p999']:g}, max {lp['max']} periods (max {_f(lm.get('max'), '.1f', ' ms')})")
    else:
        lines.append(f"loop from the wire: no state answered ({w['states']} states, {w['setpoints']} set-points)")
    if rt:
        lines.append(f"device-side round trip (state -> its answer applied, device time, upper bound, "
                     f"resolution {_f(rt['resolution_us'], '.0f', ' us')}): p50 {rt['p50']:.0f} us, "
                     f"p99 {rt['p99']:.0f} us, max {rt['max']:.0f} us")
    trips = w.get("watchdog_trips")
    lines.append(f"misses: {mi['skipped']} skipped (received, never answered), {mi['lost']} lost (never "
                 f"received); firmware watchdog trips {'n/a' if trips is None else trips} "
                 f"({w['watchdog_states']} states flagged)")
    a = w.get("arrival") or {}
    if a.get("message"):
        lines.append(f"arrival ({a.get('source', '?')}): {a['message']}")
    elif a.get("reads"):
        lines.append(f"arrival: a read every {_f(a['gap_p50_us'], '.0f', ' us')} (median), "
                     f"{_f(a['frames_per_read_p50'], 'g')} frames a read: not bursty")
    f = w.get("floor")
    if f:
        lag = "the line cannot carry the stream" if f["lag_periods"] is None else \
            f"lag >= {f['lag_periods']} ({f['lag_ms']:.2f} ms)"
        lines.append(f"floor at {f['rate_hz']:g} Hz, {f['baud']} baud ({f['baud_source']}): {lag}; round trip "
                     f"{f['round_trip_us']:.0f} us = state {f['state_us']:.0f} + host {f['host_us']:.0f} "
                     f"({f['host_source']}) + set-point {f['setpoint_us']:.0f} us, period {f['period_us']:.0f} us")
    return lines


def _decimate(n: int, most: int = 20000) -> slice:
    return slice(None, None, max(1, n // most))


def make_plots(session: Session, result: dict, out_dir: Path, stem: str) -> dict[str, str]:
    """PNG plots (matplotlib, Agg): joints, 3D wrist path, signals, latency histogram. Returns name -> file."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files: dict[str, str] = {}
    t0 = session.time_range_ns[0] if session.time_range_ns else 0
    js = session.topics.get(topics.JOINT_STATE)
    if js is not None and len(js["log_time_ns"]):
        s = _decimate(len(js["log_time_ns"]))
        t = (js["log_time_ns"][s] - t0) / 1e9
        fig, ax = plt.subplots(figsize=(9, 4))
        for i, name in enumerate(Q_NAMES):
            ax.plot(t, js["position"][s, i], label=name)
        ax.set_xlabel("t (s)"), ax.set_ylabel("angle (rad)"), ax.legend(loc="best"), ax.grid(True)
        ax.set_title("joint angles (measured)")
        files["joints"] = _save(fig, out_dir / f"{stem}-joints.png", plt)
        g = session.geometry
        if g.a is not None and g.l is not None:
            q = js["position"][s]
            ok = np.all(np.isfinite(q), axis=1)
            wrist, _ = forward_kinematics(q[ok], g.a, g.l)
            fig = plt.figure(figsize=(6, 6))
            ax = fig.add_subplot(projection="3d")
            ax.plot(wrist[:, 0], wrist[:, 1], wrist[:, 2])
            ax.set_xlabel("x (m)"), ax.set_ylabel("y (m)"), ax.set_zlabel("z (m)")
            ax.set_title("wrist path (FK of measured q)")
            files["wrist"] = _save(fig, out_dir / f"{stem}-wrist.png", plt)
    ps = session.topics.get(topics.PATIENT_SIGNALS)
    if ps is not None and len(ps["log_time_ns"]):
        s = _decimate(len(ps["log_time_ns"]))
        t = (ps["log_time_ns"][s] - t0) / 1e9
        fig, axs = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
        if "u" in ps:
            for i in range(ps["u"].shape[1]):
                axs[0].plot(t, ps["u"][s, i], label=f"u{i + 1}")
        axs[0].set_ylabel("u"), axs[0].legend(loc="best"), axs[0].grid(True)
        for k, unit in (("v_w", "m/s"), ("phi", "rad"), ("theta", "rad")):
            if k in ps:
                axs[1].plot(t, ps[k][s], label=f"{k} ({unit})")
        axs[1].set_xlabel("t (s)"), axs[1].legend(loc="best"), axs[1].grid(True)
        axs[0].set_title("patient signals")
        files["signals"] = _save(fig, out_dir / f"{stem}-signals.png", plt)
    h = result.get("latency_histogram")
    if h:
        fig, ax = plt.subplots(figsize=(7, 3.5))
        edges = np.arange(len(h["counts"])) * h["bin_width_us"]
        ax.bar(edges, h["counts"], width=h["bin_width_us"], align="edge")
        ax.set_yscale("log"), ax.set_xlabel("receive -> send latency (us)"), ax.set_ylabel("ticks")
        ax.set_title(f"latency (overflow >= {HIST_MAX_US:.0f} us: {h['overflow']})")
        files["latency"] = _save(fig, out_dir / f"{stem}-latency.png", plt)
    return files


def _save(fig, path: Path, plt) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return str(path)


def format_markdown(r: dict, plots: dict[str, str], report_dir: Path) -> str:
    md = [f"## {', '.join(Path(f).name for f in r['files'])}", "", "```", format_text(r), "```", ""]
    for name, f in plots.items():
        md.append(f"![{name}]({os.path.relpath(f, report_dir)})")
        md.append("")
    return "\n".join(md)


# ----------------------------------------------------------------------------------------------------
# CLI


def load_for_analysis(path, jobs: int = 1, progress: bool = False, plots: bool = False) -> Session:
    """The topics and fields `analyze` (and, with plots, the report's plots) need, nothing else."""
    wanted = ANALYSIS_TOPICS if plots else tuple(t for t in ANALYSIS_TOPICS if t != topics.PATIENT_SIGNALS)
    return load_session(path, topics=wanted, fields=ANALYSIS_FIELDS, jobs=jobs, progress=progress)


def _job(path: str, report_dir: str | None, plots: bool, threshold: float, progress: bool, jobs: int = 1,
         baud: int | None = None):
    """One file, in a worker process: (result | None, markdown | None, fatal error | None)."""
    try:
        session = load_for_analysis(path, jobs=jobs, progress=progress, plots=report_dir is not None and plots)
    except RecordingError as err:
        return None, None, str(err)
    r = analyze(session, speed_threshold=threshold, baud=baud)
    md = None
    if report_dir is not None:
        files = make_plots(session, r, Path(report_dir), Path(path).stem) if plots else {}
        md = format_markdown(r, files, Path(report_dir))
    return r, md, None


def _check_file(p: str) -> str | None:
    path = Path(p)
    if not path.exists():
        return f"{p}: no such file"
    if not path.is_file():
        return f"{p}: not a regular file"
    try:
        with open(path, "rb") as fh:
            head = fh.read(len(MAGIC))
    except OSError as err:
        return f"{p}: cannot read: {err.strerror or err}"
    if head != MAGIC:
        return f"{p}: not an MCAP file ({'empty' if not head else 'bad magic'})"
    return None


def cli(argv: list[str], prog: str = "armbridge analyze") -> int:
    ap = argparse.ArgumentParser(prog=prog, description="Per-session figures of armbridge recordings "
                                 "(see docs/analysis.md). Exit 0 ok, 1 a file was damaged (its readable "
                                 "part is analysed), 2 bad arguments.")
    ap.add_argument("files", nargs="+", metavar="FILE", help="MCAP recording(s); each is analysed on its own")
    ap.add_argument("--json", action="store_true", help="JSON Lines on stdout: one object per file")
    ap.add_argument("--report", metavar="OUT.md", help="write a Markdown report (PNG plots beside it)")
    ap.add_argument("--no-plots", action="store_true", help="report without plots")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="parallel processes (default: cores)")
    ap.add_argument("--speed-threshold", type=float, default=DEFAULT_SPEED_THRESHOLD, metavar="M_PER_S",
                    help="wrist speed below which colinearity is not evaluated (default %(default)s m/s)")
    ap.add_argument("--baud", type=int, metavar="N",
                    help="the arm link's line rate for the floor (default: the recorded [links] arm URL's, "
                         f"else {DEFAULT_BAUD})")
    args = ap.parse_args(argv)
    bad = [m for m in (_check_file(f) for f in args.files) if m]
    if args.baud is not None and args.baud <= 0:
        bad.append(f"--baud must be > 0 (got {args.baud})")
    if args.jobs < 1:
        bad.append(f"--jobs must be >= 1 (got {args.jobs})")
    if not (args.speed_threshold >= 0):
        bad.append("--speed-threshold must be >= 0")
    report_dir = None
    if args.report:
        rp = Path(args.report)
        report_dir = rp.parent if str(rp.parent) else Path(".")
        if not report_dir.is_dir():
            bad.append(f"--report {args.report}: directory {report_dir} does not exist")
        elif not os.access(report_dir, os.W_OK):
            bad.append(f"--report {args.report}: directory {report_dir} is not writable")
    if bad:
        for m in bad:
            print(f"{prog}: error: {m}", file=sys.stderr)
        return 2
    progress = len(args.files) == 1 and sys.stderr.isatty()
    jobs = min(args.jobs, len(args.files))
    results: dict[int, tuple] = {}
    if jobs == 1:
        for i, f in enumerate(args.files):
            results[i] = _job(f, str(report_dir) if report_dir else None, not args.no_plots,
                              args.speed_threshold, progress, jobs=args.jobs, baud=args.baud)
    else:
        with ProcessPoolExecutor(max_workers=jobs) as ex:
            futs = {ex.submit(_job, f, str(report_dir) if report_dir else None, not args.no_plots,
                              args.speed_threshold, False, 1, args.baud): i for i, f in enumerate(args.files)}
            for k, fut in enumerate(as_completed(futs), 1):
                results[futs[fut]] = fut.result()
                print(f"{prog}: [{k}/{len(futs)}] {args.files[futs[fut]]}", file=sys.stderr)
    status = 0
    md_parts = []
    for i, f in enumerate(args.files):
        r, md, fatal = results[i]
        if fatal:
            print(f"{prog}: error: {fatal}", file=sys.stderr)
            status = max(status, 2)
            continue
        for e in r["read_errors"]:
            print(f"{prog}: {f}: damaged recording, analysing what is readable: {e}", file=sys.stderr)
        if r["read_errors"]:
            status = max(status, 1)
        print(json.dumps(r) if args.json else format_text(r), flush=True)
        if md:
            md_parts.append(md)
    if args.report:
        try:
            Path(args.report).write_text("# armbridge session report\n\n" + "\n".join(md_parts), encoding="utf-8")
        except OSError as err:
            print(f"{prog}: error: cannot write report {args.report}: {err.strerror or err}", file=sys.stderr)
            return 2
    return status
