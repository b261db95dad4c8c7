"""The simulator's rig profile (firmware_sim/rig.py): the encoders as mounted, the firmware's own
calibration (ENC_*, read-only over PARAM), and what a joint does when the two disagree (a mis-flashed
controller). Seen from a scripted host over a real PTY (lockstep) where the wire matters.

All fail on 8161f93: there the simulator has one counts/rev and gear for every joint, no sign or zero
offset, no rig profiles, no ENC_* parameters and no --rig-profile / --flash flags."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest

from armbridge.drivers import armlink as al
from armbridge.firmware_sim import SimConfig
from armbridge.firmware_sim.params import ParamTable
from armbridge.firmware_sim.plant import Encoders
from armbridge.firmware_sim.rig import PLAIN, JointEncoder, RigProfileError, get_rig_profile, profile_names
from armbridge.firmware_sim.testhost import connected

SLOTS = ("S1", "S2", "S3", "E", "W", "S4")
S1, S2, S3, E, W = range(5)
BENCH = {  # firmware_sim/rigs/bench-rig.toml, written out: (counts/rev, gear, sign, zero)
    "S1": (4096, 100.0, 1, 1500), "S2": (4096, 100.0, -1, 1024), "S3": (4096, 100.0, 1, -2000),
    "E": (4096, 160.0, 1, 3000), "W": (16384, 50.0, 1, 512), "S4": (4096, 100.0, 1, -800)}


def test_shipped_profiles():
    """plain is today's 4096/100/+1/0 everywhere; bench-rig has S2 mirrored, E on 160:1, another
    counts/rev on W and a non-zero zero on every joint."""
    assert {"plain", "bench-rig"} <= set(profile_names())
    assert get_rig_profile("plain").joints == PLAIN.joints == (JointEncoder(4096, 100.0, 1, 0),) * 6
    bench = get_rig_profile("bench-rig")
    assert bench.name == "bench-rig"
    assert {s: (j.counts_per_rev, j.gear_ratio, j.sign, j.zero_offset) for s, j in zip(SLOTS, bench.joints)} == BENCH


def test_encoders_count_as_mounted():
    """counts = zero_offset + round(sign * angle * counts_per_rev * gear / 2 pi); velocity = count
    difference / period (the offset cancels)."""
    joints = get_rig_profile("bench-rig").joints
    enc = Encoders(joints)
    q0 = [0.1, 0.3, -0.2, 1.6, 0.05, -0.8]
    c0, v0 = enc.sample(q0, 0.002)
    for i, (cpr, gear, sign, zero) in enumerate(BENCH.values()):
        assert c0[i] == zero + round(sign * q0[i] * cpr * gear / (2 * math.pi))
    assert v0 == [0.0] * 6
    q1 = [x + 1e-3 for x in q0]
    c1, v1 = enc.sample(q1, 0.002)
    assert all(v == (a - b) / 0.002 for v, a, b in zip(v1, c1, c0))
    assert v1[S2] < 0 < v1[S1]  # S2 counts down when its angle grows
    assert v1[E] == pytest.approx(1e-3 * 4096 * 160 / (2 * math.pi) / 0.002, abs=1 / 0.002)


@pytest.mark.parametrize("text, words", [
    ("[joints.S2]\nsign = 0\n", "[joints.S2].sign: must be +1 or -1"),
    ("[joints.E]\ngear_ratio = -160\n", "[joints.E].gear_ratio"),
    ("[joints.W]\ncounts_per_rev = 4096.5\n", "[joints.W].counts_per_rev: must be an integer"),
    ("[joints.S1]\nzero_offset = 1.5\n", "[joints.S1].zero_offset: must be an integer"),
    ("[joints.S1]\nzero_offset = 2147483000\n", "counts overflow int32"),
    ("[joints.S1]\nsing = 1\n", "unknown key(s) ['sing']"),
    ("[joints.S9]\nsign = 1\n", "unknown joint(s) ['S9']"),
    ("gear = 1\n", "unknown key(s) ['gear']"),
    ("[joints\n", "invalid TOML"),
])
def test_bad_profile_files_are_named(tmp_path, text, words):
    p = tmp_path / "rig.toml"
    p.write_text(text)
    with pytest.raises(RigProfileError) as err:
        get_rig_profile(str(p))
    assert str(p) in str(err.value) and words in str(err.value)


def test_a_profile_built_in_code_is_checked_too():
    from armbridge.firmware_sim import Simulator
    from armbridge.firmware_sim.rig import RigProfile
    with pytest.raises(RigProfileError, match=r"\[joints.S2\].sign: must be \+1 or -1"):
        Simulator(SimConfig(rig_profile=RigProfile("x", (JointEncoder(), JointEncoder(sign=0)) + (JointEncoder(),) * 4)))
    with pytest.raises(RigProfileError, match="expected 6 JointEncoder"):
        Simulator(SimConfig(rig_profile=RigProfile("x", (JointEncoder(),))))


def test_unknown_profile_name():
    with pytest.raises(RigProfileError, match="unknown rig profile 'nope'.*bench-rig"):
        get_rig_profile("nope")


def _read(host, name):
    host.send(al.MAVLink_param_request_read_message(1, 1, name.encode(), -1))
    return host.wait_for("PARAM_VALUE", 5.0, pred=lambda m: m.param_id == name)


def test_enc_params_report_the_profile_read_only_over_the_wire():
    """ENC_* over PARAM_REQUEST_READ report the profile (REAL32); PARAM_SET on one is refused, counted,
    answered with the unchanged value, and changes nothing the encoders report."""
    with connected(SimConfig(lockstep=True, rig_profile="bench-rig")) as (sim, host):
        for s, (cpr, gear, sign, zero) in BENCH.items():
            got = [_read(host, f"ENC_{f}_{s}") for f in ("CPR", "GEAR", "SIGN", "ZERO")]
            assert [m.param_value for m in got] == [cpr, gear, sign, zero], s
            assert all(m.param_type == al.MAV_PARAM_TYPE_REAL32 for m in got)
        before = sim.params.rejected
        host.send(al.MAVLink_param_set_message(1, 1, b"ENC_SIGN_S2", 1.0, al.MAV_PARAM_TYPE_REAL32))
        pv = host.wait_for("PARAM_VALUE", 5.0, pred=lambda m: m.param_id == "ENC_SIGN_S2")
        assert pv is not None and pv.param_value == -1.0
        assert sim.params.rejected == before + 1 and sim.params["ENC_SIGN_S2"] == -1.0
        assert sim.controller.encoders.counts_per_rad[S2] < 0


def test_enc_params_are_refused_as_overrides_and_can_be_absent():
    with pytest.raises(ValueError, match="ENC_SIGN_S2 is read-only"):
        ParamTable({"ENC_SIGN_S2": 1.0}, calibration=PLAIN.joints)
    from armbridge.firmware_sim import Simulator
    assert "ENC_CPR_S1" not in Simulator(SimConfig(enc_params=False)).params.names()


def _drive(config, slot, v, n=150):
    """Enable, command `v` rad/s on `slot` for n periods; (first, last) state of the run."""
    with connected(config) as (sim, host):
        host.enable(True)
        assert host.wait_for("COMMAND_ACK", 5.0).result == al.MAV_RESULT_ACCEPTED
        sp = [0.0] * 6
        sp[slot] = v
        s = host.run(n, answer=lambda m: sp)
        return sim, s[0], s[-1]


@pytest.mark.parametrize("slot", [S2, E, W])
def test_regulators_work_in_joint_space_on_a_non_trivial_rig(slot):
    """On bench-rig a set-point in joint rad/s moves the joint at that speed and that way: decoded with
    the rig's own calibration, the measured velocity follows it (S2 mirrored, E geared 160:1, W 16384
    counts/rev), as on the plain rig."""
    cpr, gear, sign, _ = BENCH[SLOTS[slot]]
    k = sign * cpr * gear / (2 * math.pi)
    sim, first, last = _drive(SimConfig(lockstep=True, rig_profile="bench-rig"), slot, 0.4)
    assert last.velocity[slot] / k == pytest.approx(0.4, abs=0.02)
    assert (last.position[slot] - first.position[slot]) / k > 0.05
    assert sim.controller.plant.qd[slot] == pytest.approx(0.4, abs=0.02)  # the joint itself


@pytest.mark.parametrize("flash, slot, true_v, k_flashed", [
    # the firmware believes S2 is mounted +1: the joint moves the other way (its counts rise)
    ({"ENC_SIGN_S2": 1}, S2, -0.4, 4096 * 100 / (2 * math.pi)),
    # the firmware believes E has a 100:1 gear: the joint moves at 100/160 of the set-point
    ({"ENC_GEAR_E": 100}, E, 0.4 * 100 / 160, 4096 * 100 / (2 * math.pi)),
])
def test_a_mis_flashed_controller_moves_the_joint_its_own_way(flash, slot, true_v, k_flashed):
    """--flash: the controller's calibration (and its ENC_* report) differs from the rig's encoders.
    It then drives the joint by its own belief: the joint's true velocity is the set-point scaled by
    k_flashed / k_mounted, and what the rig's true calibration decodes from the counts is that true
    velocity; what the flashed calibration decodes is the set-point (its loop is closed on itself)."""
    sim, first, last = _drive(SimConfig(lockstep=True, rig_profile="bench-rig", flash=flash), slot, 0.4)
    name = next(iter(flash))
    assert sim.params[name] == float(flash[name])
    cpr, gear, sign, _ = BENCH[SLOTS[slot]]
    k_true = sign * cpr * gear / (2 * math.pi)
    assert sim.controller.plant.qd[slot] == pytest.approx(true_v, abs=0.02)
    assert last.velocity[slot] / k_true == pytest.approx(true_v, abs=0.02)
    assert last.velocity[slot] / k_flashed == pytest.approx(0.4, abs=0.02)


def test_cli_rig_profile_flags(tmp_path):
    """`armbridge sim` refuses an unknown profile, a bad profile file, a --flash of a non-ENC name and a
    --param of a read-only ENC_* parameter, each with the reason and exit 2."""
    bad = tmp_path / "bad.toml"
    bad.write_text("[joints.S2]\nsign = 2\n")
    for extra, words in ((["--rig-profile", "nope"], "unknown rig profile"),
                         (["--rig-profile", str(bad)], "[joints.S2].sign"),
                         (["--flash", "KP_S1=3"], "not an encoder parameter"),
                         (["--param", "ENC_SIGN_S2=1"], "read-only")):
        r = subprocess.run([sys.executable, "-m", "armbridge.cli", "sim", "--pty"] + extra, capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 2 and words in r.stderr, (extra, r.stderr[-500:])
        assert "Traceback" not in r.stderr
