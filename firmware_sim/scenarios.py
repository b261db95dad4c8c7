"""The scripted patient: timed samples of the normalised signals u1 (intensity), u2 (phi), u3 (theta),
the buttons and the selector.

Interpolation: u1..u3 are linear between samples; buttons and selector hold the value of the last
sample at or before t (a button is pressed at its sample time, never "half pressed"). Before the first
sample the first is held, after the last the last is held.

Default mapping on the host (docs/interfaces.md): v_w = 0.15 m/s * max(u1, 0), phi = u2 * pi/2,
theta = u3 * pi/2 (theta > 0 points down). So "forward" is u2 = u3 = 0, "up" is u3 < 0.

Every built-in scenario starts at neutral with the selector at STOP and presses ARM (bit 0) for 0.5 s
at t = 1.0 s (the demo at 1.5 s), at neutral, before any movement, except `calibration`: it never
presses ARM and keeps the selector at STOP (nothing moves), and plays what `armbridge calibrate --yes`
expects with its default timings (docs/calibration.md): a neutral hold of 3.5 s, then u1, u2, u3 each
swept through its full range in turn, 4 s per channel (neutral, +1, -1, neutral, dwelling at each
extreme so the 99th-percentile full scale is reached even if the phases are offset by ~0.5 s). Files (`--scenario FILE`):
  CSV with a header row containing t_s,u1,u2,u3,buttons,selector (extra columns ignored), or
  JSON: a list of objects with those keys, or {"samples": [...], "tremor_amp": A, "tremor_hz": F}.
Times in seconds, strictly increasing; u in [-1, 1]; buttons 0..65535; selector 0..3.
"""

from __future__ import annotations

import bisect
import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path

from armbridge.drivers.names import MovementType

STOP, TANGENTIAL, TRANSLATORY, FIXED_HAND = (MovementType.STOP, MovementType.TANGENTIAL, MovementType.TRANSLATORY,
                                           MovementType.FIXED_HAND)
ARM, STOPBTN = 1, 2
KEYS = ("t_s", "u1", "u2", "u3", "buttons", "selector")


class ScenarioError(ValueError):
    """A scenario file or name that cannot be used."""


@dataclass(frozen=True)
class Sample:
    t_s: float
    u1: float
    u2: float
    u3: float
    buttons: int
    selector: int


@dataclass
class Scenario:
    name: str
    samples: list[Sample]
    tremor_amp: float = 0.0   # normalised units added to u2, u3 (a physiological tremor)
    tremor_hz: float = 5.0

    def __post_init__(self) -> None:
        if not self.samples:
            raise ScenarioError(f"scenario {self.name!r}: no samples")
        ts = [s.t_s for s in self.samples]
        if any(b <= a for a, b in zip(ts, ts[1:])):
            raise ScenarioError(f"scenario {self.name!r}: t_s must be strictly increasing")
        for s in self.samples:
            for k in ("u1", "u2", "u3"):
                v = getattr(s, k)
                if not (math.isfinite(v) and -1.0 <= v <= 1.0):
                    raise ScenarioError(f"scenario {self.name!r}: {k}={v} at t={s.t_s} outside [-1, 1]")
            if not 0 <= s.selector <= 3 or not 0 <= s.buttons <= 0xFFFF:
                raise ScenarioError(f"scenario {self.name!r}: bad buttons/selector at t={s.t_s}")
        self._ts = ts

    @property
    def duration_s(self) -> float:
        return self.samples[-1].t_s

    def at(self, t: float) -> tuple[float, float, float, int, int]:
        """(u1, u2, u3, buttons, selector) at time t (s since the scenario started)."""
        s = self.samples
        i = bisect.bisect_right(self._ts, t) - 1
        if i < 0:
            a = s[0]
            return a.u1, a.u2, a.u3, a.buttons, a.selector
        a = s[i]
        if i + 1 >= len(s):
            return a.u1, a.u2, a.u3, a.buttons, a.selector
        b = s[i + 1]
        w = (t - a.t_s) / (b.t_s - a.t_s)
        return (a.u1 + w * (b.u1 - a.u1), a.u2 + w * (b.u2 - a.u2), a.u3 + w * (b.u3 - a.u3),
                a.buttons, a.selector)


