"""The transducer board (sysid 1, compid 158): the scripted patient's signals as raw ADC counts.

raw = 32768 + u * 16384 (docs/interfaces.md), plus white noise and a sinusoidal tremor on u2, u3,
rounded and clipped to 0..65535. Channel 3 is spare (neutral plus noise). The noise comes from a numpy
Generator seeded from the simulator seed, drawn once per sample, so lockstep runs are reproducible.
"""

from __future__ import annotations

import math

import numpy as np

from armbridge.drivers import armlink as al
from armbridge.firmware_sim.scenarios import Scenario

RAW_ZERO = 32768
RAW_SCALE = 16384
NOISE_BLOCK = 512


class TransducerBoard:
    def __init__(self, scenario: Scenario, seed: int, noise_std: float = 0.003,
                 tremor_amp: float | None = None, tremor_hz: float | None = None):
        self.scenario = scenario
        self.noise_std = noise_std
        self.tremor_amp = scenario.tremor_amp if tremor_amp is None else tremor_amp
        self.tremor_hz = scenario.tremor_hz if tremor_hz is None else tremor_hz
        self.rng = np.random.Generator(np.random.PCG64([int(seed) & 0xFFFFFFFF, 0x7A5D]))
        self.seq = 0
        self._noise: list[list[float]] = []
        self._noise_i = 0

    def sample(self, t_s: float, now_us: int):
        """ARM_TRANSDUCER for scenario time t_s (s) stamped with device time now_us."""
        u1, u2, u3, buttons, selector = self.scenario.at(t_s)
        if self._noise_i >= len(self._noise):
            # Drawn in blocks (cheaper than one call per sample); the sequence is the same either way.
            self._noise = (self.rng.standard_normal((NOISE_BLOCK, 4)) * self.noise_std).tolist()
            self._noise_i = 0
        noise = self._noise[self._noise_i]
        self._noise_i += 1
        if self.tremor_amp:
            w = 2.0 * math.pi * self.tremor_hz * t_s
            tr, tr2 = self.tremor_amp * math.sin(w), self.tremor_amp * math.sin(w + 1.3)
        else:
            tr = tr2 = 0.0
        us = (u1 + noise[0], u2 + tr + noise[1], u3 + tr2 + noise[2], noise[3])
        return self.frame(us, buttons, selector, now_us)

    def frame(self, us, buttons: int, selector: int, now_us: int):
        """ARM_TRANSDUCER of the four normalised values `us` as the board's ADC reports them (the simulated
        patient, armbridge.firmware_sim.patient, sends through this too)."""
        raw = [min(65535, max(0, round(RAW_ZERO + u * RAW_SCALE))) for u in us]
        msg = al.MAVLink_arm_transducer_message(now_us, raw, self.seq & 0xFFFFFFFF, buttons, selector)
        self.seq += 1
        return msg

    @staticmethod
    def heartbeat():
        return al.MAVLink_heartbeat_message(al.MAV_TYPE_GENERIC, al.MAV_AUTOPILOT_INVALID, 0, 0,
                                            al.MAV_STATE_ACTIVE, 3)
