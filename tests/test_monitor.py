"""armbridge.daemon.monitor, pure: freshness by content, joint-state plausibility, the drive guard, the arming sample."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from armbridge.daemon.monitor import (FRESH, REPEAT, RESTART, SEQ_BACK, TIME_BACK, TIME_FROZEN, TIME_JUMP, DriveGuard,
                            JointPlausibility, PlausibilityLimits, SetpointEcho, StreamFreshness,
                            instant_neutral)
from armbridge.synergy import ChannelCalibration
from armbridge.drivers import armlink

MS = 1_000_000
P = 2 * MS  # a 500 Hz stream


def _stream(n, seq0=1, dev0=10 * MS, host0=1_000 * MS, period=P, latency=0):
    return [(seq0 + i, dev0 + i * period, host0 + i * period + latency) for i in range(n)]


def test_a_steady_stream_is_fresh_and_young():
    f = StreamFreshness("s")
    for s, d, h in _stream(100):
        assert f.judge(s, d, h) == FRESH
    assert f.age_s(h) == pytest.approx(0.0, abs=1e-6)
    assert f.age_s(h + 30 * MS) == pytest.approx(0.030, abs=1e-6)


@pytest.mark.parametrize("seq, dev, want", [
    (100, 200 * MS + P, REPEAT),        # the same seq again (byte-for-byte re-send)
    (90, 200 * MS + P, SEQ_BACK),       # replayed / reordered
    (101, 200 * MS, TIME_FROZEN),       # seq advances, device time does not
    (101, 199 * MS, TIME_BACK),
    (101, 200 * MS + 10_000 * MS, TIME_JUMP),  # ten seconds ahead of the host clock
])
def test_anomalies_are_not_fresh_and_are_counted(seq, dev, want):
    f = StreamFreshness("s")
    assert f.judge(100, 200 * MS, 5_000 * MS) == FRESH
    assert f.judge(seq, dev, 5_000 * MS + P) == want
    assert f.counts[want] == 1 and f.rejected == 1
    # the anomaly did not refresh the stream: its age keeps growing from the last fresh sample
    assert f.age_s(5_000 * MS + 100 * MS) == pytest.approx(0.100, abs=1e-6)


def test_repeated_frames_leave_the_stream_stale():
    """A relay re-sending the last frame on time: arrival says fresh, content says 0.2 s old."""
    f = StreamFreshness("s")
    for s, d, h in _stream(10):
        f.judge(s, d, h)
    for k in range(1, 101):
        assert f.judge(s, d, h + k * P) == REPEAT
    assert f.age_s(h + 100 * P) == pytest.approx(0.2, abs=1e-6)


def test_a_relay_that_starts_holding_frames_back_makes_them_old():
    """Frames delayed by 150 ms from some point on, in order, seq and device time fine: the content says
    the data are 150 ms older than they were; arrival alone would call them fresh."""
    f = StreamFreshness("s", max_jump_s=0.05)
    frames = _stream(50)
    for s, d, h in frames:
        f.judge(s, d, h)
    s, d, h = frames[-1]
    for k in range(1, 20):
        assert f.judge(s + k, d + k * P, h + k * P + 150 * MS) == FRESH
    now = h + 19 * P + 150 * MS
    assert f.age_s(now) == pytest.approx(0.150, abs=1e-3)


def test_a_late_sample_then_a_device_gap_is_not_a_jump():
    """A host or relay stall delays one state by 80 ms; the device then pauses 100 ms (its own stall,
    periods skipped) and the next state arrives promptly. Its device time advanced 80 ms more than the
    host clock since the late one, but it was not taken after it arrived: fresh, and so is the stream
    after it (judged against the late sample alone, every later one was a "jump" until the stream
    "restarted", which faults an ACTIVE rig)."""
    f = StreamFreshness("s", max_jump_s=0.05, restart_frames=5)
    frames = _stream(50)
    for s, d, h in frames:
        assert f.judge(s, d, h) == FRESH
    s, d, h = frames[-1]
    assert f.judge(s + 1, d + P, h + P + 80 * MS) == FRESH           # late by 80 ms
    after = _stream(20, seq0=s + 2, dev0=d + P + 100 * MS, host0=h + P + 100 * MS)
    assert [f.judge(*x) for x in after] == [FRESH] * 20
    assert f.counts[RESTART] == 0 and f.rejected == 0
    assert f.age_s(after[-1][2]) == pytest.approx(0.0, abs=1e-4)


def test_a_device_clock_ahead_of_its_arrival_is_a_jump_even_after_a_late_sample():
    """The lenient reference (the smallest latency seen) still catches a forged time: 60 ms ahead of
    where the stream's own history puts it."""
    f = StreamFreshness("s", max_jump_s=0.05)
    for x in _stream(50):
        f.judge(*x)
    s, d, h = x
    assert f.judge(s + 1, d + P + 60 * MS, h + P) == TIME_JUMP
    assert f.judge(s + 1, d + P + 40 * MS, h + P) == FRESH


