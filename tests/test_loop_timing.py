"""armbridge.offline.loop_timing: the loop from the controller's side (lag, round trip, misses, watchdog) against
sequences with known answers and an independent event model, the floor against hand-computed numbers,
the frame decoder against pymavlink, and `armbridge analyze` on a real short recording (simulator and
daemon as processes) against a plain loop over the frames read with the reference mcap reader."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from armbridge.offline.loop_timing import decode_frames, frame_sizes, loop_floor, wire_lag, wire_lag_from_frames
from armbridge.drivers import armlink as al

T_US = 2000  # 500 Hz


def test_a_perfect_loop_is_lag_1_everywhere():
    n = 50
    s = np.arange(n)
    # set-point seq k+1 answers state k; state k shows set-point k applied (the answer to state k-1)
    sp_seq, sp_state = np.arange(1, n + 1), np.arange(n)
    w = wire_lag(s, s * T_US, s, sp_seq, sp_state)
    assert w["judged"] == n - 1  # state 0: no set-point applied yet
    assert w["lag_periods"]["share_1"] == 1.0 and w["lag_periods"]["max"] == 1
    assert w["round_trip_us"]["max"] == T_US and w["round_trip_us"]["samples"] == n - 1
    assert w["misses"] == {"skipped": 0, "lost": 0, "first_skipped": []}
    assert w["period_us"] == T_US


def test_known_lags_skips_and_losses():
    # states 0..9 received except 6 (lost on the wire); the host answers 0, 1, 2, 4, 5, 7, 8 with set-point
    # seqs 101..107 (it skipped 3; it never saw 6)
    s = np.array([0, 1, 2, 3, 4, 5, 7, 8, 9])
    sp_seq, sp_state = np.arange(101, 108), np.array([0, 1, 2, 4, 5, 7, 8])
    # the set-point in force when each state was sampled (0: none yet)
    #                   state: 0    1    2    3    4    5    7    8    9
    applied = np.array([0, 101, 102, 103, 103, 104, 105, 106, 107])
    w = wire_lag(s, s * T_US, applied, sp_seq, sp_state)
    # lags 1 1 1 2 1 2 1 1: state 4 still runs on the answer to 2, state 7 on the answer to 5
    assert w["judged"] == 8
    assert w["lag_periods"]["counts"] == {"1": 6, "2": 2}
    assert w["lag_periods"]["max"] == 2 and w["lag_periods"]["share_le2"] == 1.0
    assert w["lag_periods"]["share_1"] == pytest.approx(6 / 8)
    assert w["lag_periods"]["p50"] == 1 and w["lag_periods"]["p99"] == 2
    assert w["lag_ms"]["max"] == pytest.approx(2 * T_US / 1e3) and w["lag_ms"]["source"] == "periods x period"
    assert w["misses"] == {"skipped": 1, "lost": 1, "first_skipped": [3]}
    # with the answered state's device time (ARM_SETPOINT.state_time_usec) the lag in ms is on the device's
    # clock: a controller that skipped two periods before state 9 (its clock went on) shows it
    t = s * T_US
    t[-1] += 2 * T_US
    v = wire_lag(s, t, applied, sp_seq, sp_state, sp_state_t_dev_us=sp_state * T_US)
    assert v["lag_periods"] == w["lag_periods"] and v["period_us"] == T_US
    assert v["lag_ms"]["max"] == pytest.approx(3 * T_US / 1e3) and v["lag_ms"]["source"] == "device time"
    # each answered state's answer shows in the next state, except 5's: state 6 was lost, 7 shows it
    assert w["round_trip_us"]["samples"] == 7
    assert w["round_trip_us"]["max"] == 2 * T_US and w["round_trip_us"]["p50"] == T_US


def _event_model(n, delay_us, up_us, down_us, period_us=T_US):
    """Device samples state k at k·T and sends it; the host gets it down_us later and answers after
    delay_us[k] (NaN: skipped); the set-point arrives up_us later and applies at once. A set-point
    arriving exactly at a sample time counts for that sample. Returns the frames' columns and, from
    plain loops, the expected lag of each state and the expected round-trip upper bound."""
    arrivals = []
    seq = 0
    for k in range(n):
        if not math.isnan(delay_us[k]):
            seq += 1
            arrivals.append((k * period_us + down_us + delay_us[k] + up_us, seq, k))
    arrivals.sort()
    sp_seq = [a[1] for a in arrivals]
    sp_state = [a[2] for a in arrivals]
    by_seq = sorted(zip(sp_seq, sp_state))
    applied = []
    for k in range(n):
        t = k * period_us
        done = [a for a in arrivals if a[0] <= t]
        applied.append(max(done, key=lambda a: a[0])[1] if done else 0)
    ans_of = dict(by_seq)
    lag = {}
    last_answered = max(sp_state)
    for k in range(n):
        if applied[k] in ans_of and k <= last_answered + 1:
            lag[k] = k - ans_of[applied[k]]
    rtt = []
    for j in sp_state:
        if j >= n:
            continue
        for m in range(j + 1, n):
            if applied[m] in ans_of and ans_of[applied[m]] >= j:
                rtt.append((m - j) * period_us)
                break
    return (np.arange(n), np.arange(n) * period_us, np.array(applied), np.array([a[0] for a in by_seq]),
            np.array([a[1] for a in by_seq]), lag, rtt)


def test_against_an_event_model_with_random_delays_and_skips():
    rng = np.random.default_rng(7)
    n = 3000
    delay = rng.gamma(2.0, 250.0, n)                      # µs, mostly well under a period
    delay[rng.choice(n, 40, replace=False)] += rng.uniform(2000, 30000, 40)  # stalls of 1-15 periods
    delay[rng.choice(n, 25, replace=False)] = np.nan      # skipped by the host
    s, t, applied, sp_seq, sp_state, lag, rtt = _event_model(n, delay, up_us=673.0, down_us=977.0)
    w = wire_lag(s, t, applied, sp_seq, sp_state)
    lags = np.array(list(lag.values()))
    assert w["judged"] == len(lags)
    assert w["lag_periods"]["max"] == lags.max()
    assert w["lag_periods"]["share_1"] == pytest.approx(np.mean(lags == 1))
    assert w["lag_periods"]["share_le2"] == pytest.approx(np.mean(lags <= 2))
    assert w["lag_periods"]["p99"] == np.sort(lags)[math.ceil(0.99 * len(lags)) - 1]
    assert w["lag_periods"]["p999"] == np.sort(lags)[math.ceil(0.999 * len(lags)) - 1]
    assert w["misses"]["skipped"] == int(np.isnan(delay[: max(sp_state) + 1]).sum() -
                                         np.isnan(delay[: min(sp_state)]).sum())
    assert w["misses"]["lost"] == 0
    assert w["round_trip_us"]["samples"] == len(rtt)
    assert w["round_trip_us"]["max"] == max(rtt)
    assert w["round_trip_us"]["p50"] == np.median(rtt)
    assert 1 < w["lag_periods"]["max"] and w["lag_periods"]["share_1"] < 1.0  # the stalls show


def test_states_before_the_first_and_after_the_last_answer_are_not_judged():
    n = 40
    s = np.arange(n)
    # the host answers states 10..19 only, one period late each time; states 0..10 show nothing applied
    sp_seq, sp_state = np.arange(1, 11), np.arange(10, 20)
    applied = np.zeros(n, np.int64)
    for k in range(n):
        applied[k] = min(max(k - 10, 0), 10)  # state k shows the answer to state k - 1 (seq k - 10)
    w = wire_lag(s, s * T_US, applied, sp_seq, sp_state)
    assert w["judged"] == 10  # states 11..20: 21..39 would only show that the host had stopped
    assert w["lag_periods"]["max"] == 1
    assert w["misses"]["skipped"] == 0


def test_watchdog_trips_count_the_controller_counter_and_the_flags():
    s = np.arange(10)
    flags = np.array([0, 0, 1, 1, 0, 0, 1, 0, 0, 0], bool)
    trips = np.array([0, 0, 1, 1, 2, 0, 1])  # a reboot resets the counter: its new value counts
    w = wire_lag(s, s * T_US, s, np.arange(1, 11), s, state_watchdog=flags, status_watchdog_trips=trips)
    assert w["watchdog_trips"] == 3
    assert w["watchdog_states"] == 3 and w["watchdog_events"] == 2


def test_empty_and_hostile_input():
    w = wire_lag([], [], [], [], [])
    assert w["judged"] == 0 and w["lag_periods"] is None
    r, idx = decode_frames([b"", b"\xfd", b"\xfd" + bytes(20), b"garbage"], al.MAVLINK_MSG_ID_ARM_JOINT_STATE)
    assert len(r) == 0 and len(idx) == 0


def test_decode_frames_matches_pymavlink_with_truncation_and_signing():
    frames = []
    mav = al.MAVLink(None, 1, 1)
    signed = al.MAVLink(None, 1, 1)
    signed.signing.secret_key = bytes(range(32))
    signed.signing.sign_outgoing = True
    msgs = []
    for k in range(20):
        m = al.MAVLink_arm_joint_state_message(
            10_000 + k * 2000, 77 * k, [k, -k, 3, 2**31 - 1, -2**31, 0], [0.5 * k, 0, -1.25, 0, 0, 0],
            k, 2**32 - 1 - k, [0] * 6 if k % 3 else [64, 0, 0, 0, 0, 3])
        msgs.append(m)
        for mv in ((signed,) if k % 4 == 0 else (mav,)):
            frames.append(bytes(m.pack(mv)))
            mv.seq = (mv.seq + 1) % 256
        frames.append(bytes(al.MAVLink_heartbeat_message(1, 2, 3, 4, 5, 3).pack(mav)))
    assert min(len(f) for f in frames[::2]) < 90  # some payloads were truncated on the wire
    r, idx = decode_frames(frames, al.MAVLINK_MSG_ID_ARM_JOINT_STATE)
    assert idx.tolist() == list(range(0, 40, 2))
    for rec, m in zip(r, msgs):
        assert (rec["time_usec"], rec["setpoint_time_usec"], rec["seq"], rec["setpoint_seq"]) == \
            (m.time_usec, m.setpoint_time_usec, m.seq, m.setpoint_seq)
        assert rec["position"].tolist() == list(m.position)
        assert rec["velocity"].tolist() == pytest.approx(list(m.velocity))
        assert rec["flags"].tolist() == list(m.flags)
    other, _ = decode_frames(frames, al.MAVLINK_MSG_ID_ARM_JOINT_STATE, src=(1, 158))
    assert len(other) == 0


def test_floor_by_hand():
    sz = frame_sizes()
    assert sz == {"state": 90, "transducer": 35, "setpoint": 62}  # 10 + payload + 2
    assert frame_sizes(signed=True)["state"] == 103
    f = loop_floor(500, 921600, 90, 35, 62, host_s=200e-6)
    assert f.state_us == pytest.approx(90 * 10 / 921600 * 1e6)      # 976.6 µs
    assert f.setpoint_us == pytest.approx(62 * 10 / 921600 * 1e6)   # 672.7 µs
    assert f.round_trip_us == pytest.approx(976.5625 + 200 + 672.743, abs=0.01)
    assert f.lag_periods == 1 and f.lag_ms == 2.0
    assert loop_floor(500, 921600, 90, 35, 62, host_s=400e-6).lag_periods == 2
    # the transducer sent ahead of the state delays it
    g = loop_floor(500, 921600, 90, 35, 62, host_s=200e-6, transducer_ahead=True)
    assert g.state_us == pytest.approx(125 * 10 / 921600 * 1e6) and g.lag_periods == 2
    # 1 kHz over 921600: 125 bytes down per 1 ms period need 1.36 ms of line: it cannot keep up
    h = loop_floor(1000, 921600, 90, 35, 62, host_s=0.0)
    assert h.down_line_share > 1 and h.lag_periods is None
    assert loop_floor(1000, 2_000_000, 90, 35, 62, host_s=100e-6).lag_periods == 1
    with pytest.raises(ValueError):
        loop_floor(0, 921600, 90, 35, 62, 0.0)


# ---- a real recording ---------------------------------------------------------------------------

def _independent(path: Path) -> dict:
    """Lag and misses from the frames with pymavlink and plain Python (no bridge code)."""
    rx, tx = [], []
    with open(path, "rb") as fh:
        for _s, ch, m in make_reader(fh).iter_messages(topics=["/mavlink/rx/arm", "/mavlink/tx/arm"]):
            (rx if ch.topic.endswith("rx/arm") else tx).append(m.data)
    mav = al.MAVLink(None, 1, 0)
    mav.robust_parsing = True
    states, answer, trips = [], {}, []
    for f in rx:
        m = mav.parse_char(f)
        if m is not None and m.get_type() == "ARM_JOINT_STATE":
            states.append((m.seq, m.setpoint_seq))
        elif m is not None and m.get_type() == "ARM_CONTROLLER_STATUS":
            trips.append(m.watchdog_trips)
    newest = -1
    for f in tx:
        m = mav.parse_char(f)
        if m is not None and m.get_type() == "ARM_SETPOINT":
            if m.state_seq < newest:   # answers no state (the zeros at shutdown carry state_seq 0)
                continue
            newest = m.state_seq
            answer[m.seq] = m.state_seq
    last = max(answer.values())
    lags = [k - answer[a] for k, a in states if a in answer and k - answer[a] >= 1 and k <= last + 1]
    answered = set(answer.values())
    first = min(answered)
    received = {k for k, _ in states if first <= k <= last}
    return {"lags": lags, "skipped": len(received - answered), "lost": (last - first + 1) - len(received),
            "trips": trips[-1] - trips[0] if trips else None, "rx": rx, "tx": tx}


def test_analyze_a_real_recording_against_the_frames(tmp_path, capsys):
    from armbridge.offline.analysis import cli as analyze_cli
    from armbridge.demo import SimulatorProcess
    cfg = tmp_path / "c.toml"
    cfg.write_text("[daemon]\nstale_state_s = 0.5\nstale_transducer_s = 0.5\n[synergy.mapping]\nmax_age_s = 0.5\n")
    out = tmp_path / "rec"
    with SimulatorProcess(scenario="tremor", rate_hz=500, baud=921600, seed=2) as sim:
        subprocess.run([sys.executable, "-m", "armbridge.cli", "run", "--link", sim.device, "--config", str(cfg),
                        "--out", str(out), "--duration", "2.5", "--log-level", "warning"],
                       check=True, capture_output=True, timeout=120)
    (path,) = sorted(out.glob("*.mcap"))
    truth = _independent(path)
    assert len(truth["lags"]) > 100  # a loaded machine skips many; this checks the arithmetic
    capsys.readouterr()
    assert analyze_cli(["--json", "--jobs", "1", str(path)]) == 0
    r = json.loads(capsys.readouterr().out)
    w = r["wire"]
    lags = np.array(truth["lags"])
    assert w["judged"] == len(lags)
    assert w["lag_periods"]["max"] == lags.max()
    assert w["lag_periods"]["share_1"] == pytest.approx(np.mean(lags == 1))
    assert w["misses"]["skipped"] == truth["skipped"] and w["misses"]["lost"] == truth["lost"]
    assert w["watchdog_trips"] == truth["trips"]
    assert w["period_us"] == 2000
    f = w["floor"]
    assert f["baud"] == 921600 and f["host_us"] == pytest.approx(r["latency_us"]["p50"])
    assert f["state_us"] == pytest.approx(976.5625) and f["setpoint_us"] == pytest.approx(672.743, abs=1e-3)
    assert f["lag_periods"] == max(1, math.ceil(f["round_trip_us"] / 2000))
    assert {k: v for k, v in w.items() if k not in ("floor", "arrival")} == \
        json.loads(json.dumps(wire_lag_from_frames(truth["rx"], truth["tx"])))
    assert w["arrival"]["source"].startswith("/link/stats") and w["arrival"]["reads"] > 0
    assert analyze_cli(["--jobs", "1", str(path)]) == 0
    text = capsys.readouterr().out
    assert "loop from the wire" in text and "floor at 500 Hz, 921600 baud" in text
    assert "daemon receive->send (host side only" in text


def test_analyze_arrival_from_read_ids():
    from armbridge.offline.analysis import _arrival
    from armbridge.offline.recording import RawChannel
    frame = bytes(90)
    # 300 reads 16 ms apart of 8 frames each (an FTDI adapter at its default), then the verdict flips
    # for reads 2 ms apart of 2 frames each
    for per_read, gap_ns, bursty in ((8, 16_000_000, True), (2, 2_000_000, False)):
        ids = np.repeat(np.arange(300), per_read)
        rc = RawChannel("/mavlink/rx/arm", "arm", "rx", ids * gap_ns, [frame] * len(ids), sequence=ids,
                        read_ids=True)
        a = _arrival(rc)
        assert a["reads"] == 299 and a["frames_per_read_p50"] == per_read
        assert a["gap_p50_us"] == gap_ns / 1e3 and a["bytes_per_read_p50"] == 90 * per_read
        assert a["bursty"] is bursty
        assert ("latency timer at its 16 ms default" in a["message"]) is bursty


def test_analyze_prefers_the_links_recorded_verdict():
    from armbridge.offline.analysis import _recorded_arrival
    from armbridge.offline.recording import Session
    n = 3
    st = {"log_time_ns": np.arange(n) * 10**9, "link": np.array(["arm", "transducer", "arm"]),
          "arrival.reads": np.array([0, 512, 512]), "arrival.cause": np.array(["", "adapter", "host"]),
          "arrival.bursty": np.array([False, True, False]), "arrival.message": np.array(["", "x", "late host"]),
          "arrival.gap_p50_us": np.array([np.nan, 16000.0, 6000.0])}
    a = _recorded_arrival(Session(paths=[], topics={"/link/stats": st}))
    assert a["cause"] == "host" and a["message"] == "late host" and a["bursty"] is False and a["reads"] == 512
    assert a["source"].startswith("/link/stats")
    assert _recorded_arrival(Session(paths=[], topics={})) is None


def test_the_zero_set_points_at_shutdown_answer_no_state():
    """The daemon's last set-points (at shutdown) carry state_seq 0: they answer no state. The states
    sampled while one is in force are not judged: taken for answers to state 0, the first of them
    showed a lag as long as the whole run (seen as `lag max` ~ the state count in bench runs)."""
    n, last = 400, 390
    s = np.arange(1, n + 1)
    # set-point k (1..last) answers state k; then three shutdown zeros (seqs last+1..last+3), state_seq 0,
    # applied before state last+1 was sampled
    sp_seq = np.arange(1, last + 4)
    sp_state = np.r_[np.arange(1, last + 1), [0, 0, 0]]
    applied = np.where(s <= last, s - 1, last + 3)   # state k runs on the answer to k-1, then the last zero
    w = wire_lag(s, s * T_US, applied, sp_seq, sp_state)
    assert w["lag_periods"]["max"] == 1 and w["lag_periods"]["share_1"] == 1.0, w["lag_periods"]
    assert w["not_answers"] == 3 and w["misses"]["lost"] == 0 and w["misses"]["skipped"] == 0
