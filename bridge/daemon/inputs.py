"""Turning decoded frames into the synergy level's per-tick inputs: one code path for live and replay.

The daemon and `armbridge replay` both feed frames, in the order they were received, through an
`InputAssembler`; so a replay reconstructs exactly the inputs the daemon saw (dt from device times,
sample age from host receive times), which is what makes replay bit-exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

MAX_DT_S = 0.1  # a longer gap between states is a stale link, not a time step to integrate over


@dataclass
class InputAssembler:
    last_state_dev_ns: int | None = None
    sample: object = None            # latest TransducerSample
    sample_rx_ns: int | None = None

    def on_sample(self, sample, t_rx_ns: int) -> None:
        self.sample, self.sample_rx_ns = sample, t_rx_ns

    def on_state(self, syn, js, t_rx_ns: int, active: bool):
        """SynergyInputs for the joint state `js` (armbridge.drivers.motor_controller.JointState) received at t_rx_ns."""
        dev_ns = js.time_ns
        if self.last_state_dev_ns is None:
            dt = 0.0
        else:
            dt = min(max((dev_ns - self.last_state_dev_ns) / 1e9, 0.0), MAX_DT_S)
        self.last_state_dev_ns = dev_ns
        pos, vel = js.position_rad, js.velocity_rad_s
        q = tuple(pos[:5])
        qdot = tuple(vel[:5])
        s = self.sample
        if s is not None:
            raw = tuple(float(c) for c in s.channels)
            age = (t_rx_ns - self.sample_rx_ns) / 1e9
            selector = int(s.selector)
        else:
            raw = (math.nan,) * 4
            age = math.inf
            selector = 0
        # plain tuples: the synergy level's fast packing path
        return syn.SynergyInputs(dt_s=dt, q_measured=q, qdot_measured=qdot, s4_measured=float(pos[5]),
                                 raw_channels=raw, sample_age_s=age, selector=selector, active=bool(active))
