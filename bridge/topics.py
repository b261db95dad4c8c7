"""The recording's topic contract: topic names, the JSON Schema of every typed topic, JSON-safe values.

`logs/README.md` is the human-readable form of this module; keep the two in step. Every typed topic is
message_encoding "json" with a schema of encoding "jsonschema". Raw MAVLink frames go to
`/mavlink/rx/<link>` and `/mavlink/tx/<link>` (message_encoding "mavlink", no schema).

Numbers that may be non-finite in the daemon (NaN, ±inf) are written as JSON null, so every float field's
schema type is ``["number", "null"]``.

Absolute times are foxglove time objects ``{"sec": int, "nsec": int}`` (`seconds_nanos`), never one integer
of ns: a time since the epoch in ns (~1.8e18) is above 2**53, and every JavaScript JSON reader (Foxglove
included) rounds it. Durations (``latency_ns``) stay integer ns. Recordings made before this carried the
integer fields named in `TIME_FIELDS`; `time_ns` and `ns_columns` read both.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
from pathlib import Path
from typing import Any

from armbridge.drivers.names import MovementType

# ---- topic names -----------------------------------------------------------------------------------
MAVLINK_PREFIX = "/mavlink/"
MAVLINK_RX_PREFIX = MAVLINK_PREFIX + "rx/"
MAVLINK_TX_PREFIX = MAVLINK_PREFIX + "tx/"
#: Every raw-frame topic, as a pattern for armbridge.offline.recording.load_session(topics=...).
RAW_TOPICS = MAVLINK_PREFIX + "*"
MAVLINK_ENCODING = "mavlink"
#: Channel metadata of a raw channel whose MCAP `sequence` is the link's read id (armbridge.drivers.link.Link.read_id:
#: frames of one read share it) rather than a per-topic counter (recordings made before the link's tap).
RAW_READ_ID_METADATA = {"sequence": "read_id"}

JOINT_STATE = "/arm/joint_state"
SETPOINT = "/arm/setpoint"
PATIENT_SIGNALS = "/patient/signals"
SYNERGY_STATUS = "/synergy/status"
BRIDGE_STATE = "/bridge/state"
BRIDGE_TIMING = "/bridge/timing"
LINK_STATS = "/link/stats"
TF = "/tf"
#: the simulator's scene (table, cup, mouth, targets) as a foxglove.SceneUpdate, once at the start, and
#: the held cup's tilt (recorded when the daemon was given a scene: armbridge.publish.scene_update)
SCENE = "/scene"
SCENE_CUP = "/scene/cup"

MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"

#: Metadata record names and the attachment name the daemon passes to the recorder.
METADATA_ARMBRIDGE = "armbridge"
METADATA_GEOMETRY = "geometry"
METADATA_SCENE = "scene"   # key "scene": the scene's numbers as JSON (armbridge.firmware_sim.scene.Scene.to_dict)
ATTACHMENT_CONFIG = "config.toml"
ATTACHMENT_CONFIG_MEDIA_TYPE = "application/toml"

#: movement-type names, as recorded (the selector of /patient/signals, the mode of /synergy/status)
SELECTORS = [m.name for m in MovementType]
BRIDGE_STATES = ["DISCONNECTED", "DISARMED", "ACTIVE", "FAULT"]
TF_FRAMES = ["world", "s1", "s2", "s3", "elbow", "wrist", "hand"]


def raw_topic(link: str, direction: str) -> str:
    """The raw-frame topic of one link and direction ("rx" or "tx")."""
    if direction == "rx":
        return MAVLINK_RX_PREFIX + link
    if direction == "tx":
        return MAVLINK_TX_PREFIX + link
    raise ValueError(f"direction must be 'rx' or 'tx', not {direction!r}")


# ---- schema building blocks ------------------------------------------------------------------------
_UNITS = ("rad/s", "rad", "m/s", "m", "ns")


def _with_unit(d: dict) -> dict:
    # A description ending in ", <unit>" also gets a machine-readable "unit" keyword.
    for unit in _UNITS:
        if d["description"].endswith(", " + unit):
            d["unit"] = unit
            break
    return d


def _num(description: str) -> dict:
    return _with_unit({"type": ["number", "null"], "description": description})


def _int(description: str) -> dict:
    return _with_unit({"type": "integer", "description": description})


def _nums(n: int, description: str) -> dict:
    return _with_unit({"type": "array", "items": {"type": ["number", "null"]}, "minItems": n, "maxItems": n,
                       "description": description})


def _ints(n: int, description: str) -> dict:
    return {"type": "array", "items": {"type": "integer"}, "minItems": n, "maxItems": n,
            "description": description}


def _time(description: str) -> dict:
    # the foxglove "time" object, as in FrameTransforms' timestamp
    return {"type": "object", "title": "time", "description": description,
            "properties": {"sec": {"type": "integer", "minimum": 0},
                           "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
            "required": ["sec", "nsec"]}


def _str(description: str, enum_values: list[str] | None = None) -> dict:
    d: dict[str, Any] = {"type": "string", "description": description}
    if enum_values is not None:
        d["enum"] = list(enum_values)
    return d


def _bool(description: str) -> dict:
    return {"type": "boolean", "description": description}


def _obj(title: str, description: str, properties: dict[str, dict]) -> dict:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "properties": properties,
        "required": list(properties),
    }


_Q5 = "(gamma_s, beta_s, alpha_s, gamma_e, gamma_w)"

JOINT_STATE_SCHEMA = _obj("armbridge.JointState", "Calibrated joint state from ARM_JOINT_STATE, one per frame", {
    "seq": _int("ARM_JOINT_STATE sequence number"),
    "t_device": _time("motor controller clock at the encoder sample"),
    "position": _nums(5, f"joint angles q {_Q5}, rad"),
    "velocity": _nums(5, f"joint velocities q-dot {_Q5}, rad/s"),
    "s4_position": _num("S4 joint angle, rad"),
    "s4_velocity": _num("S4 joint velocity, rad/s"),
    "flags": _ints(6, "per-slot joint flags in slot order S1,S2,S3,E,W,S4"),
    "setpoint_seq": _int("sequence of the last ARM_SETPOINT the controller applied"),
})

SETPOINT_SCHEMA = _obj("armbridge.Setpoint", "Joint velocity set-points sent in ARM_SETPOINT", {
    "seq": _int("ARM_SETPOINT sequence number"),
    "state_seq": _int("seq of the joint state this set-point answers"),
    "velocity": _nums(6, "joint velocity set-points in slot order S1,S2,S3,E,W,S4, rad/s"),
    "zero": _bool("true when zeros were sent because the bridge is not ACTIVE or is faulted"),
})

PATIENT_SIGNALS_SCHEMA = _obj("armbridge.PatientSignals", "Transducer board signals, raw and calibrated", {
    "seq": _int("ARM_TRANSDUCER sequence number"),
    "t_device": _time("transducer board clock at the sample"),
    "raw": _ints(4, "ADC counts of channels 0..3 (u1, u2, u3, spare)"),
    "u": _nums(3, "normalised signals (u1 intensity, u2 phi, u3 theta), dimensionless in [-1, 1]"),
    "v_w": _num("commanded wrist speed v_W, m/s"),
    "phi": _num("direction angle phi in the horizontal plane, rad"),
    "theta": _num("elevation angle theta (positive points down), rad"),
    "buttons": _int("button bits: bit 0 arm request, bit 1 stop"),
    "selector": _str("movement-type selector", SELECTORS),
    "valid": _bool("false when the sample was rejected"),
    "reason": _str("why the sample is invalid, empty when valid"),
})

_MEMORY = {
    "type": "object", "description": "memory elements of the switching network (null when unset)",
    "properties": {
        "phi": _num("remembered phi, rad"),
        "theta": _num("remembered theta, rad"),
        "alpha_s": _num("remembered alpha_s, rad"),
        "gamma_w": _num("remembered gamma_w, rad"),
    },
    "required": ["phi", "theta", "alpha_s", "gamma_w"],
}
_REFERENCES = {
    "type": "object", "description": "reference angles held by the synergy level (null when none)",
    "properties": {
        "alpha_s": _num("alpha_s reference, rad"),
        "gamma_w": _num("gamma_w reference, rad"),
    },
    "required": ["alpha_s", "gamma_w"],
}

SYNERGY_STATUS_SCHEMA = _obj("armbridge.SynergyStatus", "The artificial synergy level's output, one per tick", {
    "mode": _str("movement type", SELECTORS),
    "memory": _MEMORY,
    "references": _REFERENCES,
    "wrist_velocity": _nums(3, "commanded wrist velocity (x, y, z) after scaling, m/s"),
    "scale": _num("scale factor applied to the velocities, in [0, 1]"),
    "limit": _str("constraint that set the scale: none, joint_velocity, joint_acceleration, joint_position, "
                  "workspace_edge, alpha_undefined, wrist_range, signal_invalid, ..."),
    "reason": _str("human-readable detail of the limit, may be empty"),
})

BRIDGE_STATE_SCHEMA = _obj("armbridge.BridgeState", "Bridge state machine transitions (only on change)", {
    "state": _str("new state", BRIDGE_STATES),
    "previous": _str("previous state"),
    "event": _str("what happened (alarm: a safety condition without a state change, e.g. an unconfirmed "
                  "drive disable)", ["transition", "fault", "arm_refused", "alarm"]),
    "reason": _str("why"),
})

BRIDGE_TIMING_SCHEMA = _obj("armbridge.BridgeTiming", "Receive-to-send latency of one control tick", {
    "state_seq": _int("seq of the joint state that started the tick"),
    "t_rx": _time("host receive time of the joint state (monotonic host clock labelled as UTC)"),
    "t_tx": _time("host send time of the set-point (monotonic host clock labelled as UTC)"),
    "latency_ns": _int("t_tx - t_rx, ns"),
    "late": _bool("latency above the configured deadline (default 1 ms)"),
})

LINK_STATS_SCHEMA = _obj("armbridge.LinkStats", "Link counters, 1 Hz per link (counters are cumulative)", {
    "link": _str("link name"),
    "up": _bool("a peer HEARTBEAT was heard recently"),
    "bytes_in": _int("bytes received"),
    "bytes_out": _int("bytes sent"),
    "frames_in": _int("MAVLink frames received"),
    "frames_out": _int("MAVLink frames sent"),
    "crc_errors": _int("frames rejected for a bad CRC"),
    "seq_gaps": _int("frames missing according to the sequence numbers"),
    "signature_rejects": _int("frames rejected by MAVLink 2 signing"),
    "reconnects": _int("times the link was re-opened"),
    "dropped_by_recorder": _int("recorder queue overflows (items not recorded)"),
    "stale_rejects": _int("device frames not acted on: not fresh by content (repeated or backwards seq, "
                          "device time frozen, backwards or jumping)"),
    "rate_limited": _int("frames read but not acted on because this link exceeded its command rate"),
    "arrival": {"type": "object", "description": "inter-arrival statistics of the link's last reads and the "
                "bursty-delivery verdict (armbridge.drivers.arrival.ArrivalSummary: reads, gap_p50_us, gap_p90_us, "
                "frames_per_read_p50, bytes_per_read_p50, bursty, burst_ms, message, run_wait_per_read_us, cause)"},
})
LINK_STATS_SCHEMA["required"].remove("arrival")  # recordings made before it have none

# The official foxglove JSON Schema document, verbatim (bridge/schemas/README.md: source, version), stored
# byte for byte as the /tf schema, so Foxglove's 3D panel shows the arm without a converter.
FRAME_TRANSFORMS_SCHEMA_PATH = Path(__file__).resolve().parent / "schemas" / "foxglove.FrameTransforms.json"
FRAME_TRANSFORMS_SCHEMA_BYTES = FRAME_TRANSFORMS_SCHEMA_PATH.read_bytes()
FRAME_TRANSFORMS_SCHEMA = json.loads(FRAME_TRANSFORMS_SCHEMA_BYTES)
# the same for /scene (bridge/schemas/README.md)
SCENE_UPDATE_SCHEMA_PATH = Path(__file__).resolve().parent / "schemas" / "foxglove.SceneUpdate.json"
SCENE_UPDATE_SCHEMA_BYTES = SCENE_UPDATE_SCHEMA_PATH.read_bytes()
SCENE_UPDATE_SCHEMA = json.loads(SCENE_UPDATE_SCHEMA_BYTES)
SCENE_CUP_SCHEMA = _obj("armbridge.SceneCup", "The held cup's tilt, from the recorded joint state with the host's "
                        "kinematics (the cup is rigidly on the hand's axis: its tilt is the hand's)", {
    "timestamp": _time("host receive time of the joint state it was computed from"),
    "tilt_rad": _num("angle of the cup's axis (the hand's direction) from vertical, rad"),
    "tilt_deg": _num("the same in degrees"),
})


@dataclasses.dataclass(frozen=True)
class TopicSchema:
    """One typed topic's MCAP schema: name, the JSON Schema document and its encoded bytes."""

    name: str
    schema: dict
    data: bytes
    message_encoding: str = MESSAGE_ENCODING
    encoding: str = SCHEMA_ENCODING


