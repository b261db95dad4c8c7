"""Fault injection: link faults (drop, corrupt, latency, disconnect, garbage) and device faults
(encoder stuck or jumping, a stalled joint, a firmware fault), switched by parameters.

The switches live in the parameter table (FLT_*), so a ground station can flip them with PARAM_SET
while the simulator runs; SimConfig/CLI flags only set their initial values. Random decisions use their
own numpy Generator seeded from the simulator seed and are drawn once per streamed frame, so a lockstep
run with faults is as reproducible as one without. Every injection is counted (`counts`) and logged.
"""

from __future__ import annotations

import logging
from collections import Counter

import numpy as np

from armbridge.firmware_sim.params import ParamTable

log = logging.getLogger(__name__)

#: Offset (encoder counts) an encoder "jump" adds, toggled every JUMP_PERIOD_FRAMES state frames.
JUMP_COUNTS = 20000
JUMP_PERIOD_FRAMES = 25


class FaultInjector:
    def __init__(self, params: ParamTable, seed: int):
        self.params = params
        self.rng = np.random.Generator(np.random.PCG64([int(seed) & 0xFFFFFFFF, 0xFA17]))
        self.counts: Counter[str] = Counter()
        self._last_logged: dict[str, tuple] = {}

    # -- switches, re-read only when a parameter changed -----------------------------------------------
    _version = -1

    def _refresh(self) -> None:
        p = self.params
        if p.version == self._version:
            return
        self._version = p.version

        def slot(name: str) -> int:
            v = int(round(p[name]))
            return v if 0 <= v <= 5 else -1

        self._enc_stuck, self._enc_jump, self._stall = slot("FLT_ENC_STUCK"), slot("FLT_ENC_JUMP"), slot("FLT_STALL")
        self._firmware = p["FLT_FW"] >= 0.5
        self._drop, self._corrupt = p["FLT_DROP"], p["FLT_CORRUPT"]
        self._latency_s = p["FLT_LATENCY_MS"] * 1e-3

    @property
    def enc_stuck(self) -> int:
        self._refresh()
        return self._enc_stuck

    @property
    def enc_jump(self) -> int:
        self._refresh()
        return self._enc_jump

    @property
    def stall(self) -> int:
        self._refresh()
        return self._stall

    @property
    def firmware(self) -> bool:
        self._refresh()
        return self._firmware

    def count(self, what: str, n: int = 1) -> None:
        if self.counts[what] == 0:
            log.warning("fault injected: %s", what)
        self.counts[what] += n

    # -- link faults (applied by the simulator to each outgoing frame) --------------------------------
    def outgoing(self, frame: bytes) -> bytes | None:
        """Drop (None) or corrupt one frame per FLT_DROP / FLT_CORRUPT. Draws are made for every frame."""
        self._refresh()
        drop_p, corrupt_p = self._drop, self._corrupt
        if drop_p <= 0.0 and corrupt_p <= 0.0:
            return frame
        r_drop, r_corrupt, r_pos, r_mask = self.rng.random(4)
        if r_drop < drop_p:
            self.count("dropped_frames")
            return None
        if r_corrupt < corrupt_p:
            buf = bytearray(frame)
            i = int(r_pos * len(buf))
            buf[i] ^= 1 + int(r_mask * 255)  # a non-zero mask: the byte really changes
            self.count("corrupted_frames")
            return bytes(buf)
        return frame

    @property
    def link_faults(self) -> bool:
        """True while a fault acts on outgoing frames (drop, corrupt, added latency)."""
        self._refresh()
        return self._drop > 0.0 or self._corrupt > 0.0 or self._latency_s > 0.0

    @property
    def latency_s(self) -> float:
        self._refresh()
        return self._latency_s

    def garbage(self, n: int) -> bytes:
        """n random bytes (no 0xFD start markers, so the burst cannot fake a frame start)."""
        data = self.rng.integers(0, 256, size=n, dtype=np.uint8)
        data[data == 0xFD] = 0x55
        self.count("garbage_bytes", n)
        self.count("garbage_bursts")
        return data.tobytes()
