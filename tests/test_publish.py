"""armbridge.publish, pure: the messages a tick records, the same from the per-tick and the batch path, each
valid against its topic's schema; the recording's metadata."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from armbridge import publish, synergy as syn, topics
from armbridge.config import from_mapping
from armbridge.drivers.motor_controller import JointState
from armbridge.drivers.transducer_board import TransducerSample

jsonschema = pytest.importorskip("jsonschema", reason="jsonschema is in the test extra")


def _inputs(n: int, seed: int = 0) -> dict:
    """Recorded-like inputs: a neutral start, then random signals and selectors (some invalid), NaNs."""
    rng = np.random.default_rng(seed)
    q = np.tile([0.0, -0.3, 0.2, 1.5, 0.3], (n, 1)) + np.cumsum(rng.normal(0, 1e-3, (n, 5)), axis=0)
    raw = np.clip(32768 + np.cumsum(rng.normal(0, 300, (n, 4)), axis=0), 0, 65535).round()
    raw[n // 3] = np.nan
    batch = {"dt_s": np.full(n, 0.004), "q_measured": q, "qdot_measured": rng.normal(0, 0.05, (n, 5)),
             "s4_measured": -q[:, 3] / 2, "raw_channels": raw, "sample_age_s": np.full(n, 0.002),
             "selector": rng.choice([1, 1, 1, 2, 3, 0, 7], n).astype(np.float64),
             "active": np.arange(n) > 20}
    return batch


def test_the_batch_path_records_the_same_status_as_the_per_tick_path():
    """Replay's what-if (step_batch + synergy_status_rows) and the daemon (step + synergy_status) write
    byte-identical /synergy/status for the same ticks."""
    cfg = syn.SynergyConfig.default()
    batch = _inputs(400)
    outs, _ = syn.step_batch(cfg, syn.SynergyState.initial(), batch)
    rows = [topics.encode(m) for m in publish.synergy_status_rows(outs)]
    st = syn.SynergyState.initial()
    ticks = []
    for k in range(400):
        inp = syn.SynergyInputs(dt_s=float(batch["dt_s"][k]), q_measured=tuple(batch["q_measured"][k].tolist()),
                                qdot_measured=tuple(batch["qdot_measured"][k].tolist()),
                                s4_measured=float(batch["s4_measured"][k]),
                                raw_channels=tuple(batch["raw_channels"][k].tolist()),
                                sample_age_s=float(batch["sample_age_s"][k]), selector=int(batch["selector"][k]),
                                active=bool(batch["active"][k]))
        out, st = syn.step(cfg, st, inp)
        ticks.append(topics.encode(publish.synergy_status(out)))
    assert rows == ticks
    modes = {json.loads(r)["mode"] for r in rows}
    assert {"TANGENTIAL", "TRANSLATORY", "FIXED_HAND", "STOP"} <= modes  # the sample exercised every type


def _validate(topic: str, message: dict) -> None:
    schema = topics.SCHEMAS[topic].schema
    jsonschema.validators.validator_for(schema)(schema).validate(json.loads(topics.encode(message)))


def test_every_message_of_a_tick_is_valid_against_its_schema():
    cfg = syn.SynergyConfig.default()
    st = syn.SynergyState.initial()
    geo = syn.ArmGeometry()
    t_rx = 1_700_000_000_123_456_789
    for k, (q, sel, dev_ns) in enumerate([((0.0, -0.3, 0.2, 1.5, 0.3, -0.75), 1, 10**9),
                                          ((math.nan, -0.3, 0.2, 1.5, 0.3, -0.75), 3, 2 * 10**9),
                                          ((0.1, -0.2, 0.1, 1.2, 0.0, -0.6), 2, 1 << 64)]):
        js = JointState(position_rad=q, velocity_rad_s=(0.1, 0.0, 0.0, -0.2, 0.0, 0.1), flags=(0, 1, 0, 0, 2, 0),
                        seq=k, setpoint_seq=k - 1, time_ns=dev_ns, setpoint_time_ns=0)
        sample = TransducerSample(channels=(40000, 33000, 32000, 32768), buttons=0, selector=sel, seq=k,
                                  time_ns=dev_ns)
        out, st = syn.step(cfg, st, syn.SynergyInputs(dt_s=0.004, q_measured=q[:5], raw_channels=(40000.0, 33000.0,
                                                       32000.0, 32768.0), sample_age_s=0.001, selector=sel,
                                                       active=True))
        msgs = publish.tick_messages(js, sample, out, seq=k + 1, velocity=out.qdot_cmd, active=True,
                                     t_rx_ns=t_rx, t_tx_ns=t_rx + 250_000, late=False)
        assert [m[0] for m in msgs] == [topics.JOINT_STATE, topics.SETPOINT, topics.PATIENT_SIGNALS,
                                        topics.SYNERGY_STATUS, topics.BRIDGE_TIMING]
        for topic, log_ns, message, publish_ns in msgs:
            _validate(topic, message)
            assert log_ns in (t_rx, t_rx + 250_000)
        by_topic = {m[0]: m for m in msgs}
        # the device time is the publish time while it fits an MCAP timestamp, else the host time
        assert by_topic[topics.JOINT_STATE][3] == (dev_ns if dev_ns < 1 << 63 else t_rx)
        assert by_topic[topics.PATIENT_SIGNALS][2]["selector"] == {1: "TANGENTIAL", 3: "FIXED_HAND", 2: "TRANSLATORY"}[sel]
        assert by_topic[topics.BRIDGE_TIMING][2]["latency_ns"] == 250_000
        tf = publish.frame_transforms(q[:5] if k != 1 else (0.0,) * 5, geo, t_rx)
        _validate(topics.TF, tf)
        assert [(x["parent_frame_id"], x["child_frame_id"]) for x in tf["transforms"]][::3] == [
            ("world", "s1"), ("s3", "s4"), ("wrist", "hand")]
    assert [m[0] for m in publish.tick_messages(js, None, out, seq=9, velocity=(0.0,) * 6, active=False,
                                                t_rx_ns=t_rx, t_tx_ns=t_rx, late=True)] == [
        topics.JOINT_STATE, topics.SETPOINT, topics.SYNERGY_STATUS, topics.BRIDGE_TIMING]
    from armbridge.drivers.link import LinkStats  # the real counters: a field the link adds reaches the schema check
    stats = LinkStats(bytes_in=1, bytes_out=2, frames_in=3, frames_out=4, crc_errors=0, seq_gaps=0,
                      signature_rejects=0, reconnects=1,
                      arrival={"reads": 10, "gap_p50_us": 2000.0, "gap_p90_us": 2100.0, "frames_per_read_p50": 2.0,
                               "bytes_per_read_p50": 125.0, "bursty": False, "burst_ms": None, "message": ""})
    _validate(topics.LINK_STATS, publish.link_stats("arm", True, stats, dropped_by_recorder=0, stale_rejects=2,
                                                    rate_limited=0))


def test_metadata_carries_the_calibration_and_limits_as_json():
    config = from_mapping({"synergy": {"mapping": {"v_max": 0.1}}}, source="rig.toml")
    md = publish.metadata(config, "2024-01-01T00:00:00Z", replay_of="a.mcap")
    arm = md[topics.METADATA_ARMBRIDGE]
    assert arm["replay_of"] == "a.mcap" and arm["config_source"] == "rig.toml"
    assert arm["started_utc"] == "2024-01-01T00:00:00Z"
    assert json.loads(arm["calibration"])["v_max"] == 0.1
    assert json.loads(md[topics.METADATA_GEOMETRY]["limits"])["e"]["pos_min"] == config.synergy.geometry.limits.e.pos_min
    assert all(isinstance(v, str) for rec in md.values() for v in rec.values())  # MCAP metadata is text
    name, (media_type, data) = next(iter(publish.attachments(config).items()))
    assert (name, media_type) == (topics.ATTACHMENT_CONFIG, topics.ATTACHMENT_CONFIG_MEDIA_TYPE)
    assert data.decode() == arm["config_toml"]