def _entry(schema: dict, data: bytes | None = None) -> TopicSchema:
    return TopicSchema(name=schema["title"], schema=schema,
                       data=json.dumps(schema, indent=1, sort_keys=False).encode() if data is None else data)


#: topic -> its schema. The recorder refuses to write a topic that is not in here.
SCHEMAS: dict[str, TopicSchema] = {
    JOINT_STATE: _entry(JOINT_STATE_SCHEMA),
    SETPOINT: _entry(SETPOINT_SCHEMA),
    PATIENT_SIGNALS: _entry(PATIENT_SIGNALS_SCHEMA),
    SYNERGY_STATUS: _entry(SYNERGY_STATUS_SCHEMA),
    BRIDGE_STATE: _entry(BRIDGE_STATE_SCHEMA),
    BRIDGE_TIMING: _entry(BRIDGE_TIMING_SCHEMA),
    LINK_STATS: _entry(LINK_STATS_SCHEMA),
    TF: _entry(FRAME_TRANSFORMS_SCHEMA, FRAME_TRANSFORMS_SCHEMA_BYTES),
    SCENE: _entry(SCENE_UPDATE_SCHEMA, SCENE_UPDATE_SCHEMA_BYTES),
    SCENE_CUP: _entry(SCENE_CUP_SCHEMA),
}


