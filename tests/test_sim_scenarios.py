"""The scripted patient: built-in scenarios, files, and the transducer board's raw signal convention."""

from __future__ import annotations

import json

import numpy as np
import pytest

from armbridge.firmware_sim import scenario_names
from armbridge.firmware_sim.scenarios import (ARM, STOP, STOPBTN, TANGENTIAL, TRANSLATORY, ScenarioError, get_scenario,
                                    load_scenario_file)
from armbridge.firmware_sim.transducer import TransducerBoard


def test_builtin_names():
    """reach, feeding, tremor, modes and demo exist."""
    assert {"reach", "feeding", "tremor", "modes", "demo"} <= set(scenario_names())


@pytest.mark.parametrize("name", [n for n in scenario_names() if n != "calibration"])
def test_every_scenario_arms_at_neutral_first(name):
    # (the calibration scenario never arms: `armbridge calibrate` drives no motion)
    """Each scenario starts neutral with the selector at STOP and presses ARM for ~0.5 s after ~1 s, at
    neutral, before any movement signal."""
    sc = get_scenario(name)
    ts = np.arange(0.0, 2.5, 0.001)
    samples = [sc.at(t) for t in ts]
    pressed = [t for t, s in zip(ts, samples) if s[3] & ARM]
    assert pressed and 0.9 <= pressed[0] <= 1.6 and 0.4 <= pressed[-1] - pressed[0] <= 0.6
    for t, s in zip(ts, samples):
        if t <= pressed[-1] + 0.01:
            assert s[:3] == (0.0, 0.0, 0.0) and s[4] == STOP


def test_reach_and_feeding_shapes():
    """reach: tangential, forward (u2 = 0), positive intensity; feeding: translatory, up (u3 < 0)."""
    r = get_scenario("reach").at(4.0)
    assert r[4] == TANGENTIAL and r[0] > 0.3 and r[1] == 0.0
    f = get_scenario("feeding").at(4.0)
    assert f[4] == TRANSLATORY and f[0] > 0.3 and f[2] < 0.0


def test_demo_script():
    """demo: 12-20 s; idle, ARM at neutral, tangential reach, translatory feeding, neutral and STOP."""
    sc = get_scenario("demo")
    assert 12.0 <= sc.duration_s <= 20.0
    seq = []
    for t in np.arange(0.0, sc.duration_s, 0.01):
        u1, u2, u3, b, sel = sc.at(t)
        tag = ("arm" if b & ARM else "stopbtn" if b & STOPBTN else
               ("move" if u1 > 0.05 else "idle") + f"{sel}")
        if not seq or seq[-1] != tag:
            seq.append(tag)
    assert seq[0] == "idle0" and seq[1] == "arm"
    assert seq.index("move1") < seq.index("move2") < seq.index("stopbtn")
    assert sc.at(sc.duration_s + 5)[:3] == (0.0, 0.0, 0.0) and sc.at(sc.duration_s + 5)[4] == STOP


def test_interpolation_and_hold(tmp_path):
    """u is linear between samples; buttons/selector hold the last sample's value (CSV and JSON)."""
    p = tmp_path / "s.csv"
    p.write_text("t_s,u1,u2,u3,buttons,selector\n0,0,0,0,0,0\n1,1,-1,0.5,1,2\n2,0,0,0,0,0\n")
    sc = load_scenario_file(p)
    u1, u2, u3, b, sel = sc.at(0.25)
    assert (u1, u2, u3) == pytest.approx((0.25, -0.25, 0.125)) and b == 0 and sel == 0
    assert sc.at(1.5)[3:] == (1, 2)
    j = tmp_path / "s.json"
    j.write_text(json.dumps({"samples": [dict(t_s=0, u1=0, u2=0, u3=0, buttons=0, selector=1),
                                         dict(t_s=2, u1=0.5, u2=0, u3=0, buttons=0, selector=1)],
                             "tremor_amp": 0.1, "tremor_hz": 6}))
    sj = get_scenario(str(j))
    assert sj.at(1.0)[0] == pytest.approx(0.25) and sj.tremor_amp == 0.1 and sj.tremor_hz == 6


@pytest.mark.parametrize("text,needle", [
    ("t_s,u1,u2,u3,buttons\n0,0,0,0,0\n", "missing key 'selector'"),
    ("t_s,u1,u2,u3,buttons,selector\n0,2,0,0,0,0\n", "outside [-1, 1]"),
    ("t_s,u1,u2,u3,buttons,selector\n1,0,0,0,0,0\n0,0,0,0,0,0\n", "strictly increasing"),
    ("t_s,u1,u2,u3,buttons,selector\n0,x,0,0,0,0\n", "bad value"),
    ("t_s,u1,u2,u3,buttons,selector\n0,nan,0,0,0,0\n", "outside [-1, 1]"),
])
def test_bad_files(tmp_path, text, needle):
    """Malformed scenario files raise ScenarioError naming the problem."""
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(ScenarioError, match=None) as ei:
        load_scenario_file(p)
    assert needle in str(ei.value)


def test_transducer_raw_convention_noise_and_tremor():
    """raw = 32768 + u * 16384 (+ seeded noise): mean matches, std matches noise_std; tremor adds a
    sinusoid at its frequency; the same seed reproduces the samples, another differs."""
    sc = get_scenario("reach")
    board = TransducerBoard(sc, seed=1, noise_std=0.01, tremor_amp=0.0)
    raw = np.array([board.sample(4.0, 0).channels for _ in range(2000)], dtype=float)
    u = (raw - 32768) / 16384
    assert u[:, 0].mean() == pytest.approx(sc.at(4.0)[0], abs=0.002)
    assert u[:, 3].std() == pytest.approx(0.01, rel=0.1)
    a = [TransducerBoard(sc, seed=9).sample(t, 0).channels for t in (0.1, 0.2)]
    b = [TransducerBoard(sc, seed=9).sample(t, 0).channels for t in (0.1, 0.2)]
    c = [TransducerBoard(sc, seed=10).sample(t, 0).channels for t in (0.1, 0.2)]
    assert a == b and a != c
    tb = TransducerBoard(get_scenario("tremor"), seed=1, noise_std=0.0)
    ts = np.arange(2.0, 3.0, 0.002)
    u2 = np.array([(tb.sample(t, 0).channels[1] - 32768) / 16384 for t in ts])
    spec = np.abs(np.fft.rfft(u2 - u2.mean()))
    f = np.fft.rfftfreq(len(ts), 0.002)
    assert f[spec.argmax()] == pytest.approx(5.0, abs=1.0) and u2.max() == pytest.approx(0.08, abs=0.01)
    assert all(0 <= x <= 65535 for x in TransducerBoard(sc, 1, noise_std=10.0).sample(4, 0).channels)
