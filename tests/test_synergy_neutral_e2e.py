"""End to end: arming at neutral does not move the arm (issue 11, item 1).

The simulator and the daemon run as real processes over a real PTY; the recording is read back with the
reference mcap reader. Between the /bridge/state ACTIVE record and the first /patient/signals sample
with |u| > neutral_tolerance on any channel, no joint (/arm/joint_state positions) may move more than
0.01 rad, whatever movement type the selector picks meanwhile.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.e2e import run_session

NEUTRAL_TOLERANCE = 0.08   # bridge/configs/sim.toml [daemon] neutral_tolerance
MAX_TRAVEL_RAD = 0.01      # issue 11: "no joint moves more than 0.01 rad"


def neutral_window_travel(rec, tol: float = NEUTRAL_TOLERANCE) -> tuple[float, int, float]:
    """(max |q - q_at_arming| over joints, joint-state samples in the window, window length s).

    The window runs from the first ACTIVE /bridge/state record to the first /patient/signals sample with
    |u| > tol on any channel (or the end of the recording)."""
    t_on = next((t for t, d in rec.topics["/bridge/state"] if d["state"] == "ACTIVE"), None)
    assert t_on is not None, "never armed"
    t_move = next((t for t, d in rec.topics["/patient/signals"]
                   if t > t_on and any(abs(u) > tol for u in d["u"] if u is not None)), None)
    js = rec.topics["/arm/joint_state"]
    t_end = t_move if t_move is not None else js[-1][0] + 1
    q = np.array([d["position"] for t, d in js if t_on <= t < t_end])
    assert len(q) > 10, "no joint state in the window"
    return float(np.max(np.abs(q - q[0]))), len(q), (t_end - t_on) / 1e9


def _scenario(path, s):
    """Arm at neutral, then visit every movement type at neutral, then push u1."""
    rows = [(0.0, 0, 0), (0.6, 0, 0), (0.601, 1, s[0]), (1.0, 1, s[0]), (1.001, 0, s[0])]
    t = 1.6
    for sel in s[1:]:
        rows.append((t, 0, sel))
        t += 0.5
    samples = [{"t_s": t_s, "u1": 0.0, "u2": 0.0, "u3": 0.0, "buttons": b, "selector": sel}
               for t_s, b, sel in rows]
    samples += [{"t_s": t + 0.3, "u1": 0.0, "u2": 0.0, "u3": 0.0, "buttons": 0, "selector": s[-1]},
                {"t_s": t + 0.8, "u1": 0.6, "u2": 0.0, "u3": 0.0, "buttons": 0, "selector": s[-1]}]
    path.write_text(json.dumps(samples))
    return path, t + 1.0


@pytest.mark.parametrize("pose, selectors, sim_extra", [
    # the demo's pose; arming in TANGENTIAL, every type visited at neutral
    (None, (1, 2, 3, 0, 1), []),
    # another pose, hand far from C1's neutral direction, S4 actuated with its own regulator
    ("0.4,-0.2,1.2,1.1,-0.6", (1, 3, 2, 1), ["--s4-actuated"]),
])
def test_arming_at_neutral_moves_no_joint(tmp_path, pose, selectors, sim_extra):
    scen, duration = _scenario(tmp_path / "neutral.json", selectors)
    extra = sim_extra + (["--pose", pose] if pose else [])
    config = "[synergy.geometry]\ns4_actuated = true\n" if "--s4-actuated" in sim_extra else ""
    rec, d, rc = run_session(tmp_path, scenario=str(scen), duration=duration, sim_extra=extra,
                             config_extra=config)
    assert rc == 0, d.log[-2000:]
    travel, n, window_s = neutral_window_travel(rec)
    assert window_s > 1.5, window_s        # the window really covered the mode switches
    modes = {d["mode"] for t, d in rec.topics["/synergy/status"]}
    assert {"TANGENTIAL", "FIXED_HAND"} <= modes
    assert travel <= MAX_TRAVEL_RAD, f"a joint moved {travel:.4f} rad at neutral ({n} samples)"
    # and the run did move once the patient asked for it (the window ended on a real signal)
    q = np.array([d["position"] for _, d in rec.topics["/arm/joint_state"]])
    assert np.max(np.abs(q[-1] - q[0])) > 0.02