# ---- JSON-safe values ------------------------------------------------------------------------------
def json_safe(value: Any) -> Any:
    """`value` as plain JSON types: non-finite floats -> None, tuples/arrays -> lists, enums -> name,
    dataclasses -> dicts, numpy scalars -> Python numbers, bytes -> latin-1 text is NOT guessed (TypeError)."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, enum.Enum):
        return value.name
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return json_safe(dataclasses.asdict(value))
    tolist = getattr(value, "tolist", None)  # numpy arrays and scalars, without importing numpy
    if callable(tolist):
        return json_safe(tolist())
    raise TypeError(f"cannot record a value of type {type(value).__name__} as JSON")


def _default(value: Any) -> Any:
    # Fast path helper: numpy values and enums; non-finite numbers inside make dumps raise ValueError,
    # which sends the whole message through json_safe.
    if isinstance(value, enum.Enum):
        return value.name
    tolist = getattr(value, "tolist", None)
    if callable(tolist):
        return tolist()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    raise TypeError(f"cannot record a value of type {type(value).__name__} as JSON")


try:  # orjson: ~5x faster encoding on the recorder thread (which shares the GIL with the loop)
    import orjson as _orjson
    _ORJSON_OPTS = _orjson.OPT_SERIALIZE_NUMPY | _orjson.OPT_NON_STR_KEYS
except ImportError:  # pragma: no cover - orjson is a dependency; stdlib json is the fallback
    _orjson = None


def encode(message: dict) -> bytes:
    """A typed topic's message as compact JSON bytes; NaN and ±inf become null, never the NaN token."""
    if _orjson is not None:
        try:
            return _orjson.dumps(message, default=_default, option=_ORJSON_OPTS)  # non-finite -> null
        except (TypeError, _orjson.JSONEncodeError):
            pass  # e.g. an integer beyond 64 bits: the stdlib path below decides
    try:
        text = json.dumps(message, separators=(",", ":"), allow_nan=False, default=_default)
    except ValueError:  # a non-finite number somewhere: the slow, careful path
        text = json.dumps(json_safe(message), separators=(",", ":"), allow_nan=False)
    return text.encode()