def test_a_slow_device_clock_is_not_taken_for_growing_delay():
    """A device crystal 100 ppm slow over ten minutes: within the drift allowance, no false age."""
    f = StreamFreshness("s", drift_ppm=200)
    host, dev, seq = 0, 0, 0
    for _ in range(300_000):  # 600 s at 500 Hz
        seq += 1
        host += P
        dev += int(P * (1 - 100e-6))
        assert f.judge(seq, dev, host) == FRESH
    assert f.age_s(host) < 0.005


def test_a_rebooted_device_restarts_the_stream_after_consistent_frames():
    f = StreamFreshness("s", restart_frames=5)
    for s, d, h in _stream(20, seq0=5000, dev0=900_000 * MS):
        f.judge(s, d, h)
    verdicts = [f.judge(s, d, h + 41 * MS) for s, d, _ in _stream(6, seq0=1, dev0=MS)]
    assert verdicts[:4] == [SEQ_BACK] * 4 and verdicts[4] == RESTART and verdicts[5] == FRESH


def test_interleaved_replays_never_restart_the_stream():
    """Old frames mixed into a live stream are not consistent among themselves: no re-baseline."""
    f = StreamFreshness("s", restart_frames=3)
    live = _stream(200, seq0=1000, dev0=500 * MS, host0=600 * MS)
    old = _stream(200, seq0=10, dev0=10 * MS, host0=600 * MS)
    out = []
    for (s, d, h), (so, do, _) in zip(live, old[::-1]):
        out.append(f.judge(s, d, h))
        out.append(f.judge(so, do, h))
    assert RESTART not in out
    assert out[0::2] == [FRESH] * 200


@given(st.integers(0, 2**32 - 1), st.integers(1, 2**31 - 1))
def test_seq_wraps_around_2_32(seq, step):
    f = StreamFreshness("s")
    f.judge(seq, 10 * MS, 10 * MS)
    assert f.peek((seq + step) % 2**32, 10 * MS + P, 10 * MS + P)
    assert not f.peek(seq, 10 * MS + P, 10 * MS + P)
    assert not f.peek((seq + step) % 2**32, 10 * MS, 10 * MS + P)
    assert f.judge((seq + step) % 2**32, 10 * MS + P, 10 * MS + P) == FRESH


def test_peek_rejects_a_forged_newer_frame_and_changes_nothing():
    """A frame "newer" by seq whose device time is years ahead would not be fresh: a queued forgery
    cannot make the daemon skip the real state before it."""
    f = StreamFreshness("s")
    f.judge(5, 10 * MS, 10 * MS)
    counts = dict(f.counts)
    assert not f.peek(6, 10 * MS + 10**18, 10 * MS + P)
    assert f.peek(6, 10 * MS + P, 10 * MS + P)
    assert f.counts == counts and f.last_seq == 5


def test_a_foreign_setpoint_echo_is_noticed_once_ours_were_applied():
    e = SetpointEcho()
    assert e.check(123456, 10) == ""            # the previous daemon's seq, before ours are applied
    assert e.check(9, 10) == "" and e.confirmed
    assert e.check(9, 5000) == ""               # an old one of ours (a disabled controller applies none)
    assert "never sent" in e.check(900_010, 5001)
    assert e.check(2**32 - 3, 5) == ""          # our own seq across the 2**32 wrap


# -- plausibility ---------------------------------------------------------------------------------

LIM = PlausibilityLimits(pos_lo=(-1.6, -1.2, -3.0, 0.1, -1.6), pos_hi=(1.6, 1.2, 3.0, 3.0, 1.6),
                         vel_max=(1.0, 1.0, 1.5, 1.5, 2.0, 1.0))
Q = (0.0, -0.3, 0.2, 1.5, 0.3, -0.75)


