"""A realistic synthetic session MCAP, written to the topic contract from a known ground-truth motion.

The motion is built in Cartesian space and turned into joint angles exactly (closed-form inverse of the
wrist equation A.1 for gamma_s, beta_s, gamma_e; the C1 equations for alpha_s, gamma_w), so every
figure `armbridge analyze` reports has a value known in advance:

    ticks   mode          daemon state        hand
    0..     STOP          DISCONNECTED -> DISARMED (one arm_refused) -> ACTIVE at `active_at`
    seg 1   TANGENTIAL    ACTIVE              colinear with the wrist velocity, gamma_w offset tang_err[0]
    seg 2   TRANSLATORY   ACTIVE              held direction, gamma_w drifts at drift_rate[0] rad/s
    seg 3   FIXED_HAND    ACTIVE              alpha_s, gamma_w held
    FAULT   STOP          FAULT -> DISARMED -> ACTIVE
    seg 4   TRANSLATORY   ACTIVE              held direction, drift_rate[1]
    seg 5   TANGENTIAL    ACTIVE              colinear, offset tang_err[1]

A gamma_w offset of d rotates the hand by exactly |d| within the arm plane, where the colinear hand
lies, so the colinearity error is |d| (up to the O(dt) step of the discrete path). Set-points are the
next state's measured velocity plus a known per-slot bias (tracking error), a few ticks are late,
two constraints limit for known tick ranges, and both links publish 1 Hz counters with CRC errors,
sequence gaps and a reconnect.

Written with mcap's Writer directly (JSON + jsonschema, raw MAVLink 2 frames made by armbridge.drivers.armlink).
Used by tests and by bench/bench_analysis.py.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer

from armbridge.topics import seconds_nanos
from armbridge.drivers import armlink
from armbridge.drivers.names import MovementType

A_M = 0.04  # shoulder phalanx length a, m
L_M = 0.28  # upper arm / forearm length l, m
COUNTS_PER_RAD = 4096 * 100 / (2 * math.pi)
LIMITS = {
    "gamma_s": [-1.6, 1.6], "beta_s": [-1.2, 1.2], "alpha_s": [-3.2, 3.2],
    "gamma_e": [0.05, 3.0], "gamma_w": [-1.6, 1.6],
}
CONFIG_TOML = '[geometry]\na_m = 0.04\nl_m = 0.28\n\n[timing]\nrate_hz = 1000\ndeadline_ms = 1.0\n'


def _schema(title: str, props: dict, required: list[str] | None = None) -> bytes:
    doc = {"title": title, "type": "object", "properties": props,
           "required": list(props) if required is None else required}
    return json.dumps(doc).encode()


def _num(desc: str, unit: str | None = None, kind: str = "number") -> dict:
    d = {"type": kind, "description": desc}
    if unit:
        d["unit"] = unit
    return d


def _arr(desc: str, n: int, unit: str | None = None, kind: str = "number") -> dict:
    d = {"type": "array", "items": {"type": kind}, "minItems": n, "maxItems": n, "description": desc}
    if unit:
        d["unit"] = unit
    return d


_TIME = {"type": "object", "title": "time", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}


def _t(desc: str, legacy: bool) -> dict:
    return _num(desc, "ns", "integer") if legacy else {**_TIME, "description": desc}


def _schemas(legacy: bool) -> dict:
    """The topic schemas; `legacy`: absolute times as integer ns (recordings before time objects)."""
    dev = "t_device_ns" if legacy else "t_device"
    rx, tx = ("rx_ns", "tx_ns") if legacy else ("t_rx", "t_tx")
    return {
        "/arm/joint_state": ("armbridge.JointState", _schema("armbridge.JointState", {
            "seq": _num("ARM_JOINT_STATE.seq", kind="integer"),
            dev: _t("device time of the encoder sample", legacy),
            "position": _arr("q: gamma_s, beta_s, alpha_s, gamma_e, gamma_w", 5, "rad"),
            "velocity": _arr("q dot", 5, "rad/s"),
            "s4_position": _num("S4 angle", "rad"), "s4_velocity": _num("S4 velocity", "rad/s"),
            "flags": _arr("per-slot ARM_JOINT_FLAGS", 6, kind="integer"),
            "setpoint_seq": _num("ARM_SETPOINT.seq last applied", kind="integer")})),
        "/arm/setpoint": ("armbridge.Setpoint", _schema("armbridge.Setpoint", {
            "seq": _num("ARM_SETPOINT.seq", kind="integer"),
            "state_seq": _num("ARM_JOINT_STATE.seq answered", kind="integer"),
            "velocity": _arr("slot set-points S1,S2,S3,E,W,S4", 6, "rad/s"),
            "zero": {"type": "boolean", "description": "zeros sent because not ACTIVE or faulted"}})),
        "/patient/signals": ("armbridge.PatientSignals", _schema("armbridge.PatientSignals", {
            "seq": _num("ARM_TRANSDUCER.seq", kind="integer"),
            dev: _t("device time", legacy),
            "raw": _arr("raw ADC counts", 4, kind="integer"), "u": _arr("u1, u2, u3 normalised", 3),
            "v_w": _num("wrist speed", "m/s"), "phi": _num("azimuth", "rad"), "theta": _num("elevation", "rad"),
            "buttons": _num("ARM_BUTTONS", kind="integer"), "selector": {"type": "string"},
            "valid": {"type": "boolean"}, "reason": {"type": "string"}})),
        "/synergy/status": ("armbridge.SynergyStatus", _schema("armbridge.SynergyStatus", {
            "mode": {"type": "string"}, "memory": {"type": "object"}, "references": {"type": "object"},
            "wrist_velocity": _arr("commanded wrist velocity", 3, "m/s"),
            "scale": _num("scale factor in [0, 1]"), "limit": {"type": "string"}, "reason": {"type": "string"}})),
        "/bridge/state": ("armbridge.BridgeState", _schema("armbridge.BridgeState", {
            "state": {"type": "string"}, "previous": {"type": "string"}, "event": {"type": "string"},
            "reason": {"type": "string"}})),
        "/bridge/timing": ("armbridge.Timing", _schema("armbridge.Timing", {
            "state_seq": _num("state answered", kind="integer"), rx: _t("receive", legacy),
            tx: _t("send", legacy), "latency_ns": _num("tx - rx", "ns", "integer"),
            "late": {"type": "boolean"}})),
        "/link/stats": ("armbridge.LinkStats", _schema("armbridge.LinkStats", {
            "link": {"type": "string"}, "up": {"type": "boolean"},
            **{k: _num(k, kind="integer") for k in ("bytes_in", "bytes_out", "frames_in", "frames_out",
                                                      "crc_errors", "seq_gaps", "signature_rejects",
                                                      "reconnects", "dropped_by_recorder")}})),
        "/tf": ("foxglove.FrameTransforms", _schema("foxglove.FrameTransforms", {
            "transforms": {"type": "array", "items": {"type": "object"}}})),
    }


SCHEMAS = _schemas(legacy=False)


@dataclass
class SessionSpec:
    """What to generate. Segment lengths are in ticks (1 tick = 1/rate_hz s)."""

    rate_hz: float = 1000.0
    idle: int = 300              # STOP / DISARMED ticks before the first ACTIVE
    seg: tuple[int, int, int, int, int] = (1500, 1000, 700, 1000, 1000)
    fault_ticks: int = 500       # ticks between FAULT and ACTIVE again (DISARMED at half)
    speed: float = 0.08          # wrist speed, m/s (ramped in/out over `ramp` s)
    ramp: float = 0.1
    tang_err_rad: tuple[float, float] = (math.radians(1.0), math.radians(3.0))
    drift_rate: tuple[float, float] = (math.radians(3.0), math.radians(1.5))  # rad/s
    bias: tuple[float, ...] = (0.001, -0.002, 0.0, 0.003, 0.0015, 0.0)  # set-point - next measured
    late_ticks: tuple[int, ...] = (400, 401, 1200, 2000, 3333, 4500, 5555, 6100)
    limited: dict = field(default_factory=lambda: {"joint_velocity": (1000, 1100),
                                                   "workspace_edge": (2500, 2550)})
    raw: bool = True             # write /mavlink/* frames
    tf_every: int = 20
    seed: int = 1
    t0_ns: int = 1_765_650_000_000_000_000
    legacy_times: bool = False   # absolute times as integer ns, as recordings before time objects had


@dataclass
class Truth:
    """Ground truth per tick (arrays of length n) and per session."""

    t_host_ns: np.ndarray
    t_dev_ns: np.ndarray
    q: np.ndarray
    wrist: np.ndarray
    mode: np.ndarray
    state: np.ndarray
    latency_ns: np.ndarray
    segments: list           # (mode, start tick, end tick exclusive)
    spec: SessionSpec
    messages: dict           # topic -> count written


def wrist_position(q: np.ndarray, a: float = A_M, l: float = L_M) -> np.ndarray:
    """Equation A.1 (corrected)."""
    gs, bs, ge = q[..., 0], q[..., 1], q[..., 3]
    R = 2 * a + 2 * l * np.cos(ge / 2)
    rho = a + np.cos(bs) * R
    return np.stack([np.cos(gs) * rho, np.sin(gs) * rho, -np.sin(bs) * R], axis=-1)


def _ik(p: np.ndarray, a: float = A_M, l: float = L_M):
    gs = np.arctan2(p[:, 1], p[:, 0])
    rho = np.hypot(p[:, 0], p[:, 1])
    R = np.hypot(rho - a, p[:, 2])
    bs = np.arctan2(-p[:, 2], rho - a)
    c = (R - 2 * a) / (2 * l)
    if np.any(c <= 0.05) or np.any(c >= 0.999):
        raise ValueError("synthetic path leaves the workspace")
    return gs, bs, 2 * np.arccos(c)


def _c1(phi, theta, gs, bs, ge):
    x1 = np.cos(bs) * np.cos(phi - gs) * np.cos(theta) + np.sin(bs) * np.sin(theta)
    y1 = np.sin(phi - gs) * np.cos(theta)
    z1 = np.sin(bs) * np.cos(phi - gs) * np.cos(theta) - np.cos(bs) * np.sin(theta)
    return np.arctan2(z1, y1), np.arccos(np.clip(x1, -1, 1)) - ge / 2


def _ramp(n: int, dt: float, speed: float, ramp: float) -> np.ndarray:
    t = np.arange(n) * dt
    T = n * dt
    up = np.clip(t / ramp, 0, 1)
    down = np.clip((T - t) / ramp, 0, 1)
    return speed * np.minimum(up, down)


def build_truth(spec: SessionSpec):
    """Per-tick ground truth: q, mode, daemon state, signals (phi, theta, v_w), limit."""
    rng = np.random.default_rng(spec.seed)
    dt = 1.0 / spec.rate_hz
    s1, s2, s3, s4, s5 = spec.seg
    plan = [("STOP", spec.idle), ("TANGENTIAL", s1), ("TRANSLATORY", s2), ("FIXED_HAND", s3),
            ("STOP", spec.fault_ticks), ("TRANSLATORY", s4), ("TANGENTIAL", s5)]
    n = sum(k for _, k in plan)
    mode = np.empty(n, dtype="U11")
    speed = np.zeros(n)
    phi = np.zeros(n)
    theta = np.zeros(n)
    segments = []
    k = 0
    # wrist direction programme per segment: (phi0, omega_phi rad/s, theta0)
    dirs = [None, (1.2, 1.5, 0.3), (2.8, 0.0, -0.2), (-1.8, 0.0, 0.1), None, (0.0, 0.0, 0.25),
            (-2.0, -1.2, -0.3)]
    for (m, ln), d in zip(plan, dirs):
        mode[k:k + ln] = m
        segments.append((m, k, k + ln))
        if d is not None:
            tt = np.arange(ln) * dt
            phi[k:k + ln] = d[0] + d[1] * tt
            theta[k:k + ln] = d[2]
            speed[k:k + ln] = _ramp(ln, dt, spec.speed, spec.ramp)
        k += ln
    direction = np.stack([np.cos(phi) * np.cos(theta), np.sin(phi) * np.cos(theta), -np.sin(theta)], 1)
    q_start = np.array([0.3, 0.4, 0.2, 1.8, 0.3])
    p = np.empty((n, 3))
    p[0] = wrist_position(q_start)
    steps = speed[:, None] * direction * dt
    p[1:] = p[0] + np.cumsum(steps[:-1], axis=0)  # p[k+1] = p[k] + v_k dt
    gs, bs, ge = _ik(p)
    q = np.zeros((n, 5))
    q[:, 0], q[:, 1], q[:, 3] = gs, bs, ge
    alpha = np.full(n, q_start[2])
    gw = np.full(n, q_start[4])
    t_seg = np.zeros(n)
    for i, (m, a0, a1) in enumerate(segments):
        t_seg[a0:a1] = np.arange(a1 - a0) * dt
        if m == "TANGENTIAL":
            err = spec.tang_err_rad[0 if a0 < n // 2 else 1]
            al, g = _c1(phi[a0:a1], theta[a0:a1], gs[a0:a1], bs[a0:a1], ge[a0:a1])
            alpha[a0:a1], gw[a0:a1] = al, g + err
        elif m == "TRANSLATORY":
            rate = spec.drift_rate[0 if a0 < n // 2 else 1]
            al, g = _c1(phi[a0], theta[a0], gs[a0:a1], bs[a0:a1], ge[a0:a1])
            alpha[a0:a1], gw[a0:a1] = al, g + rate * t_seg[a0:a1]
        else:  # FIXED_HAND and STOP hold alpha_s, gamma_w where the previous segment left them
            alpha[a0:a1], gw[a0:a1] = alpha[a0 - 1] if a0 else alpha[0], gw[a0 - 1] if a0 else gw[0]
    q[:, 2], q[:, 4] = np.unwrap(alpha), gw  # the real joint turns continuously, atan2 wraps
    # Measured velocity: central difference of the true q over device time.
    qd = np.gradient(q, dt, axis=0)
    # Daemon state per tick
    f0 = segments[4][1]
    state = np.empty(n, dtype="U12")
    state[:] = "ACTIVE"
    state[: spec.idle] = "DISARMED"
    state[:50] = "DISCONNECTED"
    state[f0: f0 + spec.fault_ticks // 2] = "FAULT"
    state[f0 + spec.fault_ticks // 2: f0 + spec.fault_ticks] = "DISARMED"
    jitter = rng.integers(-20_000, 20_000, n)
    jitter[0] = 0
    t_host = spec.t0_ns + np.round(np.arange(n) * dt * 1e9).astype(np.int64) + jitter
    t_dev = 5_000_000_000 + np.round(np.arange(n) * dt * 1e9).astype(np.int64)
    latency = rng.integers(150_000, 600_000, n)
    for lt in spec.late_ticks:
        if lt < n:
            latency[lt] = 1_200_000 + 100_000 * (lt % 17)
    return dict(n=n, q=q, qd=qd, mode=mode, state=state, phi=phi, theta=theta, speed=speed,
                wrist=p, t_host=t_host, t_dev=t_dev, latency=latency, segments=segments, rng=rng)


class _Packer:
    def __init__(self, sysid: int, compid: int):
        self.mav = armlink.MAVLink(None, sysid, compid)

    def pack(self, msg) -> bytes:
        raw = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return bytes(raw)


def write_session(path: str | Path, spec: SessionSpec | None = None, *, chunk_size: int = 1024 * 1024,
                  compression: CompressionType = CompressionType.ZSTD) -> Truth:
    """Write the synthetic session to `path`; return the ground truth."""
    spec = spec or SessionSpec()
    g = build_truth(spec)
    n, q, qd = g["n"], g["q"], g["qd"]
    t_host, t_dev, latency, rng = g["t_host"], g["t_dev"], g["latency"], g["rng"]
    counts = {}
    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=chunk_size, compression=compression)
        w.start(profile="", library="armbridge 0.1.0")
        ch = {}
        for topic, (name, schema) in _schemas(spec.legacy_times).items():
            sid = w.register_schema(name=name, encoding="jsonschema", data=schema)
            ch[topic] = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        raw_topics = ["/mavlink/rx/arm", "/mavlink/tx/arm", "/mavlink/rx/transducer"]
        if spec.raw:
            for topic in raw_topics:
                ch[topic] = w.register_channel(topic=topic, message_encoding="mavlink", schema_id=0)
        w.add_metadata("armbridge", {
            "version": "0.1.0", "dialect_hash": "0" * 64, "started_utc": "2025-12-13T18:20:00Z",
            "config_toml": CONFIG_TOML, "calibration": json.dumps({"counts_per_rev": 4096, "gear_ratio": 100})})
        w.add_metadata("geometry", {"a": repr(A_M), "l": repr(L_M), "limits": json.dumps(LIMITS)})
        w.add_attachment(log_time=int(t_host[0]), create_time=int(t_host[0]), name="config.toml",
                         media_type="application/toml", data=CONFIG_TOML.encode())

        def put(topic, t, obj, pub=None):
            data = obj if isinstance(obj, bytes) else json.dumps(obj, separators=(",", ":")).encode()
            w.add_message(ch[topic], log_time=int(t), publish_time=int(t if pub is None else pub),
                          data=data, sequence=counts.get(topic, 0))
            counts[topic] = counts.get(topic, 0) + 1

        arm, tdb, host = _Packer(1, 1), _Packer(1, 158), _Packer(1, 191)
        stamp = int if spec.legacy_times else seconds_nanos
        dev_key, rx_key, tx_key = ("t_device_ns", "rx_ns", "tx_ns") if spec.legacy_times else \
            ("t_device", "t_rx", "t_tx")
        states = g["state"]
        prev_state = ""
        bias = np.array(spec.bias)
        stats = {"arm": dict.fromkeys(("bytes_in", "bytes_out", "frames_in", "frames_out", "crc_errors",
                                       "seq_gaps", "signature_rejects", "reconnects",
                                       "dropped_by_recorder"), 0),
                 "transducer": dict.fromkeys(("bytes_in", "bytes_out", "frames_in", "frames_out",
                                              "crc_errors", "seq_gaps", "signature_rejects",
                                              "reconnects", "dropped_by_recorder"), 0)}
        # Link faults at known ticks: (tick, link, counter, increment)
        link_events = [(700, "arm", "crc_errors", 2), (2100, "arm", "seq_gaps", 3),
                       (3100, "transducer", "crc_errors", 1), (3600, "arm", "reconnects", 1),
                       (4800, "transducer", "seq_gaps", 5)]
        lim = np.full(n, "none", dtype="U20")
        for name, (a0, a1) in spec.limited.items():
            lim[a0:min(a1, n)] = name
        mode = g["mode"]
        for k in range(n):
            th = int(t_host[k])
            st = states[k]
            if st != prev_state:
                event = "fault" if st == "FAULT" else "transition"
                reason = {"DISCONNECTED": "no heartbeat yet", "DISARMED": "links up" if prev_state ==
                          "DISCONNECTED" else "operator disarm cleared the fault",
                          "ACTIVE": "arm request accepted", "FAULT": "joint_position: E at limit"}[st]
                put("/bridge/state", th, {"state": st, "previous": prev_state, "event": event,
                                          "reason": reason})
                prev_state = st
            if k == 150:
                put("/bridge/state", th, {"state": "DISARMED", "previous": "DISARMED",
                                          "event": "arm_refused", "reason": "selector not at STOP"})
            for tk, link, ctr, inc in link_events:
                if tk == k:
                    stats[link][ctr] += inc
            pos = q[k]
            vel = qd[k]
            s4p, s4v = -pos[3] / 2, -vel[3] / 2
            pos6 = np.append(pos, s4p)
            vel6 = np.append(vel, s4v)
            if spec.raw:
                frame = arm.pack(armlink.MAVLink_arm_joint_state_message(
                    int(t_dev[k] // 1000), int(t_host[k - 1] // 1000) if k else 0,
                    [int(round(x * COUNTS_PER_RAD)) for x in pos6],
                    [float(x * COUNTS_PER_RAD) for x in vel6], k, max(k - 1, 0), [0] * 6))
                put("/mavlink/rx/arm", th, frame)
                stats["arm"]["frames_in"] += 1
                stats["arm"]["bytes_in"] += len(frame)
                if k % int(spec.rate_hz) == 0:
                    put("/mavlink/rx/arm", th + 1000, arm.pack(armlink.MAVLink_heartbeat_message(
                        armlink.MAV_TYPE_GENERIC, armlink.MAV_AUTOPILOT_GENERIC, 0, 0, 4, 3)))
                    put("/mavlink/tx/arm", th + 2000, host.pack(armlink.MAVLink_heartbeat_message(
                        armlink.MAV_TYPE_ONBOARD_CONTROLLER, armlink.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)))
            put("/arm/joint_state", th, {
                "seq": k, dev_key: stamp(int(t_dev[k])), "position": pos.tolist(), "velocity": vel.tolist(),
                "s4_position": float(s4p), "s4_velocity": float(s4v), "flags": [0] * 6,
                "setpoint_seq": max(k - 1, 0)}, pub=int(t_dev[k]))
            # patient signals
            ts = th + 10_000
            active = st == "ACTIVE"
            v_w = g["speed"][k] if active else 0.0
            u1 = v_w / 0.15
            u2 = g["phi"][k] / (math.pi / 2)
            u3 = g["theta"][k] / (math.pi / 2)
            raw = [int(np.clip(32768 + u * 16384, 0, 65535)) for u in (u1, u2, u3, 0.0)]
            sel = mode[k]
            if spec.raw:
                frame = tdb.pack(armlink.MAVLink_arm_transducer_message(
                    int(t_dev[k] // 1000), raw, k, 0, MovementType[sel]))
                put("/mavlink/rx/transducer", ts, frame)
                stats["transducer"]["frames_in"] += 1
                stats["transducer"]["bytes_in"] += len(frame)
            put("/patient/signals", ts, {
                "seq": k, dev_key: stamp(int(t_dev[k])), "raw": raw, "u": [u1, u2, u3], "v_w": v_w,
                "phi": float(g["phi"][k]), "theta": float(g["theta"][k]), "buttons": 0, "selector": sel,
                "valid": True, "reason": ""}, pub=int(t_dev[k]))
            m = mode[k] if active else "STOP"
            wv = (v_w * np.array([math.cos(g["phi"][k]) * math.cos(g["theta"][k]),
                                  math.sin(g["phi"][k]) * math.cos(g["theta"][k]),
                                  -math.sin(g["theta"][k])])).tolist()
            held = m in ("TRANSLATORY", "FIXED_HAND")
            put("/synergy/status", th + 100_000, {
                "mode": m,
                "memory": {"phi": float(g["phi"][k]) if held else None,
                           "theta": float(g["theta"][k]) if held else None,
                           "alpha_s": float(pos[2]) if m == "FIXED_HAND" else None,
                           "gamma_w": float(pos[4]) if m == "FIXED_HAND" else None},
                "references": {"alpha_s": float(pos[2]), "gamma_w": float(pos[4])},
                "wrist_velocity": wv, "scale": 0.8 if lim[k] != "none" else 1.0, "limit": str(lim[k]),
                "reason": ""})
            # set-point answering state k: the next state's measured velocity plus the bias
            zero = not active
            nxt = np.append(qd[min(k + 1, n - 1)], -qd[min(k + 1, n - 1)][3] / 2)
            sp = np.zeros(6) if zero else nxt + bias + rng.normal(0, 1e-4, 6)
            if not zero:
                sp[5] = 0.0  # S4 coupled: its set-point is 0
            tx = th + int(latency[k])
            if spec.raw:
                frame = host.pack(armlink.MAVLink_arm_setpoint_message(
                    tx // 1000, int(t_dev[k] // 1000), [float(x) for x in sp], k, k, 1, 1))
                put("/mavlink/tx/arm", tx, frame)
                stats["arm"]["frames_out"] += 1
                stats["arm"]["bytes_out"] += len(frame)
            put("/arm/setpoint", tx, {"seq": k, "state_seq": k, "velocity": sp.tolist(), "zero": zero})
            put("/bridge/timing", tx, {"state_seq": k, rx_key: stamp(th), tx_key: stamp(tx),
                                       "latency_ns": int(latency[k]), "late": bool(latency[k] > 1_000_000)})
            if k % spec.tf_every == 0:
                put("/tf", th + 200_000, _tf(th, pos))
            if k % int(spec.rate_hz) == int(spec.rate_hz) - 1:
                for link in ("arm", "transducer"):
                    put("/link/stats", tx + 1000, {"link": link, "up": True, **stats[link]})
        w.finish()
    return Truth(t_host_ns=t_host, t_dev_ns=t_dev, q=q, wrist=g["wrist"], mode=mode, state=states,
                 latency_ns=latency, segments=g["segments"], spec=spec, messages=counts)


def _quat(axis: str, ang: float) -> dict:
    s, c = math.sin(ang / 2), math.cos(ang / 2)
    return {"x": s if axis == "x" else 0.0, "y": s if axis == "y" else 0.0, "z": s if axis == "z" else 0.0,
            "w": c}


def _tf(t_ns: int, q) -> dict:
    """The chain world -> s1 -> s2 -> s3 -> elbow -> wrist -> hand as foxglove FrameTransforms."""
    gs, bs, al, ge, gw = (float(x) for x in q)
    links = [("world", "s1", (0, 0, 0), _quat("z", gs)), ("s1", "s2", (A_M, 0, 0), _quat("y", bs)),
             ("s2", "s3", (A_M, 0, 0), _quat("x", al)),
             ("s3", "elbow", (A_M + L_M * math.cos(ge / 2), -L_M * math.sin(ge / 2), 0), _quat("z", -ge / 2)),
             ("elbow", "wrist", (L_M * math.cos(ge), L_M * math.sin(ge), 0), _quat("z", ge)),
             ("wrist", "hand", (0.0, 0.0, 0.0), _quat("z", gw))]
    return {"transforms": [{"timestamp": {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000},
                            "parent_frame_id": p, "child_frame_id": c,
                            "translation": {"x": tr[0], "y": tr[1], "z": tr[2]}, "rotation": rot}
                           for p, c, tr, rot in links]}