def seconds_nanos(t_ns: int) -> dict[str, int]:
    """A foxglove time {"sec", "nsec"} from integer ns."""
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


# ---- absolute times: time objects, and the integer-ns fields of older recordings ----------------------
#: topic -> {time-object field: the integer-ns field recordings before it carried}. Readers see one int64
#: ns column per time, under the older name (`ns_columns`), whichever form the file has, so the Parquet
#: export and every figure are the same for both.
TIME_FIELDS: dict[str, dict[str, str]] = {
    JOINT_STATE: {"t_device": "t_device_ns"},
    PATIENT_SIGNALS: {"t_device": "t_device_ns"},
    BRIDGE_TIMING: {"t_rx": "rx_ns", "t_tx": "tx_ns"},
}


def time_ns(value: Any) -> int | None:
    """Integer ns of a recorded time: a {"sec", "nsec"} object or (older recordings) an integer; None when
    missing or malformed."""
    if isinstance(value, dict):
        sec, nsec = value.get("sec"), value.get("nsec")
        if type(sec) is int and type(nsec) is int:
            return sec * 1_000_000_000 + nsec
        return None
    if type(value) is int:
        return value
    return None


def message_time_ns(topic: str, message: dict, field: str) -> int | None:
    """The time `field` (a time-object field of TIME_FIELDS, e.g. "t_rx") of one decoded message, in int
    ns, from a recording of either form."""
    value = message.get(field)
    if value is None:
        value = message.get(TIME_FIELDS[topic][field])
    return time_ns(value)


