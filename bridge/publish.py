"""What a recording holds, built in one place: pure functions from a tick's data to the typed topics'
messages, and the recording's metadata, used by the daemon (armbridge.daemon.loop) and by replay's what-if
recordings (armbridge.offline.replay), so the two cannot drift apart.

    for topic, log_time_ns, message, publish_time_ns in tick_messages(js, sample, out, ...):
        recorder.write(topic, log_time_ns, message, publish_time_ns=publish_time_ns)

armbridge.topics holds the names and schemas, logs/README.md what every field means. Floats that may be
non-finite are left to the encoder (armbridge.topics.encode writes them as null).
"""

from __future__ import annotations

import json
import math
from typing import Iterator

from armbridge import __version__, topics
from armbridge.config import to_toml
from armbridge.synergy import FRAME_NAMES, MovementType, hand_direction, relative_frames
from armbridge.drivers.dialect import dialect_hash

MEMORY_KEYS = ("phi", "theta", "alpha_s", "gamma_w")
REFERENCE_KEYS = ("alpha_s", "gamma_w")
#: ARM_SELECTOR value (= MovementType value) -> name
_MOVEMENT_NAMES = {m.value: m.name for m in MovementType}
_TF_NAMES = ("world",) + tuple(FRAME_NAMES)


def movement_name(value) -> str:
    """The name of a movement type (MovementType or an ARM_SELECTOR value); a selector out of range as its
    number (recorded as received)."""
    return _MOVEMENT_NAMES.get(value, str(value))


def publish_time_ns(device_ns: int, host_ns: int) -> int:
    """MCAP publish time: the device time when it fits an MCAP timestamp, else the host time (a device
    time of 2**64 ns or more, forged or broken, must not cost the record: the value stays in its JSON)."""
    return device_ns if 0 <= device_ns < 1 << 63 else host_ns


def _num(x):
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


# ---- one tick --------------------------------------------------------------------------------------
def joint_state(js) -> dict:
    """/arm/joint_state of a armbridge.drivers.motor_controller.JointState."""
    pos, vel = js.position_rad, js.velocity_rad_s
    return {"seq": js.seq, "t_device": topics.seconds_nanos(js.time_ns), "position": list(pos[:5]),
            "velocity": list(vel[:5]), "s4_position": pos[5], "s4_velocity": float(vel[5]),
            "flags": list(js.flags), "setpoint_seq": js.setpoint_seq}


def setpoint(seq: int, state_seq: int, velocity, zero: bool) -> dict:
    """/arm/setpoint: the 6 velocities sent (rad/s), `zero` when the bridge was not ACTIVE."""
    return {"seq": seq, "state_seq": state_seq, "velocity": [float(v) for v in velocity], "zero": bool(zero)}


def patient_signals(sample, out) -> dict:
    """/patient/signals: a armbridge.drivers.transducer_board sample and what the synergy level made of it."""
    return {"seq": sample.seq, "t_device": topics.seconds_nanos(sample.time_ns), "raw": list(sample.channels),
            "u": [float(x) for x in out.u], "v_w": float(out.v_w), "phi": float(out.phi),
            "theta": float(out.theta), "buttons": sample.buttons, "selector": movement_name(sample.selector),
            "valid": bool(out.signal_valid), "reason": "" if out.signal_valid else out.reason}


def _status(mode: str, memory, references, wrist_velocity, scale, limit: str, reason: str) -> dict:
    return {"mode": mode, "memory": {k: _num(memory.get(k)) for k in MEMORY_KEYS},
            "references": {k: _num(references.get(k)) for k in REFERENCE_KEYS},
            "wrist_velocity": [float(x) for x in wrist_velocity], "scale": float(scale), "limit": limit,
            "reason": reason}


def synergy_status(out) -> dict:
    """/synergy/status of one armbridge.synergy.SynergyOutput."""
    return _status(movement_name(out.mode), out.memory or {}, out.references or {}, out.wrist_velocity,
                   out.scale, out.limit, out.reason)


