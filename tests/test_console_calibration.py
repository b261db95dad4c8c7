"""The console's calibration steps (armbridge.console.calibration) in-process, on a fake clock: the same
numbers as `armbridge calibrate`, the steps timed as shown, the rig ACTIVE stops it, the result is written
only when the write names the result shown (docs/console.md "Calibration"). Fast (well under a second)."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from armbridge.config import load_config
from armbridge.console.calibration import CalibrationFlow, CalibrationRefused

SIM_TOML = "bridge/configs/sim.toml"


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def _feed(flow, clock, seconds, u=(0.0, 0.0, 0.0), rate_hz=30.0, rng=None, neutral=30000.0, scale=12000.0):
    """The board at rest or held at u, seen by the console at rate_hz: raw = neutral + u*scale + N(0, 20)."""
    rng = rng or np.random.default_rng(1)
    for _ in range(int(round(seconds * rate_hz))):
        clock.t += 1.0 / rate_hz
        raw = [int(neutral + ui * scale + rng.normal(0, 20)) for ui in (*u, 0.0)]
        flow.add(raw)


def _sweep(flow, clock, k, seconds=4.0, **kw):
    """Channel k: +1 for the first half, -1 for the second (an excursion both ways)."""
    for sign in (1.0, -1.0):
        u = [0.0, 0.0, 0.0]
        u[k] = sign
        _feed(flow, clock, seconds / 2, tuple(u), **kw)


@pytest.fixture
def cfg_file(tmp_path):
    p = tmp_path / "rig.toml"
    p.write_text(open(SIM_TOML, encoding="utf-8").read(), encoding="utf-8")
    return p


def test_back_to_back_gives_calibrates_numbers_and_writes_only_what_was_shown(cfg_file):
    clock = Clock()
    cfg = load_config(str(cfg_file))
    flow = CalibrationFlow(cfg.synergy.mapping, cfg_file, clock=clock)
    flow.start(auto=True, state="DISARMED")
    clock.t += 2.0
    assert flow.snapshot()["phase"] == "waiting"        # nothing is timed before the first sample
    rng = np.random.default_rng(2)
    _feed(flow, clock, 3.0, rng=rng)
    clock.t += 0.05
    snap = flow.snapshot()
    assert snap["phase"] == "recording" and snap["step"] == 1 and snap["steps"][0]["status"] == "done"
    assert 85 <= snap["steps"][0]["samples"] <= 91
    for k in range(3):
        _sweep(flow, clock, k, rng=rng)
    clock.t += 0.1
    snap = flow.snapshot()
    assert snap["phase"] == "done", snap["error"]
    for r in snap["results"]:
        assert r["error"] == "" and abs(r["neutral"] - 30000) < 10 and abs(r["full_scale"] / 12000 - 1) < 0.01
        assert abs(r["deadband"] / 80 - 1) < 0.35   # 4 sigma of the hold
    shown = tomllib.loads(snap["mapping_toml"])["synergy"]["mapping"]
    assert shown["ch0"]["neutral"] == snap["results"][0]["neutral"]
    before = cfg_file.read_text()
    assert tomllib.loads(before)["synergy"]["mapping"]["ch0"]["neutral"] != shown["ch0"]["neutral"]
    # not written until the write names the result shown
    with pytest.raises(CalibrationRefused, match="not the current one"):
        flow.write("0" * 16)
    assert cfg_file.read_text() == before
    flow.write(snap["digest"])
    assert (cfg_file.parent / "rig.toml.bak").read_text() == before
    after = load_config(str(cfg_file)).synergy.mapping.channels()
    assert after[0].neutral == shown["ch0"]["neutral"] and after[2].full_scale == shown["ch2"]["full_scale"]
    assert "# written by armbridge console" in cfg_file.read_text()
    assert flow.snapshot()["phase"] == "written"


def test_guided_steps_wait_for_the_operator_and_samples_between_are_not_used(cfg_file):
    clock = Clock()
    flow = CalibrationFlow(load_config(str(cfg_file)).synergy.mapping, cfg_file, clock=clock)
    flow.start(auto=False, state="FAULT")
    _feed(flow, clock, 3.0)
    clock.t += 0.05
    assert flow.snapshot()["phase"] == "ready"
    _feed(flow, clock, 2.0, u=(0.9, 0.9, 0.9))   # moving while nobody pressed "start step": ignored
    assert flow.snapshot()["steps"][1]["samples"] == 0
    for k in range(3):
        flow.next()
        _sweep(flow, clock, k)
        clock.t += 0.05
        assert flow.snapshot()["phase"] == ("ready" if k < 2 else "done")
    with pytest.raises(CalibrationRefused):
        flow.next()


def test_active_refuses_and_stops_it_and_a_still_channel_is_rejected(cfg_file):
    clock = Clock()
    flow = CalibrationFlow(load_config(str(cfg_file)).synergy.mapping, cfg_file, clock=clock)
    with pytest.raises(CalibrationRefused, match="ACTIVE"):
        flow.start(auto=True, state="ACTIVE")
    flow.start(auto=True, state="DISARMED")
    _feed(flow, clock, 1.0)
    flow.observe("ACTIVE")
    snap = flow.snapshot()
    assert snap["phase"] == "cancelled" and "ACTIVE" in snap["error"] and "results" not in snap
    # channel 1 never moves: rejected with calibrate's reason, nothing to write
    flow.start(auto=True, state="DISARMED")
    _feed(flow, clock, 3.0)
    for k in (0, 2, 2):
        _sweep(flow, clock, k)
    clock.t += 0.1
    snap = flow.snapshot()
    assert snap["phase"] == "failed" and "channel 1: not moving" in snap["error"]
    with pytest.raises(CalibrationRefused, match="nothing to write"):
        flow.write(snap["digest"])
    # no samples at all: said so after the wait
    flow.start(auto=True, state="DISARMED")
    clock.t += 31
    assert "no transducer samples" in flow.snapshot()["error"]


def test_an_idle_calibrations_snapshot_does_not_change_with_new_samples(cfg_file):
    """Before a calibration starts the snapshot carries no live counts, and while a step runs it does: the
    page redraws its calibration panel when the snapshot changes, and a new sample 10 times a second would
    redraw it 10 times a second (docs/console.md, "The page draws only what changed")."""
    clock = Clock()
    cfg = load_config(str(cfg_file))
    flow = CalibrationFlow(cfg.synergy.mapping, cfg_file, clock=clock)
    before = flow.snapshot()
    _feed(flow, clock, 1.0, rng=np.random.default_rng(3))
    assert flow.snapshot() == before and "live" not in before
    flow.start(auto=True, state="DISARMED")
    _feed(flow, clock, 0.5, rng=np.random.default_rng(4))
    running = flow.snapshot()
    assert running["phase"] == "recording" and running["live"]["raw"] is not None   # while a step runs, it does
