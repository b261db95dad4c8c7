"""The simulator's scene (`armbridge sim --plant mujoco --scene`) as data: a table, a cup held in the hand,
the patient's mouth and target markers, in the body frame (m), z up. Pure, no MuJoCo import, so a host
tool that starts the simulator (armbridge evaluate, the demo) can read the same numbers it hands over
(`Scene.to_dict`), and the daemon can record them without knowing the simulator (docs/simulator.md).

The cup is held rigidly (grasped from the start: no release yet) on the hand's axis, the hand pointing
up through it, as the evaluation's feeding task assumes (docs/evaluation.md): its axis is the hand's
direction, so its tilt from vertical is the hand's.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

#: the default scene (the demo's feeding move heads for MOUTH)
TABLE_TOP_Z = -0.30
TABLE_CENTRE_XY, TABLE_HALF_XY = (0.60, 0.0), (0.40, 0.60)
MOUTH = (0.25, 0.30, 0.15)
TARGETS = ((0.60, 0.10, -0.15), (0.45, 0.30, 0.05))
CUP_MASS, CUP_R, CUP_HALF_H = 0.20, 0.035, 0.045
CUP_CENTRE_X = 0.08   # m along the hand's axis from the wrist (the hand's centre: the hand points up through it)
TABLE_THICKNESS = 0.02


@dataclass(frozen=True)
class Scene:
    """Table top height (m) and its centre / half extents in x, y (m); the cup's mass (kg), radius, half
    height and centre along the hand's axis (m); the mouth and the targets (points, m)."""

    table_top_z: float = TABLE_TOP_Z
    table_centre_xy: tuple = TABLE_CENTRE_XY
    table_half_xy: tuple = TABLE_HALF_XY
    table_thickness: float = TABLE_THICKNESS
    cup_mass: float = CUP_MASS
    cup_radius: float = CUP_R
    cup_half_height: float = CUP_HALF_H
    cup_centre_x: float = CUP_CENTRE_X
    mouth: tuple = MOUTH
    targets: tuple = TARGETS

    def __post_init__(self):
        for name in ("cup_mass", "cup_radius", "cup_half_height", "table_thickness"):
            v = getattr(self, name)
            if not v > 0:  # NaN fails too
                raise ValueError(f"scene {name} must be > 0, got {v!r}")
        if len(self.table_centre_xy) != 2 or len(self.table_half_xy) != 2 or len(self.mouth) != 3 or \
                any(len(t) != 3 for t in self.targets):
            raise ValueError("scene: table centre/half extents are (x, y), the mouth and targets (x, y, z)")

    def to_dict(self) -> dict:
        """Plain JSON types (what the host records: armbridge.publish.scene_update)."""
        d = asdict(self)
        d["targets"] = [list(t) for t in self.targets]
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}
