"""armbridge analyze: every figure against a value computed here, independently, from the raw topics of
a synthetic session (read with mcap's reference reader), and against the ground truth it was built from."""

from __future__ import annotations

import bisect
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from armbridge.topics import JOINT_STATE, message_time_ns
from armbridge.offline.analysis import analyze
from armbridge.offline.recording import load_session
from session_factory import A_M, L_M, SessionSpec, write_session

ARMBRIDGE = str(Path(sys.executable).with_name("armbridge"))
SPEC = SessionSpec()
DT = 1.0 / SPEC.rate_hz


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    path = tmp_path_factory.mktemp("ana") / "session.mcap"
    truth = write_session(path, SPEC)
    topics: dict = {}
    times = []
    with open(path, "rb") as fh:
        for _s, ch, m in make_reader(fh).iter_messages(log_time_order=False):
            times.append(m.log_time)
            if ch.message_encoding == "json":
                topics.setdefault(ch.topic, []).append((m.log_time, json.loads(m.data)))
    result = analyze(load_session(path))
    return path, truth, topics, (min(times), max(times)), result


def _mat(axis, t):
    c, s = math.cos(t), math.sin(t)
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]), "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


def fk_chain(q):
    """Homogeneous composition of the chain in paper-notes.md, one sample at a time."""
    gs, bs, al, ge, gw = q
    T = np.eye(4)
    for op, val in (("R", ("z", gs)), ("T", A_M), ("R", ("y", bs)), ("T", A_M), ("R", ("x", al)), ("T", A_M),
                    ("R", ("z", -ge / 2)), ("T", L_M), ("R", ("z", ge)), ("T", L_M), ("R", ("z", gw))):
        M = np.eye(4)
        if op == "R":
            M[:3, :3] = _mat(*val)
        else:
            M[0, 3] = val
        T = T @ M
    return T[:3, 3], T[:3, 0]


