"""The evaluation's figures: pure functions of a trial's recorded pose (and of its specification).

Per target k (onset: go_s after the rig was armed for the first, the previous target's resolution after;
armed = the first joint state received after /bridge/state went ACTIVE):
- acquired: the wrist within the position tolerance (and the hand within the direction tolerance, if the
  target has one) for `dwell_s` without leaving, before `timeout_s` after the onset; resolved at the end
  of that dwell, else at the timeout (the experimenter's rule of armbridge.firmware_sim.patient.TaskMonitor,
  recomputed here from the recording);
- completion_time_s: onset -> the start of the successful dwell (the dwell itself not counted);
- D: |wrist at onset - target centre|, W = 2 x position tolerance, ID = log2(D/W + 1) (Shannon form, ISO
  9241-9), throughput_bps = ID / completion_time_s (LibEMG's formula, with its dwell-subtracted time);
- path_efficiency: D / wrist path length from onset to resolution (LibEMG: fastest path / distance travelled);
- overshoots: entries into the position tolerance followed by an exit, onset to resolution (LibEMG:
  in -> out transitions);
- direction_error_deg: angle between the hand and the target direction at resolution;
- max_tilt_deg: the largest angle of the hand from vertical, onset to resolution (feeding: the cup on the
  hand's axis); spilled: max_tilt above the spill tilt;
- joint_travel_rad: sum over joints of the total variation of q, onset to resolution (a compensation proxy);
- selector_switches: changes of the movement type (/synergy/status mode) from onset to resolution;
- time_per_type_s: time in each movement type (sequential: the joint group it names), onset to resolution.

Times are device times (lockstep: the simulator's clock, which is the patient's scenario clock).
"""

from __future__ import annotations

import json
import math

import numpy as np

from armbridge.drivers.names import MovementType
from armbridge.synergy.geometry import ArmGeometry, hand_direction, wrist_position
from armbridge.synergy.schemes import GROUP_NAMES

EVALUATION_METADATA = "evaluation"   # the recording's metadata record of a trial (key "trial": the spec JSON)
#: /synergy/status mode -> the joint group it selects in the sequential scheme (selector 1, 2, 3)
SEQUENTIAL_TYPE_NAMES = {MovementType(k + 1).name: name for k, name in enumerate(GROUP_NAMES)}
UP = np.array([0.0, 0.0, 1.0])
#: Feeding: a cup of 8 cm diameter filled to 1 cm below its rim spills when tilted past atan(1 / 4) =
#: 14 deg (an assumption about the cup).
SPILL_TILT_RAD = math.atan(0.01 / 0.04)


def index_of_difficulty(d_m: float, w_m: float) -> float:
    """ID = log2(D/W + 1), bits."""
    return math.log2(d_m / w_m + 1.0)


def angles_deg(u: np.ndarray, v) -> np.ndarray:
    """Angle (deg) between each row of u and v (rows or one vector)."""
    v = np.broadcast_to(np.asarray(v, float), u.shape)
    c = np.sum(u * v, axis=-1) / (np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1))
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def path_length(p: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))) if len(p) > 1 else 0.0


def path_efficiency(p: np.ndarray, target) -> float | None:
    """Straight distance start -> target centre over the path travelled (None for a path of length 0)."""
    travelled = path_length(p)
    if travelled <= 0.0:
        return None
    return float(np.linalg.norm(np.asarray(target, float) - p[0])) / travelled


def overshoots(inside: np.ndarray) -> int:
    """In -> out transitions of a boolean series."""
    inside = np.asarray(inside, bool)
    return int(np.count_nonzero(inside[:-1] & ~inside[1:]))


def fitts_regression(ids, times) -> dict:
    """Least-squares MT = a + b ID: intercept_s, slope_s_per_bit, r2, n (None where undefined)."""
    x, y = np.asarray(ids, float), np.asarray(times, float)
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    if len(x) < 2 or np.ptp(x) == 0:
        return {"intercept_s": None, "slope_s_per_bit": None, "r2": None, "n": int(len(x))}
    b, a = np.polyfit(x, y, 1)
    resid = y - (a + b * x)
    ss = float(np.sum((y - y.mean()) ** 2))
    return {"intercept_s": float(a), "slope_s_per_bit": float(b),
            "r2": 1.0 - float(np.sum(resid ** 2)) / ss if ss > 0 else None, "n": int(len(x))}


