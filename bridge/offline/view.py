"""`armbridge view FILE [--save OUT.rrd | --spawn | --serve]`: a session as a Rerun recording.

Entities (timeline "time", host log time):
    arm/links         LineStrips3D  S1 - S2 - S3 - S4 - elbow - wrist - hand tip, per joint state (decimated)
    arm/wrist         Points3D      the wrist now;  arm/wrist_path  LineStrips3D (static) the whole path
    arm/velocity      Arrows3D      measured wrist velocity (x 1 s, m) from the wrist
    arm/hand          Arrows3D      hand direction (0.1 m) from the wrist
    signals/{u1,u2,u3,v_w,phi,theta}, joints/{gamma_s,...}, setpoint/{S1..S4}, timing/latency_us,
    synergy/scale     Scalars
    bridge/state      TextLog       daemon state transitions and faults
    scene/table       Boxes3D       (static) the simulator's table, when the recording has a scene
    scene/mouth, scene/targets  Points3D (static); scene/cup LineStrips3D the held cup's axis (bottom -> top)

Everything goes through `rr.send_columns` (one call per entity), because a row-wise `rr.log` costs
tens to hundreds of µs and an hour at 1 kHz has millions of rows.
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import sys
import time
from types import SimpleNamespace
from pathlib import Path

import numpy as np

from armbridge import topics
from armbridge.offline.recording import RecordingError, Session, load_session

log = logging.getLogger(__name__)

VIEW_TOPICS = (topics.JOINT_STATE, topics.SETPOINT, topics.PATIENT_SIGNALS, topics.SYNERGY_STATUS,
               topics.BRIDGE_STATE, topics.BRIDGE_TIMING)
Q_NAMES = ("gamma_s", "beta_s", "alpha_s", "gamma_e", "gamma_w")
SLOTS = ("S1", "S2", "S3", "E", "W", "S4")
HAND_LENGTH_M = 0.1


def chain_points(q: np.ndarray, a: float, l: float) -> np.ndarray:
    """(n, 7, 3) points S1, S2, S3, S4, elbow, wrist, hand tip, from armbridge.synergy's forward kinematics."""
    from armbridge.synergy.geometry import frames

    pos, rot = frames(q, SimpleNamespace(a=float(a), l=float(l)))
    tip = pos[:, 5] + HAND_LENGTH_M * rot[:, 6, :, 0]
    return np.concatenate([pos[:, :6], tip[:, None, :]], axis=1)