def _jp():
    return JointPlausibility(LIM, fault_bits={armlink.ARM_JOINT_FLAGS_ENCODER_FAULT: "encoder fault"})


def test_an_implausible_velocity_names_the_joint():
    jp = _jp()
    v = [0.0] * 6
    v[1] = 3e38
    reason = jp.check(Q, v, [0] * 6, 0, [0.0] * 6)
    assert reason.startswith("S2 measured velocity") and "implausible" in reason
    v[1] = 2.4  # 2 x 1.0 + 0.5: still plausible (overshoot, gravity)
    assert jp.check(Q, v, [0] * 6, 2 * MS, [0.0] * 6) == ""


def test_position_limits_flags_and_non_finite():
    jp = _jp()
    assert "non-finite" in jp.check((math.nan,) + Q[1:], [0.0] * 6, [0] * 6, 0, [0.0] * 6)
    q = list(Q)
    q[3] = 3.1
    assert jp.check(q, [0.0] * 6, [0] * 6, 0, [0.0] * 6).startswith("limit violation: E at 3.100")
    flags = [0] * 6
    flags[4] = armlink.ARM_JOINT_FLAGS_ENCODER_FAULT
    assert jp.check(Q, [0.0] * 6, flags, 0, [0.0] * 6) == "W encoder fault"


def _follow(jp, sign, n=200, cmd=0.5, lag_ticks=5):
    """A joint S2 commanded at cmd rad/s, following with a first-order lag, `sign` the device's direction."""
    q = list(Q)
    v = 0.0
    for i in range(n):
        c = [0.0, cmd, 0.0, 0.0, 0.0, 0.0]
        v += (sign * cmd - v) / lag_ticks
        q[1] += v * P / 1e9
        r = jp.check(q, [0.0, v, 0, 0, 0, 0], [0] * 6, (i + 1) * P, c)
        if r:
            return r, i
    return "", n


def test_a_joint_moving_against_its_command_faults_within_the_window():
    r, i = _follow(_jp(), sign=-1)
    assert r.startswith("S2 moves against its command: sign?")
    assert i * P / 1e9 <= 2 * LIM.direction_window_s + 0.01


def test_a_joint_following_its_command_with_a_lag_never_faults():
    assert _follow(_jp(), sign=+1, n=1000) == ("", 1000)  # 2 s at 0.5 rad/s: inside the limits