def test_duration_ticks_latency_and_late(rec):
    """Duration spans every message; ticks = /bridge/timing messages; latency p50/p99/max and the
    50 µs histogram come from latency_ns; late ticks count the late flags."""
    _, truth, topics, (t0, t1), r = rec
    assert r["duration_s"] == pytest.approx((t1 - t0) / 1e9)
    timing = topics["/bridge/timing"]
    assert r["ticks"] == len(timing) == len(truth.t_host_ns)
    lat = sorted(m["latency_ns"] / 1000 for _, m in timing)
    assert r["latency_us"]["max"] == pytest.approx(lat[-1])
    assert r["latency_us"]["p50"] == pytest.approx(np.percentile(lat, 50))
    assert r["latency_us"]["p99"] == pytest.approx(np.percentile(lat, 99))
    counts = [0] * 100
    for _, m in timing:
        if m["latency_ns"] < 5_000_000:
            counts[m["latency_ns"] // 50_000] += 1
    assert r["latency_histogram"]["counts"] == counts
    late = sum(m["late"] for _, m in timing)
    assert late == sum(1 for k in SPEC.late_ticks if k < len(timing)) > 0
    assert r["late_ticks"] == {"count": late, "percent": pytest.approx(100 * late / len(timing))}


def test_link_statistics_final_and_delta(rec):
    """Per link: the last /link/stats counters and their increase over the session."""
    _, _, topics, _, r = rec
    for link in ("arm", "transducer"):
        msgs = [m for _, m in topics["/link/stats"] if m["link"] == link]
        for c in ("crc_errors", "seq_gaps", "reconnects", "frames_in"):
            assert r["links"][link]["final"][c] == msgs[-1][c]
            assert r["links"][link]["delta"][c] == msgs[-1][c] - msgs[0][c]
    assert r["links"]["arm"]["final"]["reconnects"] == 1
    assert r["links"]["transducer"]["delta"]["seq_gaps"] == 5


def test_time_in_mode_state_and_limits(rec):
    """Movement type and limiting constraint are weighted by the interval to the next status; a daemon
    state lasts from its transition to the next (the last one to the end of the session)."""
    _, truth, topics, (t0, t1), r = rec
    st = topics["/synergy/status"]
    mode, lim = {}, {}
    for (ta, a), (tb, _) in zip(st, st[1:]):
        mode[a["mode"]] = mode.get(a["mode"], 0) + (tb - ta) / 1e9
        if a["limit"] != "none":
            lim[a["limit"]] = lim.get(a["limit"], 0) + (tb - ta) / 1e9
    assert r["time_in_mode_s"] == pytest.approx(mode)
    assert r["time_limited_s"] == pytest.approx(lim)
    # Ground truth: segment lengths (ticks * dt, jitter averages out).
    assert r["time_in_mode_s"]["TRANSLATORY"] == pytest.approx((SPEC.seg[1] + SPEC.seg[3]) * DT, abs=0.002)
    assert r["time_limited_s"]["joint_velocity"] == pytest.approx(0.1, abs=0.002)
    bs = topics["/bridge/state"]
    state = {}
    for i, (t, m) in enumerate(bs):
        end = bs[i + 1][0] if i + 1 < len(bs) else t1
        state[m["state"]] = state.get(m["state"], 0) + (end - t) / 1e9
    assert r["time_in_state_s"] == pytest.approx(state)
    assert r["time_in_state_s"]["FAULT"] == pytest.approx(SPEC.fault_ticks / 2 * DT, abs=0.002)


def test_faults_and_refusals_with_reasons(rec):
    """Every FAULT transition is listed with its time from the session start and its reason."""
    _, _, topics, (t0, _), r = rec
    faults = [(t, m) for t, m in topics["/bridge/state"] if m["state"] == "FAULT"]
    assert [f["reason"] for f in r["faults"]] == [m["reason"] for _, m in faults] == ["joint_position: E at limit"]
    assert r["faults"][0]["t_s"] == pytest.approx((faults[0][0] - t0) / 1e9)
    assert r["faults"][0]["previous"] == "ACTIVE"
    assert [x["reason"] for x in r["arm_refused"]] == ["selector not at STOP"]


def _wrist_series(topics):
    js = topics["/arm/joint_state"]
    pts = [fk_chain(m["position"]) for _, m in js]
    p = np.array([w for w, _ in pts])
    h = np.array([h for _, h in pts])
    t = np.array([message_time_ns(JOINT_STATE, m, "t_device") for _, m in js]) / 1e9
    v = np.zeros_like(p)
    for k in range(len(p)):
        i, j = max(k - 1, 0), min(k + 1, len(p) - 1)
        v[k] = (p[j] - p[i]) / (t[j] - t[i])
    status_t = [t for t, _ in topics["/synergy/status"]]
    modes = []
    for tl, _ in js:  # the status of a tick is the first one at or after the state's log time
        i = min(bisect.bisect_left(status_t, tl), len(status_t) - 1)
        modes.append(topics["/synergy/status"][i][1]["mode"])
    return p, h, v, np.array(modes), [tl for tl, _ in js]


def _ang(a, b):
    return math.degrees(math.acos(max(-1.0, min(1.0, float(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b))))))