def ns_columns(topic: str, cols: dict) -> dict:
    """Columns of one topic (as armbridge.offline.recording.load_session makes them: a time object becomes "f.sec" and
    "f.nsec") with each absolute time as one int64 ns column under its TIME_FIELDS name, in the time
    object's place, for files of either form. A message without the time gets NaN (the column is then
    float64)."""
    import numpy as np

    fields = TIME_FIELDS.get(topic)
    if not fields or not any(f + ".sec" in cols for f in fields):
        return cols  # an older recording: the integer-ns columns are already there
    out: dict = {}
    for name, col in cols.items():
        field = name[:-4] if name.endswith(".sec") else None
        if field in fields:
            nsec = cols.get(field + ".nsec")
            if nsec is None:
                continue
            sec, nsec = np.asarray(col), np.asarray(nsec)
            if sec.dtype.kind in "iu" and nsec.dtype.kind in "iu":
                t = sec.astype(np.int64) * 1_000_000_000 + nsec.astype(np.int64)
            else:  # nulls (or a part without the field): float with NaN there
                t = sec.astype(np.float64) * 1e9 + nsec.astype(np.float64)
            old = cols.get(fields[field])
            if old is not None and t.dtype.kind == "f" and np.asarray(old).dtype.kind in "iuf":
                t = np.where(np.isnan(t), old, t)  # parts of both forms: each row from the form it has
            out[fields[field]] = t
        elif name in fields or (name.endswith(".nsec") and name[:-5] in fields) or name in fields.values():
            continue  # the pieces of a time, an all-NaN requested field, or the older column merged above
        else:
            out[name] = col
    return out


def normalize_times(session_topics: dict) -> dict:
    """`ns_columns` over every topic of a loaded session's `topics` dict (in place; returned too)."""
    for topic in list(session_topics):
        session_topics[topic] = ns_columns(topic, session_topics[topic])
    return session_topics