def test_a_command_reversal_is_not_motion_against_the_command():
    """The joint lags behind a reversing command: displacement against the command for a few ticks."""
    jp = _jp()
    q, v = list(Q), 0.0
    for i in range(1000):
        cmd = 0.8 if (i // 40) % 2 == 0 else -0.8   # reverses every 80 ms
        v += (cmd - v) / 8
        q[1] += v * P / 1e9
        assert jp.check(q, [0.0, v, 0, 0, 0, 0], [0] * 6, (i + 1) * P, [0.0, cmd, 0, 0, 0, 0]) == ""


def test_a_stuck_encoder_is_found():
    jp = _jp()
    reason = ""
    for i in range(200):
        reason = jp.check(Q, [0.0] * 6, [0] * 6, (i + 1) * P, [0.0, 0.0, 0.0, 0.3, 0.0, 0.0])
        if reason:
            break
    assert reason.startswith("E encoder stuck"), reason


# -- drive guard ----------------------------------------------------------------------------------

def test_startup_disables_and_repeats_until_confirmed():
    g = DriveGuard(confirm_s=0.5, repeat_s=0.1)
    assert g.update(False, 0) == ["disable"]
    sent = sum(g.update(False, k * 10 * MS).count("disable") for k in range(1, 60))
    assert sent == 5 and g.alarm.startswith("controller not confirmed disabled") and not g.confirmed_disabled
    g.on_report(False, "DISABLED", 600 * MS)
    assert g.update(False, 610 * MS) == [] and g.alarm == "" and g.confirmed_disabled


def test_a_report_older_than_the_disable_does_not_confirm_it():
    g = DriveGuard()
    g.on_report(False, "DISABLED", 5 * MS)
    g.update(False, 10 * MS)
    assert not g.confirmed_disabled
    g.on_report(False, "DISABLED", 11 * MS)
    g.update(False, 12 * MS)
    assert g.confirmed_disabled


def test_enabled_behind_the_hosts_back_is_disabled_again():
    g = DriveGuard()
    g.update(False, 0)
    g.on_report(False, "DISABLED", MS)
    g.update(False, 2 * MS)
    g.on_report(True, "ENABLED", 3 * MS)
    assert not g.confirmed_disabled
    assert "disable" in g.update(False, 200 * MS)


def test_arming_disables_then_enables_and_needs_a_fresh_enabled_report():
    g = DriveGuard()
    g.update(False, 0)
    g.on_report(True, "ENABLED", MS)     # a stale claim from before the arming
    assert g.update(True, 2 * MS) == ["disable", "enable"]
    assert not g.confirmed_enabled
    g.on_report(True, "ENABLED", 3 * MS)
    assert g.confirmed_enabled
    assert g.update(True, 4 * MS) == []


# -- the arming sample ----------------------------------------------------------------------------

def test_instant_neutral_judges_the_sample_itself():
    cals = [ChannelCalibration()] * 4
    assert instant_neutral([32768, 32768, 32868, 0], (0, 1, 2), cals, 0.08)
    assert not instant_neutral([32768 + 16384, 32768, 32768, 0], (0, 1, 2), cals, 0.08)
    assert not instant_neutral([32768, 10, 32768, 0], (0, 1, 2), cals, 0.08)   # rail: wire fault
    assert not instant_neutral([math.nan, 32768, 32768, 0], (0, 1, 2), cals, 0.08)


@settings(max_examples=200)
@given(st.lists(st.integers(0, 65535), min_size=4, max_size=4))
def test_instant_neutral_agrees_with_the_synergy_normalisation(raw):
    from armbridge.synergy.signals import normalise
    cals = [ChannelCalibration()] * 4
    u = [abs(float(normalise(raw[c], cals[c]))) for c in (0, 1, 2)]
    in_range = all(cals[c].valid_min <= raw[c] <= cals[c].valid_max for c in (0, 1, 2))
    assert instant_neutral(raw, (0, 1, 2), cals, 0.08) == (in_range and max(u) <= 0.08)


def test_a_backlog_read_at_start_up_is_fresh():
    """The daemon opens a link with 40 ms of frames already buffered: they come in one read, then the
    stream arrives on time. None of it is a jump (the first frames' latency is not the baseline)."""
    f = StreamFreshness("s", max_jump_s=0.05)
    backlog = [(1 + i, 10 * MS + i * P, 500 * MS) for i in range(40)]       # one read
    live = [(41 + i, 10 * MS + (40 + i) * P, 500 * MS + (i + 1) * P) for i in range(100)]
    assert [f.judge(*x) for x in backlog + live] == [FRESH] * 140


def test_an_enabled_joint_at_rest_under_a_command_is_a_stuck_encoder_but_one_at_its_limit_is_not():
    """The stuck check ignores joints at a limit (flags LIMIT_LOW/HIGH) and only those: the ENABLED flag
    every driven joint carries must not hide a frozen reading."""
    for flag, want in ((armlink.ARM_JOINT_FLAGS_ENABLED, True), (armlink.ARM_JOINT_FLAGS_LIMIT_HIGH, False)):
        jp = _jp()
        flags = [flag] * 6
        reasons = [jp.check(Q, [0.0] * 6, flags, (i + 1) * P, [0.0, 0.0, 0.0, 0.3, 0.0, 0.0]) for i in range(200)]
        assert any(r.startswith("E encoder stuck") for r in reasons) is want


def test_anomalies_that_keep_recurring_are_measured_and_a_clean_gap_ends_them():
    """A second sender interleaving its own frames keeps the stream fresh now and then; the recurring
    anomalies are what persistent_s measures (the daemon faults past the staleness bound)."""
    f = StreamFreshness("s", persist_s=0.1)
    live = _stream(200, seq0=1000, dev0=500 * MS, host0=600 * MS)
    other = _stream(200, seq0=990, dev0=480 * MS, host0=600 * MS)
    for (s, d, h), (so, do, _) in zip(live, other):
        f.judge(s, d, h)
        f.judge(so, do, h + 1)
    h_end = live[-1][2]
    assert f.persistent_s(h_end) == pytest.approx(0.398, abs=0.003)
    for s, d, h in _stream(100, seq0=1200, dev0=900 * MS, host0=h_end + P):
        f.judge(s, d, h)
    assert f.persistent_s(h_end + 101 * P) == 0.0
