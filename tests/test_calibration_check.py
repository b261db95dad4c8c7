"""The host's check of the motor controller's encoder calibration (drivers/calibration_check.py), pure:
PARAM_VALUE frames through the real codec (packed, then parsed back), no link, no clock; its place in
the supervisor's arming rules; the [daemon] check_calibration key; and the shipped pair bench-rig
(simulator) / rig.toml (host) agreeing, with the simulator's own firmware answering the requests.

All of these fail on 8161f93: armbridge.drivers.calibration_check, armbridge.firmware_sim.rig, Observation.calibration and
[daemon] check_calibration do not exist there."""

from __future__ import annotations

import math
import struct
import tomllib
from pathlib import Path

import pytest

from armbridge.config import ConfigError, from_mapping
from armbridge.daemon.safety import Observation, State, Supervisor
from armbridge.drivers import armlink
from armbridge.drivers.calibration_check import REL_TOL, WAITING, CalibrationCheck
from armbridge.drivers.codec import FastMAVLink
from armbridge.drivers.dialect import JOINT_SLOTS
from armbridge.drivers.motor_controller import EncoderCalibration

ROOT = Path(__file__).resolve().parents[1]
PLAIN = (EncoderCalibration(),) * 6
NAMES = [f"ENC_{f}_{s}" for f in ("CPR", "GEAR", "SIGN", "ZERO") for s in JOINT_SLOTS]


def _wire(msg, src=(1, 1)):
    """msg packed by the dialect as component `src` and parsed back by the host's codec."""
    raw = msg.pack(armlink.MAVLink(None, *src))
    out = FastMAVLink(None, 1, 191).parse_buffer(raw)
    assert out and len(out) == 1, out
    return out[0]


def _pv(name, value, ptype=armlink.MAV_PARAM_TYPE_REAL32):
    return _wire(armlink.MAVLink_param_value_message(name.encode(), value, ptype, 100, 0))


def _values(cal):
    """name -> value a controller with calibration `cal` (per slot) reports."""
    out = {}
    for s, c in zip(JOINT_SLOTS, cal):
        out |= {f"ENC_CPR_{s}": c.counts_per_rev, f"ENC_GEAR_{s}": c.gear_ratio, f"ENC_SIGN_{s}": c.sign,
                f"ENC_ZERO_{s}": c.zero_offset}
    return out


def _feed(check, values):
    for name, v in values.items():
        assert check.on_param_value(_pv(name, v))


def test_waits_for_every_parameter_and_asks_for_each():
    """Nothing heard: arming waits; the requests are one PARAM_REQUEST_READ by name per ENC_* parameter,
    to the controller, that survive the wire; with one left, only that one is asked for again."""
    check = CalibrationCheck(PLAIN)
    assert check.verdict() == f"{WAITING} (24 of 24 missing)" and not check.confirmed
    reqs = [_wire(m, src=(1, 191)) for m in check.requests((1, 1))]
    assert sorted(m.param_id for m in reqs) == sorted(NAMES)
    assert all(m.get_type() == "PARAM_REQUEST_READ" and (m.target_system, m.target_component) == (1, 1)
               and m.param_index == -1 for m in reqs)
    values = _values(PLAIN)
    del values["ENC_ZERO_W"]
    _feed(check, values)
    assert check.verdict() == f"{WAITING} (1 of 24 missing)"
    assert [m.param_id for m in check.requests((1, 1))] == ["ENC_ZERO_W"]
    assert check.on_param_value(_pv("ENC_ZERO_W", 0.0))
    assert check.verdict() == "" and check.confirmed and check.requests((1, 1)) == []


def test_other_parameters_are_not_its_business():
    check = CalibrationCheck(PLAIN)
    assert not check.on_param_value(_pv("KP_S1", 120.0))
    assert not check.on_param_value(_pv("ENC_SIGN_S9", -1.0))
    assert check.verdict().startswith(WAITING)