def _s(t, u1=0.0, u2=0.0, u3=0.0, buttons=0, selector=STOP) -> Sample:
    return Sample(float(t), float(u1), float(u2), float(u3), int(buttons), int(selector))


def _arming(t0: float = 1.0) -> list[Sample]:
    return [_s(0.0), _s(t0), _s(t0 + 1e-3, buttons=ARM), _s(t0 + 0.5, buttons=ARM), _s(t0 + 0.5 + 1e-3)]


def _reach() -> Scenario:
    # Tangential reach forward (phi = 0) and slightly down, ramped in and out.
    return Scenario("reach", _arming() + [
        _s(2.0, selector=TANGENTIAL), _s(2.5, 0.0, 0.0, 0.1, 0, TANGENTIAL),
        _s(3.0, 0.6, 0.0, 0.1, 0, TANGENTIAL), _s(5.5, 0.6, 0.0, 0.1, 0, TANGENTIAL),
        _s(6.0, 0.0, 0.0, 0.1, 0, TANGENTIAL), _s(6.5, selector=TANGENTIAL), _s(7.0, selector=STOP),
    ])


def _feeding() -> Scenario:
    # Translatory move toward the face: up (u3 < 0) and toward the midline (u2 > 0), hand orientation held.
    return Scenario("feeding", _arming() + [
        _s(2.0, selector=TRANSLATORY), _s(2.5, 0.0, 0.6, -0.5, 0, TRANSLATORY),
        _s(3.0, 0.5, 0.6, -0.5, 0, TRANSLATORY), _s(6.0, 0.5, 0.6, -0.5, 0, TRANSLATORY),
        _s(6.5, 0.0, 0.6, -0.5, 0, TRANSLATORY), _s(7.0, selector=TRANSLATORY), _s(7.5, selector=STOP),
    ])


def _tremor() -> Scenario:
    return Scenario("tremor", _arming() + [_s(2.0, selector=TANGENTIAL), _s(8.0, selector=TANGENTIAL),
                                           _s(8.5, selector=STOP)], tremor_amp=0.08, tremor_hz=5.0)


def _modes() -> Scenario:
    return Scenario("modes", _arming() + [
        _s(2.0, selector=TANGENTIAL), _s(3.0, selector=TRANSLATORY), _s(4.0, selector=FIXED_HAND),
        _s(5.0, selector=TANGENTIAL), _s(6.0, selector=STOP), _s(7.0, selector=TRANSLATORY),
        _s(8.0, selector=STOP),
    ])


def _demo() -> Scenario:
    return Scenario("demo", [
        _s(0.0), _s(1.5), _s(1.501, buttons=ARM), _s(2.0, buttons=ARM), _s(2.001),
        # tangential reach forward and slightly down, ~0.12 m: stays clear of the straight-arm edge
        _s(2.5, selector=TANGENTIAL), _s(3.0, 0.0, 0.0, 0.1, 0, TANGENTIAL),
        _s(3.5, 0.4, 0.0, 0.1, 0, TANGENTIAL), _s(5.0, 0.4, 0.0, 0.1, 0, TANGENTIAL),
        _s(5.5, 0.0, 0.0, 0.1, 0, TANGENTIAL), _s(7.0, selector=TANGENTIAL),
        # switch to translatory, feed toward the face: medial (phi = +pi/2) and up (theta = -pi/4),
        # an inward motion that keeps the hand's orientation
        _s(7.5, selector=TRANSLATORY), _s(8.0, 0.0, 1.0, -0.5, 0, TRANSLATORY),
        _s(8.5, 0.5, 1.0, -0.5, 0, TRANSLATORY), _s(10.5, 0.5, 1.0, -0.5, 0, TRANSLATORY),
        _s(11.0, 0.0, 1.0, -0.5, 0, TRANSLATORY), _s(12.0, selector=TRANSLATORY),
        # back to neutral and STOP (button and selector)
        _s(13.0, selector=STOP), _s(13.001, buttons=STOPBTN), _s(13.5, buttons=STOPBTN), _s(13.501),
        _s(15.0),
    ])