def synergy_status_rows(outs: dict) -> Iterator[dict]:
    """/synergy/status of each tick of armbridge.synergy.step_batch's named output arrays: the same messages
    `synergy_status` makes of the same ticks stepped one by one."""
    for k in range(len(outs["mode"])):
        yield _status(movement_name(int(outs["mode"][k])),
                      {key: outs["memory_" + key][k] for key in MEMORY_KEYS},
                      {key: outs["ref_" + key][k] for key in REFERENCE_KEYS},
                      outs["wrist_velocity"][k], outs["scale"][k], str(outs["limit"][k]), str(outs["reason"][k]))


def timing(state_seq: int, t_rx_ns: int, t_tx_ns: int, late: bool) -> dict:
    """/bridge/timing: receive -> send latency of one tick."""
    return {"state_seq": state_seq, "t_rx": topics.seconds_nanos(t_rx_ns), "t_tx": topics.seconds_nanos(t_tx_ns),
            "latency_ns": t_tx_ns - t_rx_ns, "late": bool(late)}


def tick_messages(js, sample, out, *, seq: int, velocity, active: bool, t_rx_ns: int, t_tx_ns: int,
                  late: bool) -> list[tuple[str, int, dict, int]]:
    """(topic, log time ns, message, publish time ns) of everything one tick records except /tf (which
    the daemon paces, `frame_transforms`): the joint state received at t_rx_ns, the set-point `seq` with
    `velocity` sent at t_tx_ns, the latest transducer `sample` (None: none yet) and the step's `out`."""
    msgs = [(topics.JOINT_STATE, t_rx_ns, joint_state(js), publish_time_ns(js.time_ns, t_rx_ns)),
            (topics.SETPOINT, t_tx_ns, setpoint(seq, js.seq, velocity, not active), t_tx_ns)]
    if sample is not None:
        msgs.append((topics.PATIENT_SIGNALS, t_rx_ns, patient_signals(sample, out),
                     publish_time_ns(sample.time_ns, t_rx_ns)))
    msgs.append((topics.SYNERGY_STATUS, t_rx_ns, synergy_status(out), t_rx_ns))
    msgs.append((topics.BRIDGE_TIMING, t_tx_ns, timing(js.seq, t_rx_ns, t_tx_ns, late), t_tx_ns))
    return msgs