@pytest.mark.parametrize("name, host, controller, reason", [
    ("ENC_SIGN_S2", dict(sign=-1), 1.0, "S2 encoder sign: controller +1, host config -1"),
    ("ENC_SIGN_S2", dict(sign=1), -1.0, "S2 encoder sign: controller -1, host config +1"),
    ("ENC_GEAR_E", dict(gear_ratio=160.0), 100.0, "E encoder gear ratio: controller 100, host config 160"),
    ("ENC_CPR_W", dict(counts_per_rev=16384), 4096.0, "W encoder counts/rev: controller 4096, host config 16384"),
    ("ENC_ZERO_S1", dict(zero_offset=1500), 0.0, "S1 encoder zero offset: controller 0, host config 1500"),
    ("ENC_SIGN_S3", {}, math.nan, "S3 encoder sign: controller nan, host config +1"),
    ("ENC_GEAR_S4", {}, math.inf, "S4 encoder gear ratio: controller inf, host config 100"),
])
def test_each_field_mismatch_is_named(name, host, controller, reason):
    """One field of one joint disagrees: arming is refused with the joint, the field and both values."""
    slot = name.rsplit("_", 1)[1]
    cal = [EncoderCalibration(**host) if s == slot else EncoderCalibration() for s in JOINT_SLOTS]
    check = CalibrationCheck(cal)
    values = _values(cal)
    values[name] = controller
    _feed(check, values)
    assert check.verdict() == f"controller calibration mismatch: {reason}"
    # the disagreeing parameter is asked for again (a re-flashed controller can clear it)
    assert [m.param_id for m in check.requests((1, 1))] == [name]


def test_several_mismatches_name_the_direction_first():
    """rig.toml's encoders against a plain controller: ten fields disagree; the refusal names a sign
    first (the direction of motion), and says how many more there are."""
    host = _rig_toml_calibration()
    check = CalibrationCheck(host)
    _feed(check, _values(PLAIN))
    assert check.verdict() == ("controller calibration mismatch: S2 encoder sign: controller +1, "
                               "host config -1 (and 9 more)")


@pytest.mark.parametrize("field, host, controller, agrees", [
    ("gear_ratio", 160.0, 160.0 * (1 + 0.5 * REL_TOL), True),
    ("gear_ratio", 160.0, 160.0 * (1 + 2 * REL_TOL), False),
    ("counts_per_rev", 4096, 4096.0, True),
    ("counts_per_rev", 4096, 4097.0, False),
    # a zero offset a float32 cannot hold comes back rounded: still the same calibration
    ("zero_offset", 123_456_789, struct.unpack("<f", struct.pack("<f", 123_456_789.0))[0], True),
    ("zero_offset", 0, 0.5, False),
    ("zero_offset", 0, 1e-7, True),
    ("zero_offset", -2000, -2001.0, False),
])
def test_tolerance_of_float32_parameters(field, host, controller, agrees):
    cal = [EncoderCalibration(**{field: host})] + [EncoderCalibration()] * 5
    check = CalibrationCheck(cal)
    values = _values(cal)
    name = {"gear_ratio": "ENC_GEAR_S1", "counts_per_rev": "ENC_CPR_S1", "zero_offset": "ENC_ZERO_S1"}[field]
    values[name] = controller
    _feed(check, values)
    assert check.confirmed is agrees, check.verdict()


def test_a_parameter_of_another_type_is_counted_and_refused():
    check = CalibrationCheck(PLAIN)
    values = _values(PLAIN)
    del values["ENC_SIGN_S2"]
    _feed(check, values)
    assert check.on_param_value(_pv("ENC_SIGN_S2", 1.0, armlink.MAV_PARAM_TYPE_INT32))
    assert check.rejected == 1
    assert "ENC_SIGN_S2 from the controller has param_type 6, not REAL32" in check.verdict()


