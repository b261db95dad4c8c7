"""The daemon end to end: `armbridge demo`/`run` and `armbridge sim` as real processes over a real PTY,
recordings read back with the reference mcap reader.

Timing-sensitive thresholds (staleness, the firmware's watchdog) are relaxed in these runs (tests/e2e.py:
RELAXED_CONFIG) so a loaded CI machine does not fault them by accident; the fault tests then trigger each
fault on purpose. The `demo` fixture alone is the README's first command on the built-in defaults: the
checks on it read the recording's contract; the closed-loop checks read it only when its movement ran
whole (plain_demo).
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import time
import tomllib
import warnings

import numpy as np
import pytest

from armbridge import synergy as syn, topics
from tests.e2e import (ARMBRIDGE, DaemonProcess, SimulatorProcess, angle_deg, encoder_tables, read_recording,
                       recordings, run_session, tmpfs, wait_for, write_config)

SIM_RELAXED = ["--param", "WD_TIMEOUT_MS=400"]
DOCUMENTED_TOPICS = ["/arm/joint_state", "/arm/setpoint", "/patient/signals", "/synergy/status",
                     "/bridge/state", "/bridge/timing", "/link/stats", "/tf"]


@pytest.fixture(scope="module")
def demo(demo_run):
    """One full `armbridge demo` run (the README's first command; tests/conftest.py, shared with
    tests/test_interop.py), shared by the checks below."""
    return demo_run


def _closed_loop_run(tmp_path_factory, config_extra: str = "", sim_extra=()):
    """The demo scenario with the simulator and `armbridge run` as processes, the daemon's staleness and
    the firmware's set-point watchdog relaxed (tests/e2e.py: run_session): (daemon log, recording).

    The closed-loop checks need the whole scripted movement. With the built-in defaults (50 ms staleness
    and watchdog) a stall of the shared CI machine faults the run partway, the safe outcome but not these
    checks' subject: it happened once in CI, cutting the tangential reach short with no translatory move
    at all. The fault triggers are tested on purpose below and in tests/adversarial."""
    rec, d, rc = run_session(tmp_path_factory.mktemp("closed-loop"), scenario="demo", config_extra=config_extra,
                             sim_extra=list(sim_extra))
    assert rc == 0, d.log[-3000:]
    assert not rec.faults(), f"the run faulted, so its movement is incomplete: {rec.faults()}"
    return d.log, rec


@pytest.fixture(scope="module")
def plain_demo(demo, tmp_path_factory):
    """The demo scenario on the plain rig: the README's demo itself when its movement ran whole, else (a
    stall faulted it on the built-in defaults) a relaxed run (_closed_loop_run), with a warning that says
    so in the test summary."""
    faults = demo[1].faults()
    if not faults:
        return demo
    warnings.warn(pytest.PytestWarning(f"the README demo faulted on its defaults ({faults}): the closed-loop "
                                       "checks run on a relaxed run of the same scenario"))
    return _closed_loop_run(tmp_path_factory)


@pytest.fixture(scope="module")
def bench_demo(tmp_path_factory):
    """The demo on the simulated bench rig (S2 mirrored, E geared 160:1, W 16384 counts/rev, a zero
    offset on every joint) with the daemon configured for it: the encoders of
    bridge/configs/bench-rig-sim.toml, as a relaxed run (_closed_loop_run; the thresholds do not change
    how the arm tracks)."""
    return _closed_loop_run(tmp_path_factory, encoder_tables("bench-rig-sim.toml"), ["--rig-profile", "bench-rig"])


@pytest.fixture(scope="module")
def mujoco_demo(tmp_path_factory):
    """The demo with the simulator on the MuJoCo plant (armbridge sim --plant mujoco; issue 15): the same
    daemon and config, an arm whose joints couple; a relaxed run (_closed_loop_run)."""
    pytest.importorskip("mujoco", reason="the mujoco extra is not installed (pip install 'armbridge[mujoco]')")
    return _closed_loop_run(tmp_path_factory, sim_extra=["--plant", "mujoco"])


# run by .ci/run's second step (pytest -m slow) on the MuJoCo plant
@pytest.fixture(params=["plain", "bench-rig", pytest.param("mujoco", marks=pytest.mark.slow)])
def profile_demo(request):
    """The closed-loop checks below run on both rig profiles (issue 11 item 7) and on the MuJoCo plant."""
    return request.getfixturevalue({"plain": "plain_demo", "bench-rig": "bench_demo", "mujoco": "mujoco_demo"}[
        request.param])


def _active_window(rec):
    """(t_active_ns, t_end_ns) of the first ACTIVE period."""
    t_on = t_off = None
    for t, d in rec.topics["/bridge/state"]:
        if d["state"] == "ACTIVE" and t_on is None:
            t_on = t
        elif t_on is not None and d["previous"] == "ACTIVE" and t_off is None:
            t_off = t
    return t_on, t_off


def _kinematics(rec):
    js = rec.topics["/arm/joint_state"]
    t = np.array([topics.message_time_ns(topics.JOINT_STATE, d, "t_device") for _, d in js],
                 dtype=np.float64) / 1e9
    q = np.array([d["position"] for _, d in js])
    return np.array([lt for lt, _ in js]), t, q


def test_demo_prints_a_summary_with_the_recording_path(demo):
    out, rec = demo
    for word in ("duration", "ticks", "latency", "p50", "p99", "wrist path", "mode changes", "faults"):
        assert word in out
    assert str(rec.path) in out or rec.path.name in out


def test_every_documented_topic_is_present_with_a_schema(demo):
    _, rec = demo
    for topic in DOCUMENTED_TOPICS:
        assert rec.topics.get(topic), f"{topic} missing"
    assert rec.schemas["/tf"] == "foxglove.FrameTransforms"
    assert rec.raw_counts.get("/mavlink/rx/arm", 0) > 1000 and rec.raw_counts.get("/mavlink/tx/arm", 0) > 1000
    js = rec.topics["/arm/joint_state"][0][1]
    assert len(js["position"]) == 5 and len(js["velocity"]) == 5
    assert len(rec.topics["/arm/setpoint"][0][1]["velocity"]) == 6
    sig = rec.topics["/patient/signals"][-1][1]
    assert {"raw", "u", "v_w", "phi", "theta", "buttons", "selector"} <= set(sig)
    st = rec.topics["/synergy/status"][-1][1]
    assert {"mode", "memory", "references", "scale", "limit"} <= set(st)
    geo = rec.metadata["geometry"]
    assert float(geo["a"]) == 0.05 and float(geo["l"]) == 0.30 and json.loads(geo["limits"])
    meta = rec.metadata["armbridge"]
    assert meta["version"] and len(meta["dialect_hash"]) == 64


@pytest.mark.parametrize("which", ["demo", "bench_demo"])
def test_the_recording_carries_the_effective_config(which, request):
    """Without --config (the built-in defaults) and with one: the metadata `config_toml` and the
    `config.toml` attachment hold the same text, and it loads back (armbridge.config.from_mapping) to the
    very configuration the daemon ran with (logs/README.md, "Metadata and attachments")."""
    import dataclasses
    import tomllib

    from armbridge.config import from_mapping, load_config

    _, rec = request.getfixturevalue(which)
    meta = rec.metadata["armbridge"]
    text = meta["config_toml"]
    assert text.strip(), "empty config_toml"
    assert rec.attachments["config.toml"] == ("application/toml", text.encode())
    source = meta["config_source"]
    ran_with = load_config(None if source == "<defaults>" else source)
    assert (which == "demo") == (source == "<defaults>")
    recorded = from_mapping(tomllib.loads(text), source="recorded")
    assert dataclasses.replace(recorded, source="", text="") == dataclasses.replace(ran_with, source="", text="")


def _integers(value, path=""):
    if isinstance(value, bool):
        return
    if isinstance(value, int):
        yield path, value
    elif isinstance(value, dict):
        for k, v in value.items():
            yield from _integers(v, f"{path}.{k}")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _integers(v, f"{path}[{i}]")


def test_no_json_integer_a_javascript_reader_would_round(demo):
    """Every integer in every JSON topic is exact in an IEEE double (|n| <= 2**53), so Foxglove and every
    other JavaScript reader see the recorded value; absolute times are {sec, nsec} objects."""
    _, rec = demo
    worst = {}
    for topic, msgs in rec.topics.items():
        for _, d in msgs:
            for path, n in _integers(d):
                if abs(n) > 2**53:
                    worst.setdefault(f"{topic}{path}", n)
    assert not worst, f"integers above 2**53: {worst}"
    d = rec.topics["/bridge/timing"][-1][1]
    assert topics.time_ns(d["t_rx"]) > 1.6e18 and set(d["t_rx"]) == {"sec", "nsec"}


def test_every_message_validates_against_its_recorded_schema(demo):
    """Each typed topic's messages validate (jsonschema) against the schema document stored in the file."""
    jsonschema = pytest.importorskip("jsonschema", reason="jsonschema is in the test extra")
    _, rec = demo
    for topic, msgs in rec.topics.items():
        schema = json.loads(rec.schema_data[topic])
        v = jsonschema.Draft202012Validator(schema)
        for _, d in msgs[:: max(1, len(msgs) // 500)] + msgs[-1:]:
            errs = sorted(v.iter_errors(d), key=str)
            assert not errs, f"{topic}: {errs[0].message} at {list(errs[0].absolute_path)}"


def test_one_setpoint_per_state_carrying_its_sequence(demo):
    _, rec = demo
    js_seq = rec.field("/arm/joint_state", "seq")
    sp_state_seq = rec.field("/arm/setpoint", "state_seq")
    assert np.array_equal(js_seq, sp_state_seq)
    timing = rec.topics["/bridge/timing"]
    assert all(d["latency_ns"] == topics.time_ns(d["t_tx"]) - topics.time_ns(d["t_rx"]) >= 0
               for _, d in timing)


def _assert_no_motion_before_arming(rec):
    t_on, _ = _active_window(rec)
    assert t_on is not None, "the demo never armed"
    sp = rec.topics["/arm/setpoint"]
    before = [d for t, d in sp if t < t_on]
    assert len(before) > 50
    assert all(d["zero"] and not any(d["velocity"]) for d in before)
    lt, _, q = _kinematics(rec)
    qb = q[lt < t_on]
    assert np.max(np.abs(qb - qb[0])) < 1e-3  # rad: encoder quantisation only


def test_no_motion_before_arming(profile_demo):
    """Until the ACTIVE transition every set-point is zero and the arm does not move."""
    _assert_no_motion_before_arming(profile_demo[1])


def test_no_motion_before_arming_in_the_readme_demo(demo):
    """The same in the README's first command, on the built-in defaults."""
    _assert_no_motion_before_arming(demo[1])


def _phase(rec, mode, min_speed=0.02):
    """Ticks of `mode` in ACTIVE where the measured wrist speed exceeds min_speed (m/s): indices, wrist
    velocity (measured, finite differences over 40 ms), hand directions."""
    lt, t, q = _kinematics(rec)
    modes = rec.field("/synergy/status", "mode")
    zero = rec.field("/arm/setpoint", "zero")
    w = syn.wrist_position(q)
    h = syn.hand_direction(q)
    k = 10  # 40 ms at 250 Hz
    v = np.full_like(w, np.nan)
    v[k:-k] = (w[2 * k:] - w[:-2 * k]) / (t[2 * k:] - t[:-2 * k])[:, None]
    speed = np.linalg.norm(v, axis=1)
    idx = np.nonzero((modes == mode) & (~zero) & (speed > min_speed))[0]
    return idx, v, h, w


def test_wrist_velocity_follows_the_scripted_direction(profile_demo):
    """While moving, the measured wrist velocity points along (phi, theta) from /patient/signals:
    median error below 8 degrees (the regulators and the signal low-pass lag behind the script)."""
    _, rec = profile_demo
    # /patient/signals shares its log time with the tick's /arm/joint_state (the state's receive time)
    sig = {t: d for t, d in rec.topics["/patient/signals"]}
    tick_t = rec.times("/arm/joint_state")
    phi = np.array([sig[t]["phi"] if t in sig else np.nan for t in tick_t], dtype=float)
    theta = np.array([sig[t]["theta"] if t in sig else np.nan for t in tick_t], dtype=float)
    errs = []
    for mode in ("TANGENTIAL", "TRANSLATORY"):
        idx, v, _, _ = _phase(rec, mode)
        idx = idx[np.isfinite(phi[idx])]
        assert len(idx) > 100, f"too little motion in {mode}"
        errs.append(angle_deg(v[idx], syn.direction_vector(phi[idx], theta[idx])))
    err = np.concatenate(errs)
    assert np.median(err) < 8.0, np.percentile(err, [50, 90, 99])


def direction_error_deg(rec) -> np.ndarray:
    """Per moving tick (ACTIVE, TANGENTIAL or TRANSLATORY, measured wrist speed > 0.02 m/s): the angle
    between the commanded wrist velocity (/synergy/status wrist_velocity, from the set-points sent) and
    the measured one (forward kinematics of the measured joints, central differences over 40 ms)."""
    cmd = np.array([d["wrist_velocity"] for _, d in rec.topics["/synergy/status"]], dtype=float)
    errs = []
    for mode in ("TANGENTIAL", "TRANSLATORY"):
        idx, v, _, _ = _phase(rec, mode)
        idx = idx[np.linalg.norm(cmd[idx], axis=1) > 1e-3]
        errs.append(angle_deg(v[idx], cmd[idx]))
    return np.concatenate(errs)


def test_the_bench_rig_moves_the_wrist_the_commanded_way(plain_demo, bench_demo):
    """Issue 11 item 7: on the bench rig (S2 mirrored, E 160:1, an offset on every joint), with the host
    configured for it, the demo arms (the controller's ENC_* agree) and the wrist moves the way it is
    commanded as closely as on the plain rig: median and 90th percentile of the direction error within
    1 and 2 degrees of the plain rig's, and below 8 degrees."""
    plain, bench = direction_error_deg(plain_demo[1]), direction_error_deg(bench_demo[1])
    assert len(bench) > 0.8 * len(plain) > 100, (len(bench), len(plain), bench_demo[1].states())
    pl, be = np.percentile(plain, [50, 90]), np.percentile(bench, [50, 90])  # degrees: median, p90
    assert be[0] < 8.0 and be[0] <= pl[0] + 1.0 and be[1] <= pl[1] + 2.0, (pl, be)


@pytest.mark.slow  # run by .ci/run's second step (pytest -m slow), not the default run
def test_the_mujoco_plant_moves_the_wrist_as_the_builtin_one(plain_demo, mujoco_demo):
    """Issue 15: on the MuJoCo plant (coupled inertia, gravity on the bodies) the demo's wrist moves the
    commanded way and the hand stays colinear about as on the built-in plant: medians within 1 degree
    (direction) and 3 degrees (colinearity) of the built-in plant's, below 8 and 10 degrees."""
    plain, mj = direction_error_deg(plain_demo[1]), direction_error_deg(mujoco_demo[1])
    assert len(mj) > 0.8 * len(plain) > 100, (len(mj), len(plain), mujoco_demo[1].states())
    col = []
    for rec in (plain_demo[1], mujoco_demo[1]):
        idx, v, h, _ = _phase(rec, "TANGENTIAL")
        col.append(np.median(angle_deg(h[idx], v[idx])))
    print(f"\nwrist direction error median: builtin {np.median(plain):.2f}, mujoco {np.median(mj):.2f} deg; "
          f"hand colinearity median: builtin {col[0]:.2f}, mujoco {col[1]:.2f} deg")
    assert np.median(mj) < 8.0 and np.median(mj) <= np.median(plain) + 1.0
    assert col[1] < 10.0 and col[1] <= col[0] + 3.0


def test_tangential_keeps_the_hand_colinear_with_the_wrist_velocity(profile_demo):
    """In tangential mode the hand points along the measured wrist velocity: median error < 10 degrees."""
    _, rec = profile_demo
    idx, v, h, _ = _phase(rec, "TANGENTIAL")
    err = angle_deg(h[idx], v[idx])
    assert np.median(err) < 10.0, np.percentile(err, [50, 90, 99])


def test_translatory_keeps_the_hand_direction(profile_demo):
    """In translatory mode the hand keeps the world direction it had on entering: drift < 5 degrees."""
    _, rec = profile_demo
    modes = rec.field("/synergy/status", "mode")
    _, _, q = _kinematics(rec)
    h = syn.hand_direction(q)
    entry = int(np.nonzero(modes == "TRANSLATORY")[0][0])
    idx, _, _, w = _phase(rec, "TRANSLATORY")
    assert np.linalg.norm(w[idx[-1]] - w[entry]) > 0.05, "the feeding move should carry the wrist > 5 cm"
    drift = angle_deg(h[idx], np.broadcast_to(h[entry], h[idx].shape))
    assert np.max(drift) < 5.0, np.percentile(drift, [50, 99, 100])


def test_replay_of_the_demo_is_bit_exact(demo):
    _, rec = demo
    r = subprocess.run(ARMBRIDGE + ["replay", str(rec.path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "bit-identical" in r.stdout


def test_a_whatif_replay_with_the_recorded_config_records_what_the_daemon_recorded(demo, tmp_path):
    """`replay --config` with the very config the demo ran with: the what-if recording's per-tick topics
    equal the daemon's field by field, and its metadata and attachment are the daemon's (armbridge.publish
    builds both); only the start time, the config's source and `replay_of` differ."""
    _, rec = demo
    cfg = tmp_path / "recorded.toml"
    cfg.write_text(rec.metadata["armbridge"]["config_toml"])
    out = tmp_path / "whatif"
    r = subprocess.run(ARMBRIDGE + ["replay", str(rec.path), "--config", str(cfg), "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert " 0 differ from the recording" in r.stdout, r.stdout
    (path,) = recordings(out)
    whatif = read_recording(path)
    for topic in (topics.SETPOINT, topics.SYNERGY_STATUS):
        recorded = [d for _, d in rec.topics[topic]]
        replayed = [d for _, d in whatif.topics[topic]]
        assert len(replayed) == len(recorded) > 100, topic
        for k, (a, b) in enumerate(zip(recorded, replayed)):
            assert a == b, (topic, k, a, b)
    assert whatif.schemas == {t: rec.schemas[t] for t in whatif.schemas}
    ours, theirs = dict(whatif.metadata["armbridge"]), dict(rec.metadata["armbridge"])
    assert ours.pop("replay_of") == str(rec.path)
    assert ours.pop("config_source") == f"{cfg}" and theirs.pop("config_source") == "<defaults>"
    ours.pop("started_utc"), theirs.pop("started_utc")
    # the effective configuration is the same; its header comment names the source
    assert tomllib.loads(ours.pop("config_toml")) == tomllib.loads(theirs.pop("config_toml"))
    assert ours == theirs
    assert whatif.metadata["geometry"] == rec.metadata["geometry"]
    (name, (media_type, data)), = whatif.attachments.items()
    assert (name, media_type) == (topics.ATTACHMENT_CONFIG, rec.attachments[name][0])
    assert tomllib.loads(data.decode()) == tomllib.loads(rec.attachments[name][1].decode())


def test_arming_is_refused_with_a_non_neutral_input(tmp_path):
    """The patient presses ARM while pushing u1: the request is refused and the arm never moves."""
    scen = tmp_path / "pushing.json"
    samples = [{"t_s": 0.0, "u1": 0.0, "u2": 0.0, "u3": 0.0, "buttons": 0, "selector": 1},
               {"t_s": 1.0, "u1": 0.5, "u2": 0.0, "u3": 0.0, "buttons": 0, "selector": 1},
               {"t_s": 1.5, "u1": 0.5, "u2": 0.0, "u3": 0.0, "buttons": 1, "selector": 1},
               {"t_s": 2.0, "u1": 0.5, "u2": 0.0, "u3": 0.0, "buttons": 0, "selector": 1},
               {"t_s": 3.0, "u1": 0.5, "u2": 0.0, "u3": 0.0, "buttons": 0, "selector": 1}]
    scen.write_text(json.dumps(samples))
    rec, d, rc = run_session(tmp_path, scenario=str(scen), duration=3.5)
    assert rc == 0, d.log[-2000:]
    states = rec.states()
    assert any(s["event"] == "arm_refused" and "neutral" in s["reason"] for s in states), states
    assert not any(s["state"] == "ACTIVE" for s in states)
    assert all(d["zero"] for _, d in rec.topics["/arm/setpoint"])


def _assert_fault_then_still(rec, words, after_s: float = 0.2):
    """A FAULT naming `words` happened; from `after_s` after it every set-point is zero, and nothing
    re-armed."""
    states = rec.states()
    faults = [(i, s) for i, s in enumerate(states) if s["event"] == "fault"]
    assert faults, states
    alternatives = words if isinstance(words, tuple) else (words,)
    assert any(w in s["reason"] for _, s in faults for w in alternatives), [s["reason"] for _, s in faults]
    t_fault = [t for t, s in rec.topics["/bridge/state"] if s["event"] == "fault"][0]
    later = [s for s in states[faults[0][0] + 1:] if s["state"] == "ACTIVE"]
    assert not later, f"re-armed by itself: {later}"
    sp = [(t, d) for t, d in rec.topics["/arm/setpoint"] if t >= t_fault]
    assert all(d["zero"] and not any(d["velocity"]) for _, d in sp)
    return t_fault


@pytest.mark.parametrize("sim_extra, words", [
    (["--at", "4.0:FLT_FW=1"], "firmware fault"),
    # a stalled joint: the firmware's stall flag or the host's no-motion check, whichever comes first
    # (these two also run in tests/test_fault_campaign.py; here in the slow run)
    pytest.param(["--at", "4.0:FLT_STALL=3"], ("stall", "encoder stuck"), marks=pytest.mark.slow),
    pytest.param(["--at", "4.0:FLT_ENC_JUMP=1"], "", marks=pytest.mark.slow),  # encoder fault or limit
    # every frame dropped: stale state / link down (also tests/adversarial: test_joint_state_silence_faults)
    pytest.param(["--at", "4.0:FLT_DROP=1"], "stale", marks=pytest.mark.slow),
])
def test_each_fault_trigger_stops_the_arm(tmp_path, sim_extra, words):
    """Injected while the arm is ACTIVE and moving (the reach scenario), each fault gives FAULT with its
    reason, zero set-points from then on, and no re-arm; the daemon keeps running and exits 0."""
    rec, d, rc = run_session(tmp_path, scenario="reach", duration=6.0, sim_extra=sim_extra)
    assert rc == 0, d.log[-2000:]
    _assert_fault_then_still(rec, words)


@pytest.mark.slow  # run by .ci/run's second step (pytest -m slow), not the default run
def test_pty_disappears_and_returns(tmp_path):
    """The simulator's PTY vanishes at 4 s for 1.5 s: the daemon survives, goes to FAULT, reconnects,
    and the arm stays still (set-points zero) without a re-arm."""
    link = tmp_path / "arm-tty"
    rec, d, rc = run_session(tmp_path, scenario="reach", duration=8.0,
                             sim_extra=["--link-path", str(link), "--disconnect", "4.0:1.5"])
    assert rc == 0, d.log[-2000:]
    t_fault = _assert_fault_then_still(rec, "")
    # it reconnected: joint states arrive again after the outage
    js_t = rec.times("/arm/joint_state")
    assert np.sum(js_t > t_fault + int(2.0e9)) > 50, "no joint state after the PTY came back"
    stats = [d for _, d in rec.topics["/link/stats"]]
    assert stats[-1]["reconnects"] >= 1


def test_sigterm_leaves_a_valid_file_and_exits_0(tmp_path):
    out = tmp_path / "logs"
    with SimulatorProcess(scenario="reach", rate_hz=250, baud=921600, seed=1, extra=SIM_RELAXED) as sim:
        d = DaemonProcess(sim.device, out, write_config(tmp_path)).start()
        assert wait_for(lambda: recordings(out) and recordings(out)[0].stat().st_size > 20000, 30)
        time.sleep(3.0)
        d.signal(signal.SIGTERM)
        rc = d.wait(20)
    assert rc == 0, d.log[-2000:]
    rec = read_recording(recordings(out)[0], seeking=True)  # uses the summary and index
    assert len(rec.topics["/arm/joint_state"]) > 300
    sp = rec.topics["/arm/setpoint"]
    assert sp, "no set-points recorded"
    assert "daemon stopping" in " ".join(s["reason"] for s in rec.states()) or \
        rec.states()[-1]["state"] != "ACTIVE"


@pytest.mark.slow  # run by .ci/run's second step (pytest -m slow): the default run's 10-minute budget
def test_sigkill_loses_at_most_the_last_second(tmp_path):
    """SIGKILL mid-run: `armbridge recover` restores an indexed file holding every tick recorded up to
    one second before the kill."""
    out = tmp_path / "logs"
    with SimulatorProcess(scenario="reach", rate_hz=250, baud=921600, seed=1, extra=SIM_RELAXED) as sim:
        d = DaemonProcess(sim.device, out, write_config(tmp_path)).start()
        assert wait_for(lambda: recordings(out) and recordings(out)[0].stat().st_size > 20000, 30)
        time.sleep(3.0)
        t_kill = time.time_ns()
        d.signal(signal.SIGKILL)
        d.wait(10)
    src = recordings(out)[0]
    fixed = tmp_path / "recovered.mcap"
    r = subprocess.run(ARMBRIDGE + ["recover", str(src), "-o", str(fixed)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    rec = read_recording(fixed, seeking=True)
    last = rec.times("/arm/joint_state").max()
    assert last >= t_kill - 1_000_000_000, f"lost {(t_kill - last) / 1e9:.2f} s before the kill"


@pytest.mark.slow  # run by .ci/run's second step (pytest -m slow): the default run's 10-minute budget
def test_disk_full_stops_recording_and_the_arm(tmp_path):
    """Recording onto a 1 MiB tmpfs: when it fills, recording stops with a clear error, the daemon
    brings the arm to a safe stop (FAULT: zero set-points) and what was written stays readable."""
    with tmpfs(tmp_path / "tiny", "size=1m") as mnt:
        out = mnt / "logs"
        cfg = write_config(tmp_path, "[recording]\nmin_free_bytes = 0\n")
        with SimulatorProcess(scenario="reach", rate_hz=500, baud=921600, seed=1, extra=SIM_RELAXED) as sim:
            d = DaemonProcess(sim.device, out, cfg, ["--duration", "60"]).start()
            # the error itself: tmp_path (in every log line naming the file) holds the word "disk" too
            assert wait_for(lambda: "recording stopped: disk full writing" in d.log, 55), d.log[-3000:]
            time.sleep(0.5)
            assert d.proc.poll() is None, "the daemon died on a full disk"
            assert "-> FAULT" in d.log, d.log[-3000:]
            d.signal(signal.SIGTERM)
            rc = d.wait(20)
        assert rc == 0, d.log[-2000:]
        src = recordings(out)[0]
        fixed = tmp_path / "recovered.mcap"
        r = subprocess.run(ARMBRIDGE + ["recover", str(src), "-o", str(fixed)], capture_output=True, text=True,
                           timeout=60)
        # 0: the recorder could still finish the file; 3: the full disk left it without its data end
        assert r.returncode in (0, 3), r.stdout + r.stderr
        rec = read_recording(fixed)
        assert len(rec.topics["/arm/joint_state"]) > 100


def _quat_to_matrix(r):
    x, y, z, w = r["x"], r["y"], r["z"], r["w"]
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def test_tf_chain_composes_to_the_measured_wrist(demo):
    """Composing the /tf transforms world -> ... -> wrist gives the wrist of the same tick's joint state
    (to 1 µm), so Foxglove shows the arm where the encoders say it is."""
    _, rec = demo
    js = {t: d for t, d in rec.topics["/arm/joint_state"]}
    checked = 0
    for t, d in rec.topics["/tf"][::25]:
        r, p = np.eye(3), np.zeros(3)
        frames = {}
        for tr in d["transforms"]:
            tt = tr["translation"]
            p = p + r @ np.array([tt["x"], tt["y"], tt["z"]])
            r = r @ _quat_to_matrix(tr["rotation"])
            frames[tr["child_frame_id"]] = (p, r)
        q = np.array(js[t]["position"])
        assert np.allclose(frames["wrist"][0], syn.wrist_position(q), atol=1e-6)
        assert np.allclose(frames["hand"][1][:, 0], syn.hand_direction(q), atol=1e-6)
        checked += 1
    assert checked > 10


@pytest.mark.slow  # run by .ci/run's second step (pytest -m slow): the default run's 10-minute budget
def test_operator_arms_and_disarms_over_command_long(tmp_path):
    """`armbridge arm` (COMMAND_LONG on the operator link) arms a daemon whose patient never presses the
    button; `armbridge disarm` returns it to DISARMED."""
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    scen = tmp_path / "quiet.json"
    scen.write_text(json.dumps([{"t_s": 0.0, "u1": 0, "u2": 0, "u3": 0, "buttons": 0, "selector": 1},
                                {"t_s": 30.0, "u1": 0, "u2": 0, "u3": 0, "buttons": 0, "selector": 1}]))
    out = tmp_path / "logs"
    with SimulatorProcess(scenario=str(scen), rate_hz=250, baud=921600, seed=1, extra=SIM_RELAXED) as sim:
        d = DaemonProcess(sim.device, out, write_config(tmp_path),
                          ["--operator", f"udp://127.0.0.1:{port}?listen=1", "--duration", "8"]).start()
        assert wait_for(lambda: "DISCONNECTED -> DISARMED" in d.log, 30), d.log[-2000:]
        time.sleep(0.5)
        arm = subprocess.run(ARMBRIDGE + ["arm", "--to", f"udp://127.0.0.1:{port}"], capture_output=True,
                             text=True, timeout=30)
        assert arm.returncode == 0, arm.stdout + arm.stderr
        assert "ACCEPTED" in arm.stdout and "ACTIVE" in arm.stdout
        disarm = subprocess.run(ARMBRIDGE + ["disarm", "--to", f"udp://127.0.0.1:{port}"], capture_output=True,
                                text=True, timeout=30)
        assert disarm.returncode == 0, disarm.stdout + disarm.stderr
        assert d.wait(30) == 0
    states = read_recording(recordings(out)[0]).states()
    seq = [(s["previous"], s["state"]) for s in states if s["event"] == "transition"]
    assert ("DISARMED", "ACTIVE") in seq and ("ACTIVE", "DISARMED") in seq
    # `armbridge arm` sends as 255/25, [commands] cli_senders by default: the arm source is "cli", which
    # [daemon] sources can forbid (tests/test_authority.py)
    assert any(s["reason"] == "armed by cli" for s in states if s["state"] == "ACTIVE"), states


@pytest.mark.slow  # run by .ci/run's second step (pytest -m slow), not the default run
def test_sighup_rotates_the_recording(tmp_path):
    """SIGHUP closes the current part and starts the next; both parts are complete, indexed files."""
    out = tmp_path / "logs"
    with SimulatorProcess(scenario="tremor", rate_hz=250, baud=921600, seed=1, extra=SIM_RELAXED) as sim:
        d = DaemonProcess(sim.device, out, write_config(tmp_path), ["--duration", "6"]).start()
        assert wait_for(lambda: recordings(out) and recordings(out)[0].stat().st_size > 20000, 30)
        time.sleep(1.0)
        d.signal(signal.SIGHUP)
        assert d.wait(30) == 0, d.log[-2000:]
    parts = recordings(out)
    assert len(parts) == 2, parts
    counts = [len(read_recording(p, seeking=True).topics["/arm/joint_state"]) for p in parts]
    assert all(c > 100 for c in counts), counts


def test_analyze_of_the_demo_matches_figures_computed_from_the_raw_topics(demo, tmp_path):
    """`armbridge analyze --json` on the demo's recording: ticks, latency percentiles, late ticks, wrist
    path length, time in each movement type and the translatory drift agree with values computed here
    from the topics read by the reference reader."""
    _, rec = demo
    r = subprocess.run(ARMBRIDGE + ["analyze", str(rec.path), "--json", "--report", str(tmp_path / "r.md")],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-2000:]
    a = json.loads(r.stdout.splitlines()[0])
    lat = rec.field("/bridge/timing", "latency_ns").astype(float) / 1e3
    assert a["ticks"] == len(rec.topics["/arm/joint_state"])
    assert a["latency_us"]["p50"] == pytest.approx(np.percentile(lat, 50), rel=1e-6)
    assert a["latency_us"]["p99"] == pytest.approx(np.percentile(lat, 99), rel=1e-6)
    assert a["late_ticks"]["count"] == int(np.sum(rec.field("/bridge/timing", "late")))
    _, _, q = _kinematics(rec)
    w = syn.wrist_position(q)
    assert a["wrist"]["path_length_m"] == pytest.approx(np.sum(np.linalg.norm(np.diff(w, axis=0), axis=1)),
                                                        rel=1e-6)
    t = rec.times("/synergy/status").astype(float) / 1e9
    modes = rec.field("/synergy/status", "mode")
    dt = np.diff(t)
    for mode in ("TANGENTIAL", "TRANSLATORY"):
        assert a["time_in_mode_s"][mode] == pytest.approx(np.sum(dt[modes[:-1] == mode]), abs=0.05)
    assert a["wrist"]["translatory_drift_deg"]["max"] < 5.0
    report = (tmp_path / "r.md").read_text()
    assert ".png" in report


def test_export_and_view_of_the_demo(demo, tmp_path):
    """The demo's recording exports to Parquet (joint state round-trips exactly) and to a Rerun .rrd."""
    import pyarrow.parquet as pq

    _, rec = demo
    r = subprocess.run(ARMBRIDGE + ["export", str(rec.path), "--parquet", str(tmp_path / "pq")],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-2000:]
    files = list((tmp_path / "pq").rglob("*.parquet"))
    js_file = [f for f in files if "joint_state" in str(f)]
    assert js_file, files
    table = pq.read_table(js_file[0]).to_pydict()
    assert table["log_time_ns"] == list(rec.times("/arm/joint_state"))
    r = subprocess.run(ARMBRIDGE + ["view", str(rec.path), "--save", str(tmp_path / "demo.rrd")],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-2000:]
    import rerun as rr
    paths = set(rr.chunk.RrdReader(tmp_path / "demo.rrd").stream().collect().schema().entity_paths())
    assert {"/arm/links", "/arm/wrist_path", "/arm/hand", "/signals/v_w", "/joints/gamma_e",
            "/timing/latency_us"} <= paths, paths


def test_a_truncated_demo_recording_is_analysed_as_far_as_readable(demo, tmp_path):
    """The demo's file cut at 60 %: analyze names the damage on stderr, exits 1 and still reports the
    ticks before the cut; recover then gives a valid file with those ticks."""
    _, rec = demo
    data = rec.path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    r = subprocess.run(ARMBRIDGE + ["analyze", str(cut), "--json"], capture_output=True, text=True, timeout=180)
    assert r.returncode == 1, r.stdout + r.stderr
    assert str(cut) in r.stderr
    a = json.loads(r.stdout.splitlines()[0])
    n = len(rec.topics["/arm/joint_state"])
    assert 0.3 * n < a["ticks"] < n
    fixed = tmp_path / "fixed.mcap"
    r = subprocess.run(ARMBRIDGE + ["recover", str(cut), "-o", str(fixed)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 3, r.stdout + r.stderr  # 3: recovered, but the file was cut short
    assert len(read_recording(fixed).topics["/arm/joint_state"]) >= a["ticks"] - 600


def test_replay_reports_the_first_divergence(demo, tmp_path):
    """A recording whose 100th set-point was altered replays with exit status 1, naming that tick, the
    joint and the size of the difference."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    _, rec = demo
    bad = tmp_path / "altered.mcap"
    with open(rec.path, "rb") as src, open(bad, "wb") as dst:
        reader = make_reader(src)
        w = Writer(dst)
        w.start()
        schema_ids, channel_ids, n_sp = {}, {}, 0
        for m in reader.iter_metadata():
            w.add_metadata(m.name, dict(m.metadata))
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema is not None and schema.id not in schema_ids:
                schema_ids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channel_ids:
                channel_ids[channel.id] = w.register_channel(channel.topic, channel.message_encoding,
                                                             schema_ids.get(channel.schema_id, 0))
            data = message.data
            if channel.topic == "/arm/setpoint":
                n_sp += 1
                if n_sp == 100:
                    d = json.loads(data)
                    d["velocity"][0] += 1e-3
                    data = json.dumps(d).encode()
            w.add_message(channel_ids[channel.id], message.log_time, data, message.publish_time)
        w.finish()
    r = subprocess.run(ARMBRIDGE + ["replay", str(bad)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "DIVERGES at tick 99" in r.stdout and "joint S1" in r.stdout and "0.001" in r.stdout


@pytest.mark.slow  # the what-if pipeline is also in test_a_whatif_replay_with_the_recorded_config...
def test_replay_what_if_writes_a_new_recording(demo, tmp_path):
    """`replay --config` with a slower v_max re-runs the session open loop: a new recording whose
    set-points differ while the arm was moving, with the new config in its metadata."""
    _, rec = demo
    cfg = tmp_path / "slow.toml"
    cfg.write_text("[synergy.mapping]\nv_max = 0.05\n")
    r = subprocess.run(ARMBRIDGE + ["replay", str(rec.path), "--config", str(cfg), "--out", str(tmp_path / "w")],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr
    new = recordings(tmp_path / "w")
    assert len(new) == 1
    w = read_recording(new[0])
    assert "v_max = 0.05" in w.metadata["armbridge"]["config_toml"]
    old_v = np.array(rec.field("/arm/setpoint", "velocity").tolist())
    new_v = np.array(w.field("/arm/setpoint", "velocity").tolist())
    assert new_v.shape == old_v.shape
    moving = np.abs(old_v[:, 1]) > 1e-3
    assert moving.sum() > 100
    assert np.all(np.abs(new_v[moving, 1]) < np.abs(old_v[moving, 1]) + 1e-12)


def _recorded_transducer_frames(path) -> list[tuple[int, list[int]]]:
    """(log time ns, channels) of every ARM_TRANSDUCER frame the daemon received, as recorded raw."""
    from mcap.reader import make_reader

    from armbridge.drivers import armlink

    mav, out = armlink.MAVLink(None, 0, 0), []
    with open(path, "rb") as f:
        for _, ch, msg in make_reader(f).iter_messages(log_time_order=True):
            if ch.topic.startswith("/mavlink/rx/") and ch.topic != "/mavlink/rx/operator":
                for m in mav.parse_buffer(msg.data) or []:
                    if m.get_type() == "ARM_TRANSDUCER":
                        out.append((msg.log_time, list(m.channels)))
    return out


@pytest.mark.slow  # run by .ci/run's second step (pytest -m slow): the default run's 10-minute budget
def test_replay_feeds_the_patient_stream_to_a_live_link(demo):
    """`replay --to udp://...` acts as the transducer board: every recorded sample (the raw ARM_TRANSDUCER
    frames, not /patient/signals, which holds the one each tick acted on) arrives in order, with its
    channels, at the recorded pace times 1/rate."""
    from armbridge.drivers.link import open_link

    _, rec = demo
    with open_link("udp://127.0.0.1:0?listen=1", heartbeat=False, name="rx") as link:
        port = link.address[1]
        # this test's reader, not the replay, is what a loaded machine holds up: a receive buffer of a
        # few seconds of the stream (not the default ~0.5 s), so a stall here is not counted as loss
        sock = link._sock
        try:
            sock.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", 33), 4 << 20)
        except OSError:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        p = subprocess.Popen(ARMBRIDGE + ["replay", str(rec.path), "--to", f"udp://127.0.0.1:{port}",
                                          "--rate", "4"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
        got = []
        while True:
            rx = link.recv(timeout=0.5)
            if rx is None:
                if p.poll() is not None:
                    break
                continue
            if rx.msg.get_type() == "ARM_TRANSDUCER":
                got.append((time.monotonic(), list(rx.msg.channels), rx.msg.buttons, rx.msg.selector))
        out, err = p.communicate(timeout=10)
    assert p.returncode == 0, out + err
    sig = _recorded_transducer_frames(rec.path)
    assert len(got) >= 0.95 * len(sig)
    recorded = [channels for _, channels in sig]
    assert [g[1] for g in got[:50]] == recorded[:50]
    span_rec = (sig[-1][0] - sig[0][0]) / 1e9
    span = got[-1][0] - got[0][0]
    assert span == pytest.approx(span_rec / 4, rel=0.25)


@pytest.mark.slow  # run by .ci/run's second step (pytest -m slow): the default run's 10-minute budget
def test_a_burst_of_states_is_answered_once_and_replays_bit_exact(tmp_path):
    """The daemon is frozen (SIGSTOP) for 60 ms three times while the simulator streams: the states pile
    up in the line and arrive in one read, the daemon acts on the newest state of each read and skips the
    stale ones (counted as coalesced, still recorded raw), and `armbridge replay` applies the same rule:
    bit-identical. (The simulator is not the one frozen: after a stall of its own it sends one state, not
    the periods it owes, as a controller would.)"""
    out = tmp_path / "logs"
    with SimulatorProcess(scenario="reach", rate_hz=500, baud=921600, seed=1, extra=SIM_RELAXED) as sim:
        d = DaemonProcess(sim.device, out, write_config(tmp_path), ["--duration", "6"]).start()
        assert wait_for(lambda: recordings(out) and recordings(out)[0].stat().st_size > 20000, 30)
        for _ in range(3):
            time.sleep(0.5)
            d.proc.send_signal(signal.SIGSTOP)
            time.sleep(0.06)
            d.proc.send_signal(signal.SIGCONT)
        assert d.wait(30) == 0, d.log[-2000:]
        stdout = d.proc.stdout.read()
    line = next(ln for ln in stdout.splitlines() if ln.startswith("ticks:"))
    ticks = int(line.split()[1].rstrip(","))
    coalesced = int(line.split("coalesced ")[1].split()[0])
    assert coalesced >= 3, line
    rec = read_recording(recordings(out)[0])
    assert len(rec.topics["/arm/joint_state"]) == ticks  # one typed record per tick acted on
    assert rec.raw_counts["/mavlink/rx/arm"] > ticks + coalesced  # every frame recorded raw, skipped too
    r = subprocess.run(ARMBRIDGE + ["replay", str(recordings(out)[0])], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "bit-identical" in r.stdout