def calibration_scenario(quiet_s: float = 3.5, sweep_s: float = 4.0) -> Scenario:
    """Neutral for quiet_s (s), then u1, u2, u3 each swept 0 -> +1 -> -1 -> 0 in sweep_s (s), in turn.

    Within one sweep (fractions of sweep_s): rest until 0.06, ramp to +1 by 0.3, hold to 0.44, ramp to
    -1 by 0.69, hold to 0.81, back to 0 by 0.94, rest. No ARM press, selector STOP throughout.
    """
    samples = [_s(0.0), _s(quiet_s)]
    shape = ((0.06, 0.0), (0.30, 1.0), (0.44, 1.0), (0.69, -1.0), (0.81, -1.0), (0.94, 0.0), (1.0, 0.0))
    for k in range(3):
        t0 = quiet_s + k * sweep_s
        for frac, u in shape:
            us = [0.0, 0.0, 0.0]
            us[k] = u
            samples.append(_s(t0 + frac * sweep_s, *us))
    return Scenario("calibration", samples)


_BUILTIN = {"reach": _reach, "feeding": _feeding, "tremor": _tremor, "modes": _modes, "demo": _demo,
            "calibration": calibration_scenario}


def scenario_names() -> list[str]:
    """Names of the built-in scenarios."""
    return list(_BUILTIN)


def _sample_from(d: dict, where: str) -> Sample:
    try:
        return Sample(float(d["t_s"]), float(d["u1"]), float(d["u2"]), float(d["u3"]),
                      int(float(d["buttons"])), int(float(d["selector"])))
    except KeyError as err:
        raise ScenarioError(f"{where}: missing key {err.args[0]!r} (need {', '.join(KEYS)})") from err
    except (TypeError, ValueError) as err:
        raise ScenarioError(f"{where}: bad value ({err})") from err


def load_scenario_file(path: str | Path) -> Scenario:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as err:
        raise ScenarioError(f"cannot read scenario file {p}: {err.strerror}") from err
    tremor_amp, tremor_hz = 0.0, 5.0
    if p.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise ScenarioError(f"{p}: invalid JSON ({err})") from err
        if isinstance(data, dict):
            tremor_amp = float(data.get("tremor_amp", 0.0))
            tremor_hz = float(data.get("tremor_hz", 5.0))
            data = data.get("samples")
        if not isinstance(data, list):
            raise ScenarioError(f"{p}: expected a list of samples")
        samples = [_sample_from(d, f"{p} sample {i}") if isinstance(d, dict) else
                   _sample_from({}, f"{p} sample {i}") for i, d in enumerate(data)]
    else:
        rows = list(csv.DictReader(text.splitlines()))
        samples = [_sample_from(r, f"{p} line {i + 2}") for i, r in enumerate(rows)]
    return Scenario(p.stem, samples, tremor_amp, tremor_hz)


def get_scenario(name_or_path: str) -> Scenario:
    """A built-in scenario by name, or one loaded from a CSV/JSON file."""
    if name_or_path in _BUILTIN:
        return _BUILTIN[name_or_path]()
    if Path(name_or_path).suffix.lower() in (".csv", ".json") or Path(name_or_path).exists():
        return load_scenario_file(name_or_path)
    raise ScenarioError(f"unknown scenario {name_or_path!r} (built-in: {', '.join(_BUILTIN)}; or a .csv/.json file)")