def _every(n: int, t_ns: np.ndarray, rate_hz: float) -> np.ndarray:
    """Indices decimating samples to about rate_hz (by time)."""
    if n == 0 or rate_hz <= 0:
        return np.arange(n)
    bucket = ((t_ns - t_ns[0]) * rate_hz // 1_000_000_000).astype(np.int64)
    return np.nonzero(np.diff(np.concatenate([[-1], bucket])) > 0)[0]


def _device_time_ns(js: dict) -> np.ndarray | None:
    """The joint states' device time (int ns, either form of recording: topics.ns_columns); None when a
    state lacks it or it goes back (a reboot in the session: the host's clock is used instead)."""
    t = topics.ns_columns(topics.JOINT_STATE, js).get("t_device_ns")
    if t is None:
        return None
    t = np.asarray(t)
    return t if t.dtype.kind in "iu" and len(t) and np.all(np.diff(t) >= 0) else None


def build(session: Session, rec, rate_3d_hz: float = 50.0) -> dict[str, int]:
    """Send the session to the Rerun recording stream `rec` in columns; returns rows per entity."""
    import rerun as rr

    rows: dict[str, int] = {}

    def tcol(t_ns):
        return [rr.TimeColumn("time", timestamp=np.asarray(t_ns, dtype=np.int64).astype("datetime64[ns]"))]

    def scalars(path, t_ns, values):
        values = np.asarray(values, dtype=np.float64)
        if len(values):
            rr.send_columns(path, indexes=tcol(t_ns), columns=rr.Scalars.columns(scalars=values), recording=rec)
            rows[path] = len(values)

    js = session.topics.get(topics.JOINT_STATE)
    g = session.geometry
    if js is not None and len(js["log_time_ns"]):
        t = js["log_time_ns"]
        for i, name in enumerate(Q_NAMES):
            scalars(f"joints/{name}", t, js["position"][:, i])
        if g.a is not None and g.l is not None:
            ok = np.all(np.isfinite(js["position"]), axis=1)
            q, tq = js["position"][ok], t[ok]
            pts_all = chain_points(q, g.a, g.l)
            wrist = pts_all[:, 5]
            ts = (tq - tq[0]) / 1e9
            vel = np.gradient(wrist, ts, axis=0) if len(ts) > 2 and np.all(np.diff(ts) > 0) else np.zeros_like(wrist)
            # decimated on the device's clock where the recording has it: a lockstep evaluation runs many
            # times faster than real time, and on the host's clock its 3D view would hold a handful of poses
            t_dev = _device_time_ns(js)
            sel = _every(len(tq), tq if t_dev is None else t_dev[ok], rate_3d_hz)
            pts = pts_all[sel]
            rr.send_columns("arm/links", indexes=tcol(tq[sel]),
                            columns=rr.LineStrips3D.columns(strips=pts), recording=rec)
            rr.send_columns("arm/wrist", indexes=tcol(tq[sel]),
                            columns=rr.Points3D.columns(positions=pts[:, 5]), recording=rec)
            rr.send_columns("arm/velocity", indexes=tcol(tq[sel]),
                            columns=rr.Arrows3D.columns(origins=pts[:, 5], vectors=vel[sel]), recording=rec)
            rr.send_columns("arm/hand", indexes=tcol(tq[sel]),
                            columns=rr.Arrows3D.columns(origins=pts[:, 5], vectors=pts[:, 6] - pts[:, 5]),
                            recording=rec)
            rr.log("arm/wrist_path", rr.LineStrips3D([wrist[_every(len(tq), tq, 200.0)]]), static=True,
                   recording=rec)
            for k in ("arm/links", "arm/wrist", "arm/velocity", "arm/hand"):
                rows[k] = len(sel)
            rows["arm/wrist_path"] = 1
            scene = _scene(session)
            if scene is not None:
                rows.update(_send_scene(rr, rec, scene, tq[sel], pts_all[sel], tcol))
    ps = session.topics.get(topics.PATIENT_SIGNALS)
    if ps is not None and len(ps["log_time_ns"]):
        t = ps["log_time_ns"]
        if "u" in ps:
            for i in range(ps["u"].shape[1]):
                scalars(f"signals/u{i + 1}", t, ps["u"][:, i])
        for k in ("v_w", "phi", "theta"):
            if k in ps:
                scalars(f"signals/{k}", t, ps[k])
    sp = session.topics.get(topics.SETPOINT)
    if sp is not None and len(sp["log_time_ns"]):
        for i in range(min(6, sp["velocity"].shape[1])):
            scalars(f"setpoint/{SLOTS[i]}", sp["log_time_ns"], sp["velocity"][:, i])
    tm = session.topics.get(topics.BRIDGE_TIMING)
    if tm is not None and len(tm["log_time_ns"]):
        scalars("timing/latency_us", tm["log_time_ns"], tm["latency_ns"] / 1e3)
    st = session.topics.get(topics.SYNERGY_STATUS)
    if st is not None and len(st["log_time_ns"]) and "scale" in st:
        scalars("synergy/scale", st["log_time_ns"], st["scale"])
    bs = session.topics.get(topics.BRIDGE_STATE)
    if bs is not None and len(bs["log_time_ns"]):
        text = [f"{p} -> {s} ({e}): {r}" for p, s, e, r in zip(bs["previous"], bs["state"], bs["event"], bs["reason"])]
        levels = ["ERROR" if s == "FAULT" or e == "fault" else "INFO" for s, e in zip(bs["state"], bs["event"])]
        rr.send_columns("bridge/state", indexes=tcol(bs["log_time_ns"]),
                        columns=rr.TextLog.columns(text=text, level=levels), recording=rec)
        rows["bridge/state"] = len(text)
    return rows


def _scene(session: Session) -> dict | None:
    """The scene's numbers from the recording's "scene" metadata record (None: none, or unreadable)."""
    import json

    text = session.metadata.get(topics.METADATA_SCENE, {}).get("scene")
    if not text:
        return None
    try:
        return json.loads(text)
    except ValueError as err:
        log.warning("bad scene metadata: %s", err)
        return None


def _send_scene(rr, rec, scene: dict, t_ns, pts, tcol) -> dict[str, int]:
    """The scene: table, mouth and targets static, the cup's axis along the hand at the arm's samples."""
    (cx, cy), (hx, hy), th = scene["table_centre_xy"], scene["table_half_xy"], scene["table_thickness"]
    rr.log("scene/table", rr.Boxes3D(centers=[[cx, cy, scene["table_top_z"] - th / 2]],
                                     half_sizes=[[hx, hy, th / 2]], colors=[[140, 100, 75]]), static=True, recording=rec)
    rr.log("scene/mouth", rr.Points3D([scene["mouth"]], radii=0.02, colors=[[230, 50, 50]]), static=True, recording=rec)
    rr.log("scene/targets", rr.Points3D(scene["targets"] or np.zeros((0, 3)), radii=0.015, colors=[[25, 200, 50]]),
           static=True, recording=rec)
    u = pts[:, 6] - pts[:, 5]
    u = u / np.linalg.norm(u, axis=1, keepdims=True)
    c, hh = scene["cup_centre_x"], scene["cup_half_height"]
    strips = np.stack([pts[:, 5] + (c - hh) * u, pts[:, 5] + (c + hh) * u], axis=1)
    rr.send_columns("scene/cup", indexes=tcol(t_ns), columns=rr.LineStrips3D.columns(strips=strips), recording=rec)
    return {"scene/table": 1, "scene/mouth": 1, "scene/targets": 1, "scene/cup": len(strips)}


def viewer_unavailable() -> str:
    """Why a Rerun Viewer cannot be spawned here ("" when it can): rerun's spawn runs the `rerun`
    executable from PATH, and on Linux a window needs $DISPLAY or $WAYLAND_DISPLAY."""
    if shutil.which("rerun") is None:
        return "no Rerun Viewer (the `rerun` executable is not on PATH)"
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return "no display (neither DISPLAY nor WAYLAND_DISPLAY is set)"
    return ""


def cli(argv: list[str], prog: str = "armbridge view") -> int:
    ap = argparse.ArgumentParser(prog=prog, description="Show a session in Rerun (3D arm, trails, time series). "
                                 "Exit 0 ok, 1 a damaged recording (what is readable is shown) or no viewer "
                                 "could be shown (no `rerun` on PATH, no display: use --save or --serve), "
                                 "2 bad arguments or not a recording.")
    ap.add_argument("file", metavar="FILE", help="MCAP recording")
    out = ap.add_mutually_exclusive_group()
    out.add_argument("--save", metavar="OUT.rrd", help="write a .rrd file instead of showing it")
    out.add_argument("--spawn", action="store_true", help="spawn a Rerun viewer (the default)")
    out.add_argument("--serve", action="store_true", help="serve over gRPC for a viewer to connect; Ctrl-C stops")
    ap.add_argument("--rate-3d", type=float, default=50.0, metavar="HZ", help="3D arm rate (default 50 Hz)")
    args = ap.parse_args(argv)
    if args.save:
        d = Path(args.save).resolve().parent
        if not d.is_dir():
            print(f"{prog}: error: --save {args.save}: directory {d} does not exist", file=sys.stderr)
            return 2
    spawn = not args.save and not args.serve
    if spawn:
        why = viewer_unavailable()
        if why:
            print(f"{prog}: cannot show {args.file}: {why}; write a file with --save OUT.rrd (open it with "
                  "`rerun OUT.rrd` where there is a screen) or serve it with --serve", file=sys.stderr)
            return 1
    try:
        session = load_session(args.file, topics=VIEW_TOPICS, progress=sys.stderr.isatty())
    except RecordingError as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        return 2
    for e in session.errors:
        print(f"{prog}: {args.file}: damaged recording, showing what is readable: {e}", file=sys.stderr)
    import rerun as rr

    rec = rr.RecordingStream("armbridge", recording_id=Path(args.file).stem)
    try:
        if args.save:
            rec.save(args.save)
        elif args.serve:
            uri = rec.serve_grpc()
            print(f"serving: {uri}  (connect with: rerun {uri})", flush=True)
        else:
            rec.spawn()
        rows = build(session, rec, rate_3d_hz=args.rate_3d)
        log.info("sent %s", rows)
        rec.flush()
    except RuntimeError as err:  # the viewer died or never listened (gRPC timeout): say so in one line
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        print(f"{prog}: cannot show {args.file}: the Rerun Viewer did not take the recording ({first}); "
              "use --save OUT.rrd or --serve", file=sys.stderr)
        return 1
    if args.serve:
        try:
            while True:
                time.sleep(1)
        except KeyboardInterrupt:
            pass
    if args.save:
        rec.disconnect()
        print(f"wrote {args.save} ({sum(rows.values())} rows, {len(rows)} entities)")
    return 1 if session.errors else 0