def frame_transforms(q, geometry, t_ns: int) -> dict:
    """/tf: the arm as a foxglove.FrameTransforms chain world -> s1 -> ... -> hand at joint angles q
    (armbridge.synergy.relative_frames), stamped t_ns."""
    rel_p, quats = relative_frames(q, geometry)
    quats = quats.tolist()
    rel_p = rel_p.tolist()
    stamp = {"sec": int(t_ns // 1_000_000_000), "nsec": int(t_ns % 1_000_000_000)}
    return {"transforms": [
        {"timestamp": stamp, "parent_frame_id": _TF_NAMES[i], "child_frame_id": _TF_NAMES[i + 1],
         "translation": {"x": p[0], "y": p[1], "z": p[2]},
         "rotation": {"x": qq[0], "y": qq[1], "z": qq[2], "w": qq[3]}}
        for i, (p, qq) in enumerate(zip(rel_p, quats))]}


def _pose(xyz, quat=(0.0, 0.0, 0.0, 1.0)) -> dict:
    return {"position": dict(zip("xyz", map(float, xyz))), "orientation": dict(zip("xyzw", map(float, quat)))}


def _entity(eid: str, frame: str, stamp: dict, **prims) -> dict:
    e = {"timestamp": stamp, "frame_id": frame, "id": eid, "lifetime": {"sec": 0, "nsec": 0},
         "frame_locked": frame != "world", "metadata": []}
    for k in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        e[k] = prims.get(k, [])
    return e


#: the cylinder's axis (z) onto the hand frame's x (the hand's direction): +90 deg about y
_Z_TO_X = (0.0, math.sqrt(0.5), 0.0, math.sqrt(0.5))


def scene_update(scene: dict, t_ns: int) -> dict:
    """/scene: the scene (the numbers of armbridge.firmware_sim.scene.Scene.to_dict, body frame, m) as a
    foxglove.SceneUpdate: the table a cube, the mouth and the targets spheres (frame "world"), the cup a
    cylinder on the hand's axis in frame "hand" (frame_locked, so it moves with /tf's hand)."""
    stamp = topics.seconds_nanos(t_ns)
    (cx, cy), (hx, hy), th = scene["table_centre_xy"], scene["table_half_xy"], scene["table_thickness"]
    color = lambda r, g, b, a=1.0: {"r": r, "g": g, "b": b, "a": a}  # noqa: E731
    sphere = lambda p, d, c: {"pose": _pose(p), "size": {"x": d, "y": d, "z": d}, "color": c}  # noqa: E731
    r, hh = scene["cup_radius"], scene["cup_half_height"]
    ents = [
        _entity("table", "world", stamp, cubes=[{"pose": _pose((cx, cy, scene["table_top_z"] - th / 2)),
                                                 "size": {"x": 2 * hx, "y": 2 * hy, "z": th},
                                                 "color": color(0.55, 0.4, 0.3)}]),
        _entity("mouth", "world", stamp, spheres=[sphere(scene["mouth"], 0.04, color(0.9, 0.2, 0.2, 0.8))]),
        _entity("targets", "world", stamp, spheres=[sphere(p, 0.03, color(0.1, 0.8, 0.2, 0.8))
                                                    for p in scene["targets"]]),
        _entity("cup", topics.TF_FRAMES[-1], stamp, cylinders=[{
            "pose": _pose((scene["cup_centre_x"], 0.0, 0.0), _Z_TO_X),
            "size": {"x": 2 * r, "y": 2 * r, "z": 2 * hh}, "bottom_scale": 1.0, "top_scale": 1.0,
            "color": color(0.3, 0.5, 0.9)}]),
    ]
    return {"deletions": [], "entities": ents}


def scene_cup(q, t_ns: int) -> dict:
    """/scene/cup at joint angles q: the held cup's tilt, the hand's direction from vertical
    (armbridge.synergy.hand_direction; the cup sits on the hand's axis)."""
    tilt = math.acos(max(-1.0, min(1.0, float(hand_direction(q)[2]))))
    return {"timestamp": topics.seconds_nanos(t_ns), "tilt_rad": tilt, "tilt_deg": math.degrees(tilt)}


# ---- events and counters ---------------------------------------------------------------------------
def bridge_state(t) -> dict:
    """/bridge/state of a armbridge.daemon.safety.Transition."""
    return {"state": t.state.value, "previous": t.previous.value, "event": t.event, "reason": t.reason}


def link_stats(name: str, up: bool, st, *, dropped_by_recorder: int, stale_rejects: int,
               rate_limited: int) -> dict:
    """/link/stats of one link: its armbridge.drivers.link counters `st` and the daemon's own counts for it."""
    return {"link": name, "up": bool(up), "bytes_in": st.bytes_in, "bytes_out": st.bytes_out,
            "frames_in": st.frames_in, "frames_out": st.frames_out, "crc_errors": st.crc_errors,
            "seq_gaps": st.seq_gaps, "signature_rejects": st.signature_rejects,
            "reconnects": st.reconnects, "dropped_by_recorder": dropped_by_recorder,
            "stale_rejects": stale_rejects, "rate_limited": rate_limited,
            "arrival": st.arrival}  # armbridge.drivers.arrival: inter-arrival statistics, bursty delivery named


# ---- the recording's metadata and attachment ---------------------------------------------------------
def metadata(config, started_utc: str, **armbridge_extra: str) -> dict:
    """The `armbridge` and `geometry` metadata records of a recording made with `config` (logs/README.md);
    `armbridge_extra`: further keys of the `armbridge` record (replay's `replay_of`)."""
    geo = config.synergy.geometry
    return {
        topics.METADATA_ARMBRIDGE: {
            "version": __version__, "dialect_hash": dialect_hash(), "started_utc": started_utc,
            "config_toml": to_toml(config), "config_source": config.source,
            "calibration": json.dumps(topics.json_safe(config.synergy.mapping)), **armbridge_extra},
        topics.METADATA_GEOMETRY: {"a": repr(float(geo.a)), "l": repr(float(geo.l)),
                                   "limits": json.dumps(topics.json_safe(geo.limits))},
    }


def attachments(config) -> dict:
    """The recording's attachments: the effective configuration as TOML."""
    return {topics.ATTACHMENT_CONFIG: (topics.ATTACHMENT_CONFIG_MEDIA_TYPE, to_toml(config).encode())}