def _resolve(t, p, h, target: dict, onset: float, dwell: float, timeout: float):
    """(acquired, enter index or None, resolve index, start index) of one target from `onset`."""
    i0 = int(np.searchsorted(t, onset - 1e-9))
    if i0 >= len(t):
        return False, None, len(t) - 1, len(t) - 1
    pos_in = np.linalg.norm(p - np.asarray(target["position_m"]), axis=1) <= target["position_tol_m"]
    ok = pos_in
    if target.get("direction") is not None:
        ok = pos_in & (np.radians(angles_deg(h, target["direction"])) <= target["direction_tol_rad"])
    enter = None
    for i in range(i0, len(t)):
        if ok[i]:
            if enter is None:
                enter = i
            if t[i] - t[enter] >= dwell - 1e-9:
                return True, enter, i, i0
        else:
            enter = None
        if t[i] - onset >= timeout - 1e-9:
            return False, None, i, i0
    return False, None, len(t) - 1, i0


def trial_metrics(spec: dict, t: np.ndarray, q: np.ndarray, modes: np.ndarray | None = None,
                  armed_s: float = 0.0) -> dict:
    """Every figure of one trial from its specification (armbridge.firmware_sim.patient.TrialSpec.to_dict) and
    its recorded joint states: device times t (s, increasing), positions q (n, 5) rad, the movement
    type per state (`modes`, names; None: not recorded), and the device time the rig was armed (the
    first target appears go_s later)."""
    a, l = spec["geometry"]
    geo = ArmGeometry(a=a, l=l)
    p, h = wrist_position(q, geo), hand_direction(q)
    onset = float(armed_s) + float(spec["go_s"])
    per = []
    for k, tgt in enumerate(spec["targets"]):
        ok, enter, end, i0 = _resolve(t, p, h, tgt, onset, spec["dwell_s"], spec["timeout_s"])
        sl = slice(i0, end + 1)
        centre = np.asarray(tgt["position_m"])
        d = float(np.linalg.norm(p[i0] - centre))
        w = 2.0 * tgt["position_tol_m"]
        ct = float(t[enter] - onset) if ok else None
        pos_in = np.linalg.norm(p[sl] - centre, axis=1) <= tgt["position_tol_m"]
        r = {"acquired": ok, "onset_s": onset, "resolved_s": float(t[end]), "completion_time_s": ct,
             "distance_m": d, "width_m": w, "id_bits": index_of_difficulty(d, w),
             "throughput_bps": index_of_difficulty(d, w) / ct if ok and ct > 0 else None,
             "path_efficiency": path_efficiency(p[sl], centre), "overshoots": overshoots(pos_in),
             "direction_error_deg": float(angles_deg(h[end:end + 1], tgt["direction"])[0])
             if tgt.get("direction") is not None else None,
             "max_tilt_deg": float(np.max(angles_deg(h[sl], UP))),
             "joint_travel_rad": float(np.sum(np.abs(np.diff(q[sl], axis=0)))) if end > i0 else 0.0}
        if modes is not None:
            m = modes[sl]
            r["selector_switches"] = int(np.count_nonzero(m[1:] != m[:-1]))
            dt = np.diff(t[sl], append=t[end])
            names = SEQUENTIAL_TYPE_NAMES if spec["scheme"] == "sequential" else {}
            tpt: dict = {}
            for name in np.unique(m):
                tpt[names.get(str(name), str(name))] = float(np.sum(dt[m == name]))
            r["time_per_type_s"] = tpt
        per.append(r)
        onset = float(t[end])
    return summarise(spec, per)


def summarise(spec: dict, per: list[dict]) -> dict:
    """One trial's figures from its targets' (the Fitts task counts the movements after the first)."""
    counted = per[1:] if spec["task"] == "fitts" else per
    done = [r for r in counted if r["acquired"]]

    def mean(key, rows=counted):
        vals = [r[key] for r in rows if r.get(key) is not None]
        return float(np.mean(vals)) if vals else None

    out = {"task": spec["task"], "scheme": spec["scheme"], "completed": all(r["acquired"] for r in counted),
           "acquired": len(done), "targets_counted": len(counted),
           "completion_time_s": float(sum(r["completion_time_s"] for r in done)) if len(done) == len(counted)
           else None,
           "path_efficiency": mean("path_efficiency"), "overshoots": int(sum(r["overshoots"] for r in counted)),
           "throughput_bps": mean("throughput_bps", done),
           "direction_error_deg": per[-1]["direction_error_deg"],
           "max_tilt_deg": float(max(r["max_tilt_deg"] for r in counted)) if spec.get("level") else None,
           "joint_travel_rad": float(sum(r["joint_travel_rad"] for r in counted)),
           "targets": per}
    if spec.get("level"):
        out["spilled"] = out["max_tilt_deg"] > math.degrees(SPILL_TILT_RAD)
    if all("selector_switches" in r for r in counted):
        out["selector_switches"] = int(sum(r["selector_switches"] for r in counted))
        tpt: dict = {}
        for r in counted:
            for k, v in r["time_per_type_s"].items():
                tpt[k] = tpt.get(k, 0.0) + v
        out["time_per_type_s"] = tpt
    return out