def test_reset_and_reboot_require_a_new_read():
    """reset() (the controller rebooted or the link came back) forgets everything; its device time
    going backwards is a reboot; a corrected value after a mismatch confirms (the newest value counts)."""
    check = CalibrationCheck(PLAIN)
    _feed(check, _values(PLAIN))
    assert check.confirmed
    check.reset()
    assert check.verdict() == f"{WAITING} (24 of 24 missing)" and len(check.requests((1, 1))) == 24
    _feed(check, _values(PLAIN))
    assert not check.on_device_time(5_000_000) and not check.on_device_time(5_100_000)
    assert check.confirmed
    assert check.on_device_time(20_000)  # the controller's clock started again
    assert check.verdict().startswith(WAITING) and check.resets == 2
    _feed(check, _values(PLAIN) | {"ENC_GEAR_E": 160.0})
    assert "E encoder gear ratio" in check.verdict()
    check.on_param_value(_pv("ENC_GEAR_E", 100.0))
    assert check.confirmed


def _obs(**kw):
    base = dict(now_ns=10_000_000_000, peers_up=True, state_age_s=0.001, transducer_age_s=0.001,
                neutral=True)
    return Observation(**(base | kw))


def test_the_supervisor_refuses_to_arm_until_calibration_is_confirmed():
    """After the peers/freshness checks and before the controller and input checks: an unconfirmed
    calibration refuses arming with its reason; once "" the same request arms."""
    from armbridge.config import DaemonConfig
    sup = Supervisor(DaemonConfig(arm_neutral_hold_s=0.0))
    sup.update(_obs())
    assert sup.state is State.DISARMED
    why = "controller calibration mismatch: S2 encoder sign: controller -1, host config +1"
    sup.request_arm("button")
    out = sup.update(_obs(calibration=why, controller_fault="e-stop", input_fault="limit violation"))
    assert [t.event for t in out] == ["arm_refused"] and out[0].reason == f"arm request (button) refused: {why}"
    sup.request_arm("button")
    out = sup.update(_obs(calibration=why, transducer_age_s=None))
    assert out[0].reason.endswith("no fresh transducer data")  # freshness first
    sup.request_arm("button")
    out = sup.update(_obs(calibration=""))
    assert sup.state is State.ACTIVE, out


def test_check_calibration_is_a_validated_daemon_key():
    assert from_mapping({}).daemon.check_calibration is True
    assert from_mapping({"daemon": {"check_calibration": False}}).daemon.check_calibration is False
    with pytest.raises(ConfigError, match=r"\[daemon\] check_calibration: expected true or false"):
        from_mapping({"daemon": {"check_calibration": "no"}}, source="x.toml")


def _config_calibration(name: str):
    """[encoders] of a shipped config (only that table: rig.toml names a key file of the real rig)."""
    from dataclasses import asdict
    enc = tomllib.loads((ROOT / "bridge/configs" / name).read_text()).get("encoders", {})
    cfg = from_mapping({"encoders": enc})
    return [EncoderCalibration(**asdict(cfg.encoders[s])) for s in JOINT_SLOTS]


def _rig_toml_calibration():
    return _config_calibration("rig.toml")


@pytest.mark.parametrize("profile, config, verdict", [
    ("bench-rig", "rig.toml", ""),
    ("bench-rig", "bench-rig-sim.toml", ""),
    ("plain", "sim.toml", ""),
    ("bench-rig", "sim.toml", "controller calibration mismatch: S2 encoder sign: controller -1, host config +1"),
    ("plain", "rig.toml", "controller calibration mismatch: S2 encoder sign: controller +1, host config -1"),
])
def test_the_shipped_sim_profiles_match_the_shipped_configs(profile, config, verdict):
    """The simulator's firmware (its own MotorController, PARAM protocol) answers the check's requests:
    bench-rig agrees with bridge/configs/rig.toml's and bench-rig-sim.toml's [encoders], plain with
    sim.toml's (the built-in defaults); across the pairs S2's sign is named first."""
    from armbridge.firmware_sim import SimConfig, Simulator
    sim = Simulator(SimConfig(rig_profile=profile))
    check = CalibrationCheck(_config_calibration(config))
    for req in check.requests((1, 1)):
        for reply in sim.controller.handle(_wire(req, src=(1, 191)), 0):
            check.on_param_value(_wire(reply))
    assert check.verdict().split(" (and")[0] == verdict