def test_wrist_path_speed_colinearity_and_drift(rec):
    """From FK of the measured positions: path length, speed (central differences over device time),
    tangential colinearity error where speed > 0.01 m/s, translatory drift per segment."""
    _, truth, topics, (t0, _), r = rec
    p, h, v, modes, tl = _wrist_series(topics)
    w = r["wrist"]
    length = sum(float(np.linalg.norm(p[k + 1] - p[k])) for k in range(len(p) - 1))
    assert w["path_length_m"] == pytest.approx(length, rel=1e-9)
    speed = np.linalg.norm(v, axis=1)
    assert w["speed_mps"]["mean"] == pytest.approx(speed.mean(), rel=1e-9)
    assert w["speed_mps"]["max"] == pytest.approx(speed.max(), rel=1e-9)
    # ground truth: the wrist moved at SPEC.speed along a path of known length
    true_len = np.linalg.norm(np.diff(truth.wrist, axis=0), axis=1).sum()
    assert w["path_length_m"] == pytest.approx(true_len, rel=1e-6)
    assert w["speed_mps"]["max"] == pytest.approx(SPEC.speed, rel=1e-3)

    errs = [_ang(h[k], v[k]) for k in range(len(p)) if modes[k] == "TANGENTIAL" and speed[k] > 0.01]
    c = w["tangential_colinearity_deg"]
    assert c["samples"] == len(errs)
    assert c["median"] == pytest.approx(np.median(errs), abs=1e-9)
    assert c["p95"] == pytest.approx(np.percentile(errs, 95), abs=1e-9)
    # ground truth: gamma_w offsets of 1 deg (longer segment) and 3 deg
    assert c["median"] == pytest.approx(1.0, abs=0.1)
    assert c["p95"] == pytest.approx(3.0, abs=0.1)

    segs = []
    k = 0
    while k < len(modes):
        if modes[k] == "TRANSLATORY":
            j = k
            while j < len(modes) and modes[j] == "TRANSLATORY":
                j += 1
            segs.append((k, max(_ang(h[i], h[k]) for i in range(k, j))))
            k = j
        else:
            k += 1
    d = w["translatory_drift_deg"]
    assert [s["max_deg"] for s in d["segments"]] == pytest.approx([m for _, m in segs], abs=1e-6)
    assert [s["start_s"] for s in d["segments"]] == pytest.approx([(tl[k] - t0) / 1e9 for k, _ in segs])
    # ground truth: drift rate * segment duration
    expect = [math.degrees(SPEC.drift_rate[0]) * (SPEC.seg[1] - 1) * DT,
              math.degrees(SPEC.drift_rate[1]) * (SPEC.seg[3] - 1) * DT]
    assert [s["max_deg"] for s in d["segments"]] == pytest.approx(expect, abs=0.02)
    assert d["max"] == pytest.approx(max(expect), abs=0.02)


def test_tracking_error_per_joint(rec):
    """Each non-zero set-point is compared with the measured velocity of state state_seq + 1; RMS per slot."""
    _, _, topics, _, r = rec
    by_seq = {m["seq"]: m for _, m in topics["/arm/joint_state"]}
    errs = []
    for _, sp in topics["/arm/setpoint"]:
        nxt = by_seq.get(sp["state_seq"] + 1)
        if sp["zero"] or nxt is None:
            continue
        errs.append(np.array(sp["velocity"]) - np.array(nxt["velocity"] + [nxt["s4_velocity"]]))
    rms = np.sqrt(np.mean(np.square(errs), axis=0))
    t = r["tracking"]
    assert t["pairs"] == len(errs)
    assert [t["rms_radps"][s] for s in ("S1", "S2", "S3", "E", "W", "S4")] == pytest.approx(rms.tolist(), rel=1e-9)
    # ground truth: the per-slot bias dominates the 1e-4 rad/s noise
    assert [t["rms_radps"][s] for s in ("S1", "S2", "E")] == pytest.approx([0.001, 0.002, 0.003], rel=0.05)