# ---- from a recording ----------------------------------------------------------------------------------
def trial_spec_of(session) -> dict | None:
    """The trial specification a recording carries (metadata record "evaluation"), or None."""
    rec = (session.metadata or {}).get(EVALUATION_METADATA)
    if not rec or "trial" not in rec:
        return None
    return json.loads(rec["trial"])


def session_metrics(session) -> dict | None:
    """`trial_metrics` of a loaded recording (armbridge.offline.recording.Session with /arm/joint_state and
    /synergy/status), or None if it is not an evaluation trial."""
    from armbridge import topics

    spec = trial_spec_of(session)
    if spec is None:
        return None
    js = session.topics.get(topics.JOINT_STATE)
    if js is None or not len(js["log_time_ns"]):
        return {"task": spec["task"], "scheme": spec["scheme"], "completed": False, "error": "no joint states"}
    js = topics.ns_columns(topics.JOINT_STATE, js)
    t = np.asarray(js["t_device_ns"], float) / 1e9
    q = np.asarray(js["position"], float)[:, :5]
    order = np.argsort(t, kind="stable")
    t, q = t[order], q[order]
    modes = None
    st = session.topics.get(topics.SYNERGY_STATUS)
    if st is not None and len(st["log_time_ns"]) and "mode" in st:
        # each tick records its status with the joint state's receive time: the mode in force at each state
        k = np.searchsorted(st["log_time_ns"], js["log_time_ns"][order], side="right") - 1
        modes = np.where(k >= 0, np.asarray(st["mode"])[np.clip(k, 0, None)], MovementType.STOP.name)
    # armed: the first state received after the daemon went ACTIVE (the controller is enabled by then;
    # the patient starts its clock a period or two later, when it sees the controller enabled)
    bs = session.topics.get(topics.BRIDGE_STATE)
    active = [] if bs is None else [int(x) for x, s in zip(bs["log_time_ns"], bs["state"]) if s == "ACTIVE"]
    if not active:
        return {"task": spec["task"], "scheme": spec["scheme"], "completed": False, "error": "never armed"}
    rx = np.asarray(js["log_time_ns"])[order]
    k = int(np.searchsorted(rx, active[0]))
    out = trial_metrics(spec, t, q, modes, armed_s=float(t[min(k, len(t) - 1)]))
    meta = session.metadata.get(EVALUATION_METADATA, {})
    out["trial_id"] = meta.get("id")
    out["seed"] = int(meta["seed"]) if "seed" in meta else None
    return out


# ---- over trials ---------------------------------------------------------------------------------------
def _median(vals):
    vals = [v for v in vals if v is not None]
    return float(np.median(vals)) if vals else None


def aggregate(results: list[dict]) -> dict:
    """Per task and scheme: trials, completion rate, medians (completion time over completed trials,
    path efficiency, throughput, direction error, max tilt, switches, joint travel), mean overshoots,
    spill rate, mean time per movement type per trial, and the Fitts regression over every counted,
    acquired movement. {task: {scheme: {...}}}."""
    out: dict = {}
    for r in results:
        out.setdefault(r["task"], {}).setdefault(r["scheme"], []).append(r)
    agg: dict = {}
    for task, by_scheme in out.items():
        agg[task] = {}
        for scheme, rs in by_scheme.items():
            ok = [r for r in rs if r.get("completed")]
            moves = [m for r in rs for m in (r.get("targets") or [])[1 if task == "fitts" else 0:]]
            tpt: dict = {}
            for r in rs:
                for k, v in (r.get("time_per_type_s") or {}).items():
                    tpt[k] = tpt.get(k, 0.0) + v / len(rs)
            a = {"trials": len(rs), "completed": len(ok),
                 "completion_rate": len(ok) / len(rs) if rs else None,
                 "completion_time_s": _median([r.get("completion_time_s") for r in ok]),
                 "path_efficiency": _median([r.get("path_efficiency") for r in rs]),
                 "overshoots": float(np.mean([r.get("overshoots", 0) for r in rs])) if rs else None,
                 "throughput_bps": _median([r.get("throughput_bps") for r in rs]),
                 "direction_error_deg": _median([r.get("direction_error_deg") for r in rs]),
                 "max_tilt_deg": _median([r.get("max_tilt_deg") for r in rs]),
                 "selector_switches": _median([r.get("selector_switches") for r in rs]),
                 "joint_travel_rad": _median([r.get("joint_travel_rad") for r in rs]),
                 "time_per_type_s": tpt,
                 "errors": sum(1 for r in rs if r.get("error"))}
            if any("spilled" in r for r in rs):
                a["spill_rate"] = sum(1 for r in rs if r.get("spilled")) / len(rs)
            if task == "fitts":
                done = [m for m in moves if m["acquired"]]
                a["fitts"] = fitts_regression([m["id_bits"] for m in done], [m["completion_time_s"] for m in done])
            agg[task][scheme] = a
    return agg
