"""What the recorder tests share: sample metadata and messages, reading files back with the reference
`mcap` readers, waiting for a sink's thread or process."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

from mcap.reader import NonSeekingReader, SeekingReader

from armbridge import topics

READERS = [SeekingReader, NonSeekingReader]
METADATA = {
    "armbridge": {"version": "0.1.0", "dialect_hash": "abc123", "started_utc": "2026-12-13T20:15:00+00:00",
                  "config_toml": "[recording]\ndir = 'logs'\n", "calibration": "{}"},
    "geometry": {"a": "0.04", "l": "0.28", "limits": json.dumps({"gamma_e": [0.05, 3.0]})},
}
ATTACHMENTS = {"config.toml": ("application/toml", b"[recording]\ndir = 'logs'\n")}
NAN = float("nan")


def sample_messages() -> dict[str, dict]:
    """One realistic message per typed topic, with non-finite values where the daemon could make them."""
    return {
        topics.JOINT_STATE: {"seq": 7, "t_device": topics.seconds_nanos(123_456_789), "position": [0.1, -0.2, 0.3, 1.2, NAN],
                             "velocity": [0.0, 0.01, -0.02, 0.5, float("inf")], "s4_position": -0.6,
                             "s4_velocity": 0.0, "flags": [0, 0, 0, 1, 0, 0], "setpoint_seq": 6},
        topics.SETPOINT: {"seq": 8, "state_seq": 7, "velocity": [0.0, 0.1, -0.1, 0.2, 0.0, 0.0], "zero": False},
        topics.PATIENT_SIGNALS: {"seq": 3, "t_device": topics.seconds_nanos(99), "raw": [49152, 32768, 16384, 32768],
                                 "u": [1.0, 0.0, -1.0], "v_w": 0.15, "phi": 0.0, "theta": -math.pi / 2,
                                 "buttons": 1, "selector": "TANGENTIAL", "valid": True, "reason": ""},
        topics.SYNERGY_STATUS: {"mode": "TRANSLATORY",
                                "memory": {"phi": 0.5, "theta": None, "alpha_s": 0.25, "gamma_w": None},
                                "references": {"alpha_s": 0.25, "gamma_w": NAN},
                                "wrist_velocity": [0.1, 0.0, -0.05], "scale": 0.8, "limit": "joint_velocity",
                                "reason": "E at 2.0 rad/s"},
        topics.BRIDGE_STATE: {"state": "ACTIVE", "previous": "DISARMED", "event": "transition",
                              "reason": "arm request"},
        topics.BRIDGE_TIMING: {"state_seq": 7, "t_rx": topics.seconds_nanos(1_765_650_000_000_001_000),
                                "t_tx": topics.seconds_nanos(1_765_650_000_000_001_500), "latency_ns": 500,
                                "late": False},
        topics.LINK_STATS: {"link": "arm", "up": True, "bytes_in": 1, "bytes_out": 2, "frames_in": 3,
                            "frames_out": 4, "crc_errors": 5, "seq_gaps": 6, "signature_rejects": 7,
                            "reconnects": 8, "dropped_by_recorder": 9, "stale_rejects": 10,
                            "rate_limited": 11},
        topics.TF: {"transforms": [{"timestamp": topics.seconds_nanos(1_700_000_000_123_456_789),
                                    "parent_frame_id": p, "child_frame_id": c,
                                    "translation": {"x": 0.0, "y": 0.0, "z": 0.04},
                                    "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
                                   for p, c in zip(topics.TF_FRAMES, topics.TF_FRAMES[1:])]},
    }


def timing(i: int) -> dict:
    """A small /bridge/timing message."""
    return {"state_seq": i, "t_rx": topics.seconds_nanos(i), "t_tx": topics.seconds_nanos(i + 1), "latency_ns": 1,
            "late": False}


def conforms(value, schema: dict) -> bool:
    """A small JSON Schema check (type, properties, required, items, min/maxItems, enum, min/max)."""
    types = schema.get("type")
    if types is not None:
        types = [types] if isinstance(types, str) else types
        ok = {"object": isinstance(value, dict), "array": isinstance(value, list),
              "string": isinstance(value, str), "boolean": isinstance(value, bool), "null": value is None,
              "integer": isinstance(value, int) and not isinstance(value, bool),
              "number": isinstance(value, (int, float)) and not isinstance(value, bool)}
        if not any(ok[t] for t in types):
            return False
    if "enum" in schema and value not in schema["enum"]:
        return False
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if "minimum" in schema and value < schema["minimum"] or "maximum" in schema and value > schema["maximum"]:
            return False
    if isinstance(value, dict):
        if any(k not in value for k in schema.get("required", [])):
            return False
        for k, sub in schema.get("properties", {}).items():
            if k in value and not conforms(value[k], sub):
                return False
    if isinstance(value, list):
        if len(value) < schema.get("minItems", 0) or len(value) > schema.get("maxItems", len(value)):
            return False
        if "items" in schema and not all(conforms(v, schema["items"]) for v in value):
            return False
    return True


def read_messages(path: Path, reader_cls=SeekingReader) -> list:
    with open(path, "rb") as fh:
        return list(reader_cls(fh, validate_crcs=True).iter_messages(log_time_order=False))


def read_metadata(path: Path, reader_cls=SeekingReader) -> dict:
    with open(path, "rb") as fh:
        return {m.name: dict(m.metadata) for m in reader_cls(fh).iter_metadata()}


def read_attachments(path: Path, reader_cls=SeekingReader) -> dict:
    with open(path, "rb") as fh:
        return {a.name: (a.media_type, a.data) for a in reader_cls(fh).iter_attachments()}


def summary(path: Path):
    with open(path, "rb") as fh:
        return SeekingReader(fh).get_summary()


def log_times(path: Path) -> list[int]:
    return [m.log_time for _, _, m in read_messages(path)]


def wait_for(cond, timeout: float = 30.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False
