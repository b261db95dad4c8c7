"""`armbridge evaluate` over the real daemon and the forked simulator in lockstep: the figures it reports
recompute from each trial's recording with `armbridge analyze` (the same numbers), and no set-point
moved the arm outside ACTIVE (tests/adversarial/verdicts.py's check, on the recording)."""

from __future__ import annotations

import json
import subprocess
import sys
from types import SimpleNamespace

import pytest

from armbridge.evaluate.runner import TrialJob, run_trials
from armbridge.offline.analysis import analyze, load_for_analysis
from tests.adversarial import verdicts

KEYS = ("completed", "completion_time_s", "path_efficiency", "overshoots", "throughput_bps",
        "direction_error_deg", "max_tilt_deg", "selector_switches", "joint_travel_rad", "time_per_type_s", "targets")


class _Rec:
    """The recording as verdicts reads it: (topic, log time, decoded message) in file order."""

    def __init__(self, paths):
        from mcap.reader import make_reader
        self.messages = []
        for path in paths:
            with open(path, "rb") as f:
                for _, ch, msg in make_reader(f).iter_messages(topics=["/bridge/state", "/arm/setpoint"]):
                    self.messages.append((ch.topic, msg.log_time, json.loads(msg.data)))


def _no_motion_outside_active(paths):
    s = SimpleNamespace(rec=_Rec(paths), clock=None, relay=SimpleNamespace(setpoints=lambda: []))
    return verdicts.motion_only_in_active(s)


def _same(a, b, path=""):
    if isinstance(a, dict):
        for k in a:
            _same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{path}[{i}]")
    elif isinstance(a, float):
        assert y_close(a, b), (path, a, b)
    else:
        assert a == b, (path, a, b)


def y_close(a, b):
    return b is not None and abs(a - b) <= 1e-9 * max(1.0, abs(a))


def test_one_trial_recomputes_from_its_recording(tmp_path):
    """A short synergy TAC trial in-process: analyze() on its recording gives the figures evaluate reported."""
    [r] = run_trials([TrialJob("tac", "synergy", 4, 1004)], tmp_path)
    assert not r.get("error"), r
    assert r["completed"], r
    ev = analyze(load_for_analysis(r["recording"]))["evaluation"]
    _same({k: r[k] for k in KEYS}, {k: ev[k] for k in KEYS})
    assert not _no_motion_outside_active(r["recording"])


@pytest.mark.slow  # three schemes x three tasks as real CLI processes: ~1 min on a quiet machine
def test_the_cli_reports_what_analyze_recomputes(tmp_path):
    out = subprocess.run([sys.executable, "-m", "armbridge.cli", "evaluate", "--trials", "1", "--jobs", "2",
                          "--out", str(tmp_path / "rec"), "--json", "--report", str(tmp_path / "report.md")],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    doc = json.loads(out.stdout)
    assert len(doc["trials"]) == 9 and set(doc["aggregate"]) == {"tac", "feeding", "fitts"}
    for r in doc["trials"]:
        a = subprocess.run([sys.executable, "-m", "armbridge.cli", "analyze", "--json", *r["recording"]],
                           capture_output=True, text=True, timeout=120)
        assert a.returncode == 0, a.stderr
        ev = json.loads(a.stdout.splitlines()[0])["evaluation"]
        _same({k: r[k] for k in KEYS}, {k: ev[k] for k in KEYS})
        assert not _no_motion_outside_active(r["recording"]), r["trial_id"]
    report = (tmp_path / "report.md").read_text()
    assert "| tac | synergy |" in report and (tmp_path / "report-fitts.png").is_file()


def test_scene_needs_the_mujoco_plant(tmp_path, capsys):
    """`--scene` on the built-in plant is a bad argument (exit 2, said), before any trial runs."""
    from armbridge.evaluate.cli import cli

    assert cli(["--task", "feeding", "--scene", "--out", str(tmp_path / "o")]) == 2
    assert "--scene needs --plant mujoco" in capsys.readouterr().err
    assert not list((tmp_path / "o").glob("*.mcap"))


def test_trial_scene_puts_the_mouth_at_the_feeding_target():
    """The simulator's scene of a feeding trial has its target as the mouth; other tasks' targets are markers."""
    from armbridge.config import from_mapping
    from armbridge.evaluate.runner import trial_scene
    from armbridge.evaluate.tasks import trial_spec

    cfg = from_mapping({}).synergy
    feed = trial_spec("feeding", "synergy", 1, cfg)
    sc = trial_scene(feed)
    assert sc.mouth == tuple(feed.targets[0].position_m) and sc.targets == ()
    fitts = trial_spec("fitts", "synergy", 0, cfg)
    assert trial_scene(fitts).targets == tuple(tuple(t.position_m) for t in fitts.targets)
