"""armbridge.evaluate.runner without a simulator: a trial stalled by a loaded host (only wall-clock
staleness faults) is run again with its recording removed; any other fault is a result, kept."""

from __future__ import annotations

from armbridge.evaluate import runner
from armbridge.evaluate.runner import TrialJob


def _fake_runs(monkeypatch, tmp_path, fault_lists):
    calls = []

    def once(job, out_dir, config_path, rate_hz, wall_limit_s, plant="builtin", scene=False):
        k = len(calls)
        path = tmp_path / f"{job.trial_id}-{k}.mcap"
        path.write_bytes(b"x")
        calls.append(path)
        return {"trial_id": job.trial_id, "faults": fault_lists[k], "recording": [str(path)]}

    monkeypatch.setattr(runner, "_run_once", once)
    return calls


def test_a_stalled_trial_runs_again_and_its_recording_is_removed(monkeypatch, tmp_path):
    calls = _fake_runs(monkeypatch, tmp_path, [["stale joint state (504 ms > 500 ms)"],
                                               ["stale transducer data (0.6 s > 0.5 s)"], []])
    r = runner.run_trial(TrialJob("tac", "synergy", 0, 1), tmp_path)
    assert r["stall_retries"] == 2 and r["faults"] == [] and len(calls) == 3
    assert [p.exists() for p in calls] == [False, False, True]


def test_a_real_fault_is_a_result_and_retries_are_bounded(monkeypatch, tmp_path):
    calls = _fake_runs(monkeypatch, tmp_path, [["stale joint state (504 ms > 500 ms)", "position limit"]])
    r = runner.run_trial(TrialJob("tac", "synergy", 0, 1), tmp_path)
    assert r["stall_retries"] == 0 and len(calls) == 1 and calls[0].exists()
    calls = _fake_runs(monkeypatch, tmp_path, [["stale joint state (1 s)"]] * (runner.STALE_RETRIES + 1))
    r = runner.run_trial(TrialJob("tac", "synergy", 1, 1), tmp_path)
    assert r["stall_retries"] == runner.STALE_RETRIES and r["faults"] and calls[-1].exists()


def test_a_lockstep_stream_slower_than_real_time_does_not_age_under_the_evaluation_config():
    """A loaded host runs lockstep at 0.6x real time: with the daemon's default drift allowance the joint
    state ages past the evaluation's 0.5 s bound within seconds (the stall faults seen at load 7); with
    the evaluation's it stays young, and a stopped stream still ages by its arrival time."""
    from armbridge.daemon.monitor import FRESH, StreamFreshness

    cfg = runner.eval_config("synergy").daemon
    ages = {}
    for ppm in (200.0, cfg.device_clock_drift_ppm):
        f = StreamFreshness("joint state", drift_ppm=ppm)
        for k in range(300):   # 3 s of device time over 5 s of host time
            assert f.judge(k, k * 10_000_000, int(k * 16.7e6)) == FRESH
        now = int(299 * 16.7e6)
        ages[ppm] = (f.age_s(now), f.age_s(now + int(3e9)))
    assert ages[200.0][0] > cfg.stale_state_s
    young, stopped = ages[cfg.device_clock_drift_ppm]
    assert young < 0.05 and stopped >= 3.0


def test_a_lockstep_trial_records_its_poses_at_the_tf_rate_of_device_time(tmp_path):
    """A lockstep trial runs several times faster than real time: /tf is decimated on the device's clock,
    so a recording holds the same poses on a fast machine as on a slow one (on the host's clock, a
    quiet machine recorded 14 /scene/cup poses where the feeding trial's device time called for over 20)."""
    import json

    from mcap.reader import make_reader

    from armbridge import topics

    r = runner.run_trial(TrialJob("tac", "synergy", 0, 1), tmp_path)
    assert not r["faults"], r
    t_dev, n_tf = [], 0
    for path in r["recording"]:
        with open(path, "rb") as fh:
            for _, ch, m in make_reader(fh).iter_messages(topics=[topics.JOINT_STATE, topics.TF]):
                if ch.topic == topics.TF:
                    n_tf += 1
                else:
                    t = json.loads(m.data)["t_device"]
                    t_dev.append(t["sec"] + t["nsec"] / 1e9)
    span_s = max(t_dev) - min(t_dev)
    assert span_s > 1.5 * r["wall_s"], (span_s, r["wall_s"])  # lockstep ran faster than real time
    expected = span_s * runner.EVAL_DAEMON["tf_rate_hz"]
    assert abs(n_tf - expected) <= 2, (n_tf, expected, span_s, r["wall_s"])