def _run(*args, timeout=120):
    return subprocess.run([ARMBRIDGE, "analyze", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


def test_cli_text_json_and_report(rec, tmp_path):
    """Text by default; --json prints one object per file (JSON Lines, --jobs 2 runs them in parallel);
    --report writes Markdown that embeds PNG plots which exist."""
    path = rec[0]
    out = _run(path)
    assert out.returncode == 0, out.stderr
    assert "tangential colinearity error" in out.stdout and "late ticks" in out.stdout
    out = _run(path, path, "--json", "--jobs", "2", "--report", tmp_path / "r.md")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert len(lines) == 2
    objs = [json.loads(x) for x in lines]
    assert objs[0]["ticks"] == rec[4]["ticks"] and objs[1]["wrist"] == rec[4]["wrist"]
    md = (tmp_path / "r.md").read_text()
    pngs = [tmp_path / line[line.index("(") + 1: -1] for line in md.splitlines() if line.startswith("![")]
    assert len(pngs) >= 4 * 2 and all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)


def test_cli_truncated_file_partial_analysis_exit_1(rec, tmp_path):
    """A truncated recording: stderr names the file and the damage, stdout has the analysis of the
    readable part, exit status 1."""
    cut = tmp_path / "cut.mcap"
    data = rec[0].read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    out = _run(cut, "--json")
    assert out.returncode == 1
    assert str(cut) in out.stderr and "truncated" in out.stderr
    r = json.loads(out.stdout)
    assert 0 < r["ticks"] < rec[4]["ticks"] and r["read_errors"]


@pytest.mark.parametrize("case", ["missing", "not_mcap", "report_dir_missing", "report_dir_readonly", "jobs"])
def test_cli_bad_arguments_exit_2(rec, tmp_path, case):
    """Bad arguments give a clear message on stderr and exit 2, without analysing anything."""
    path = rec[0]
    if case == "missing":
        out, needle = _run(tmp_path / "nope.mcap"), "no such file"
    elif case == "not_mcap":
        txt = tmp_path / "x.mcap"
        txt.write_text("not a recording")
        out, needle = _run(path, txt), "not an MCAP file"
    elif case == "report_dir_missing":
        out, needle = _run(path, "--report", tmp_path / "no" / "r.md"), "does not exist"
    elif case == "report_dir_readonly":
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        import os
        if os.access(ro, os.W_OK):  # root ignores permissions: make the directory a file instead
            ro.chmod(0o700)
            ro.rmdir()
            ro.write_text("")
            out, needle = _run(path, "--report", ro / "r.md"), "does not exist"
        else:
            out, needle = _run(path, "--report", ro / "r.md"), "not writable"
    else:
        out, needle = _run(path, "--jobs", "0"), "--jobs"
    assert out.returncode == 2
    assert needle in out.stderr and out.stdout == ""


def test_hostile_values_do_not_crash(tmp_path):
    """Wrong-length arrays, strings where numbers belong, nulls and repeated timestamps give notes or
    NaN-free partial figures, never an exception; the CLI still exits 0 (the file itself is intact)."""
    from mcap.writer import Writer
    path = tmp_path / "hostile.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        w.add_metadata("geometry", {"a": "0.04", "l": "0.28", "limits": "{}"})
        sid = w.register_schema("x", "jsonschema", b"{}")
        ch = {t: w.register_channel(t, "json", sid) for t in
              ("/arm/joint_state", "/arm/setpoint", "/synergy/status", "/bridge/timing", "/bridge/state",
               "/link/stats")}
        rows = [
            ("/arm/joint_state", {"seq": 0, "t_device_ns": 5, "position": [0.1, 0.2, 0.3, 1.5, 0.1],
                                  "velocity": [0, 0, 0, 0, 0], "s4_velocity": 0}),
            ("/arm/joint_state", {"seq": 1, "t_device_ns": 5, "position": [0.1, 0.2], "velocity": "fast"}),
            ("/arm/joint_state", {"seq": "two", "t_device_ns": 5, "position": [0.2, 0.2, 0.3, 1.5, None],
                                  "velocity": [1, 2, 3, 4, 5]}),
            ("/arm/joint_state", {"seq": 3, "t_device_ns": 5, "position": [0.3, 0.2, 0.3, 1.5, 0.2],
                                  "velocity": [1, 2, 3, 4, 5], "s4_velocity": None}),
            ("/arm/setpoint", {"seq": 0, "state_seq": 0, "velocity": [1, 2], "zero": "no"}),
            ("/arm/setpoint", {"seq": 1, "state_seq": None, "velocity": [1, 2, 3, 4, 5, 6], "zero": False}),
            ("/synergy/status", {"mode": None, "limit": 7}),
            ("/synergy/status", {"mode": "TANGENTIAL", "limit": "none"}),
            ("/bridge/timing", {"latency_ns": "slow", "late": None}),
            ("/bridge/timing", {"latency_ns": 2_000_000, "late": True}),
            ("/bridge/state", {"state": 3, "reason": None}),
            ("/link/stats", {"link": None, "crc_errors": "x"}),
        ]
        for i, (topic, m) in enumerate(rows):
            w.add_message(ch[topic], log_time=1000 + i, publish_time=1000 + i, data=json.dumps(m).encode())
        w.finish()
    r = analyze(load_session(path))
    assert r["ticks"] == 2 and r["late_ticks"]["count"] == 1
    assert r["latency_us"]["max"] == 2000.0
    assert r["wrist"].get("note") or r["wrist"]["speed_mps"]["max"] is None or math.isfinite(r["wrist"]["speed_mps"]["max"])
    json.dumps(r)  # JSON-clean (no NaN objects)
    out = _run(path)
    assert out.returncode == 0, out.stderr
