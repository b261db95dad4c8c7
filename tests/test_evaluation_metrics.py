"""The evaluation's figures (armbridge.evaluate.metrics) against hand-computed cases and against LibEMG's
published formulas (its Fitts analysis: in_target with a strict '<' and the cursor's radius,
calculate_efficiency = fastest path / distance travelled, calculate_throughput = log2(D/W + 1) / t,
calculate_overshoots = in -> out transitions), transcribed below as the reference; LibEMG itself does
not install here (numpy < 2, pygame, torch)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from armbridge.evaluate import metrics as M
from armbridge.evaluate.tasks import START_POSE, trial_spec
from armbridge.synergy import SynergyConfig
from armbridge.synergy import geometry as G


# ---- LibEMG's formulas, as published (2-D cursor logs; a cursor of radius 0 here) ----------------------
def libemg_in_target(cursor, target):
    return math.dist(cursor[:2], target[:2]) < target[2] / 2 + cursor[2] / 2


def libemg_efficiency(cursor, target):
    travelled = np.sum([math.dist(cursor[i][0:2], cursor[i - 1][0:2]) for i in range(1, len(cursor))])
    return math.dist(cursor[0][0:2], target[0:2]) / travelled


def libemg_throughput(clock, cursor, target):
    return math.log2(math.dist(cursor[0][0:2], target[:2]) / target[-1] + 1) / (clock[-1] - clock[0])


def libemg_overshoots(cursor, target):
    inb = [libemg_in_target(c, target) for c in cursor]
    return sum(1 for i in range(1, len(inb)) if inb[i - 1] and not inb[i])


def test_metrics_agree_with_libemgs_formulas_on_random_paths():
    rng = np.random.default_rng(7)
    for _ in range(30):
        n = 200
        path = np.cumsum(rng.normal(0, 0.01, (n, 2)), axis=0) + rng.normal(0, 0.1, 2)
        target = (*rng.normal(0, 0.05, 2), rng.uniform(0.02, 0.08))     # x, y, width (diameter)
        cursor = [(x, y, 0.0) for x, y in path]
        clock = np.arange(n) * 0.01
        p3 = np.c_[path, np.zeros(n)]
        centre = np.array([target[0], target[1], 0.0])
        assert M.path_efficiency(p3, centre) == pytest.approx(libemg_efficiency(cursor, target), rel=1e-12)
        d = float(np.linalg.norm(p3[0] - centre))
        assert M.index_of_difficulty(d, target[2]) / (clock[-1] - clock[0]) == \
            pytest.approx(libemg_throughput(clock, cursor, target), rel=1e-12)
        inside = np.linalg.norm(p3 - centre, axis=1) < target[2] / 2
        assert M.overshoots(inside) == libemg_overshoots(cursor, target)


def test_hand_computed_cases():
    assert M.index_of_difficulty(0.3, 0.1) == pytest.approx(2.0)           # log2(3 + 1)
    # an L-shaped path 3 + 4 to a target 5 away: efficiency 5 / 7
    p = np.array([[0, 0, 0], [3, 0, 0], [3, 4, 0]], float)
    assert M.path_efficiency(p, (3, 4, 0)) == pytest.approx(5 / 7)
    assert M.overshoots(np.array([0, 1, 1, 0, 1, 0, 0, 1], bool)) == 2
    r = M.fitts_regression([1, 2, 3, 4], [1.5, 2.0, 2.5, 3.0])
    assert r["intercept_s"] == pytest.approx(1.0) and r["slope_s_per_bit"] == pytest.approx(0.5)
    assert r["r2"] == pytest.approx(1.0) and r["n"] == 4
    assert M.fitts_regression([2, 2], [1, 2])["slope_s_per_bit"] is None


def _line(q0, q1, n):
    return np.linspace(np.asarray(q0, float), np.asarray(q1, float), n)


def test_a_tac_trial_scored_by_hand():
    """The arm rests 1.5 s, moves in a straight joint-space line to the target pose in 2 s, rests there:
    acquired when the dwell ends; completion time = entry into the tolerances - onset."""
    cfg = SynergyConfig.default()
    spec = trial_spec("tac", "synergy", 0, cfg).to_dict()
    from armbridge.evaluate.tasks import TAC_POSES
    q_target = np.array(TAC_POSES[0][0])
    dt = 0.01
    q = np.vstack([np.tile(START_POSE, (150, 1)), _line(START_POSE, q_target, 201)[1:], np.tile(q_target, (200, 1))])
    t = np.arange(len(q)) * dt
    modes = np.array(["TANGENTIAL"] * len(q))
    r = M.trial_metrics(spec, t, q, modes, armed_s=0.5)   # armed at 0.5 s: the target appears go_s later
    onset = 0.5 + spec["go_s"]
    i_on = int(round(onset / dt))
    assert i_on < 150   # the arm is still at rest then
    tgt = spec["targets"][0]
    p, h = G.wrist_position(q), G.hand_direction(q)
    ok = (np.linalg.norm(p - tgt["position_m"], axis=1) <= tgt["position_tol_m"]) & \
        (np.arccos(np.clip(h @ np.array(tgt["direction"]), -1, 1)) <= tgt["direction_tol_rad"])
    enter = int(np.argmax(ok[150:])) + 150
    assert r["completed"] and r["completion_time_s"] == pytest.approx(t[enter] - onset)
    m = r["targets"][0]
    assert m["resolved_s"] == pytest.approx(t[enter] + 0.5)
    d = np.linalg.norm(p[i_on] - tgt["position_m"])
    assert m["id_bits"] == pytest.approx(math.log2(d / (2 * tgt["position_tol_m"]) + 1))
    assert r["throughput_bps"] == pytest.approx(m["id_bits"] / r["completion_time_s"])
    end = int(round(m["resolved_s"] / dt))
    assert r["joint_travel_rad"] == pytest.approx(np.sum(np.abs(np.diff(q[i_on:end + 1], axis=0))))
    assert r["overshoots"] == 0 and r["selector_switches"] == 0
    assert r["time_per_type_s"] == {"TANGENTIAL": pytest.approx(m["resolved_s"] - onset)}
    assert r["max_tilt_deg"] is None and "spilled" not in r


def test_a_trial_that_never_gets_there_fails_at_its_timeout():
    cfg = SynergyConfig.default()
    spec = trial_spec("feeding", "c0", 0, cfg).to_dict()
    q0 = np.array(spec["initial_pose"])
    q = np.tile(q0, (2000, 1))
    q[:, 0] += np.linspace(0, 0.3, 2000)      # turning away at the shoulder: the cup stays level
    t = np.arange(2000) * 0.01
    r = M.trial_metrics(spec, t, q, None, armed_s=0.5)
    assert not r["completed"] and r["completion_time_s"] is None
    assert r["targets"][0]["resolved_s"] == pytest.approx(0.5 + spec["go_s"] + spec["timeout_s"])
    assert r["max_tilt_deg"] == pytest.approx(0.0, abs=1e-6) and r["spilled"] is False


def test_the_cup_tilt_is_the_hands_angle_from_vertical():
    cfg = SynergyConfig.default()
    spec = trial_spec("feeding", "c0", 1, cfg).to_dict()
    q = np.tile(np.array(spec["initial_pose"]), (400, 1))
    q[200:, 4] += math.radians(20.0)          # the wrist turns the hand 20 deg in its plane
    r = M.trial_metrics(spec, np.arange(400) * 0.01, q, None)
    assert r["max_tilt_deg"] == pytest.approx(20.0, abs=1e-6) and r["spilled"] is True


def test_fitts_counts_the_movements_after_the_first_and_regresses():
    rows = [{"task": "fitts", "scheme": "synergy", "completed": True, "targets": [
        {"acquired": True, "id_bits": 9.0, "completion_time_s": 9.0},          # the first: not counted
        {"acquired": True, "id_bits": 1.0, "completion_time_s": 1.0},
        {"acquired": True, "id_bits": 2.0, "completion_time_s": 1.5},
        {"acquired": False, "id_bits": 3.0, "completion_time_s": None}]}]
    agg = M.aggregate(rows)["fitts"]["synergy"]["fitts"]
    assert agg["n"] == 2 and agg["slope_s_per_bit"] == pytest.approx(0.5) and agg["intercept_s"] == pytest.approx(0.5)
