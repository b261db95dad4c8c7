"""The evaluation's tasks as trial specifications (armbridge.firmware_sim.patient.TrialSpec): pure, deterministic.

- `tac`: Target Achievement Control style (Simon et al. 2011): reach a wrist position AND orient the
  hand, within a position tolerance and a hand-direction tolerance (10 deg), held for the dwell, before
  the timeout. The target set (TAC_POSES) spans the workspace around the start and a range of index of
  difficulty ID = log2(D/W + 1), W = 2 x position tolerance.
- `feeding`: carry a cup from a point on a table to the mouth keeping it level. The cup stands on the
  hand's axis (the hand points up through it), so its tilt is the hand's deviation from vertical; it
  spills past armbridge.evaluate.metrics.SPILL_TILT_RAD. Three table points, one mouth.
- `fitts`: a reciprocal Fitts sequence (ISO 9241-9 style, one axis): targets A, B, A, B of width W at
  distance D, lateral or vertical; the first movement (from the start to A) is not counted.

Trial i of a task uses its condition i modulo the set, and its own patient seed.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from armbridge.firmware_sim.patient import TASKS, Target, TrialSpec
from armbridge.synergy.geometry import hand_direction, wrist_position
from armbridge.synergy.schemes import SEQUENTIAL_GROUPS, joint_rates

#: The arm at the start of a TAC or Fitts trial (the simulator's default: elbow bent, wrist a little below
#: the shoulder), rad.
START_POSE = (0.0, 0.3, 0.0, 1.6, 0.0)
#: TAC targets as the poses that reach them (so every one is reachable within the joint limits), rad,
#: and their position tolerance, m.
TAC_POSES = (
    ((0.40, 0.00, 0.30, 1.20, 0.40), 0.020),
    ((-0.35, 0.20, -0.30, 1.40, -0.30), 0.025),
    ((0.20, 0.50, 0.20, 1.90, 0.30), 0.030),
    ((-0.20, -0.10, 0.40, 1.70, 0.20), 0.015),
    ((0.10, 0.20, -0.40, 1.10, -0.20), 0.035),
    ((0.50, 0.35, 0.10, 2.00, 0.50), 0.020),
    ((-0.45, 0.40, 0.20, 1.50, 0.40), 0.030),
    ((0.25, -0.20, -0.20, 1.30, -0.40), 0.025),
    ((0.00, 0.10, 0.35, 2.20, 0.10), 0.015),
    ((-0.15, 0.45, -0.10, 1.20, -0.10), 0.035),
)
TAC_DIRECTION_TOL_RAD = math.radians(10.0)
#: Feeding: the cup (hand vertical) on the table at three points, and the mouth (medial, above the shoulder).
TABLE_POSES = tuple((gs, 0.5, math.pi / 2, 1.5, math.pi / 2 + 0.5 - 0.75) for gs in (-0.3, 0.0, 0.3))
MOUTH_POSE = (0.9, -0.3, math.pi / 2, 2.4, math.pi / 2 - 0.3 - 1.2)
MOUTH_TOL_M = 0.03
#: Fitts: distances D (m) x widths W (m) x axes (lateral y, vertical z), centred on the start's wrist.
FITTS_D_M = (0.08, 0.16, 0.24)
FITTS_W_M = (0.02, 0.04)
FITTS_AXES = ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
FITTS_REPEATS = 3   # movements counted per trial (A -> B, B -> A, A -> B)

#: Trial timing (short trials, so that hundreds run in minutes; MiniVIE's TAC uses 2 s dwell, 45 s timeout).
GO_S = 0.5   # s after arming (> the reaction time: the patient sees the rig armed before the target)
TAC_DWELL_S, TAC_TIMEOUT_S = 0.5, 15.0
FEEDING_DWELL_S, FEEDING_TIMEOUT_S = 0.5, 15.0
FITTS_DWELL_S, FITTS_TIMEOUT_S = 0.3, 10.0


def _point(q, geometry) -> tuple:
    return tuple(float(x) for x in wrist_position(np.asarray(q, float), geometry))


def _dir(q) -> tuple:
    return tuple(float(x) for x in hand_direction(np.asarray(q, float)))


def device_fields(config) -> dict:
    """What the patient knows of the device: the host's mapping and the sequential scheme's groups and
    speeds (armbridge.synergy.SynergyConfig)."""
    m = config.mapping
    return {"v_max": m.v_max, "v_w_rest": m.v_w_rest, "phi_center": m.phi_center, "phi_range": m.phi_range,
            "theta_center": m.theta_center, "theta_range": m.theta_range, "groups": SEQUENTIAL_GROUPS,
            "joint_rate": joint_rates(config), "switch_dwell_s": config.sequential.switch_dwell_s,
            "blend_per_m": config.gains.blend_per_m,
            "geometry": (config.geometry.a, config.geometry.l)}


def trial_spec(task: str, scheme: str, index: int, config) -> TrialSpec:
    """Trial `index` of `task` under `scheme` (armbridge.synergy.SynergyConfig `config` for the geometry and
    what the patient knows of the device)."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r} (choose from {', '.join(TASKS)})")
    geo = config.geometry
    base = dict(task=task, scheme=scheme, go_s=GO_S, **device_fields(config))
    if task == "tac":
        q, tol = TAC_POSES[index % len(TAC_POSES)]
        tgt = Target(_point(q, geo), tol, _dir(q), TAC_DIRECTION_TOL_RAD)
        return TrialSpec(targets=(tgt,), initial_pose=START_POSE, dwell_s=TAC_DWELL_S, timeout_s=TAC_TIMEOUT_S,
                         **base)
    if task == "feeding":
        start = TABLE_POSES[index % len(TABLE_POSES)]
        tgt = Target(_point(MOUTH_POSE, geo), MOUTH_TOL_M)
        return TrialSpec(targets=(tgt,), initial_pose=start, dwell_s=FEEDING_DWELL_S,
                         timeout_s=FEEDING_TIMEOUT_S, level=True, **base)
    k = index % (len(FITTS_D_M) * len(FITTS_W_M) * len(FITTS_AXES))
    d = FITTS_D_M[k % len(FITTS_D_M)]
    w = FITTS_W_M[(k // len(FITTS_D_M)) % len(FITTS_W_M)]
    axis = np.array(FITTS_AXES[k // (len(FITTS_D_M) * len(FITTS_W_M))])
    centre = np.array(_point(START_POSE, geo))
    a, b = tuple((centre - d / 2 * axis).tolist()), tuple((centre + d / 2 * axis).tolist())
    targets = tuple(Target(p, w / 2) for p in [a, b] * ((FITTS_REPEATS + 2) // 2))[:FITTS_REPEATS + 1]
    return TrialSpec(targets=targets, initial_pose=START_POSE, dwell_s=FITTS_DWELL_S, timeout_s=FITTS_TIMEOUT_S,
                     **base)


def with_scheme(spec: TrialSpec, scheme: str) -> TrialSpec:
    return replace(spec, scheme=scheme)
