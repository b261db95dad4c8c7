"""Patient signals: raw transducer counts -> normalised u1, u2, u3 -> v_w (m/s), phi, theta (rad).

Per raw channel: u = clip(gain · dead(raw - neutral) / full_scale, ±saturation), where dead() removes
the deadband and rescales so that full scale still gives |u| = 1 (continuous at the deadband's edge).
Then a first-order low-pass per u (state carried in the synergy state). Which raw channel feeds u1, u2,
u3 is configuration. Defaults agree with docs/interfaces.md: raw = 32768 + u·16384.
"""

# numba caches this module's kernels (cache=True) keyed by this file's mtime and size, and its cache
# names the module (armbridge.*): a change of import name must change the file, or old caches load.

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit


def _m(default, unit, lo, hi, doc):
    return field(default=default, metadata={"unit": unit, "min": lo, "max": hi, "doc": doc})


@dataclass(frozen=True)
class ChannelCalibration:
    """Calibration of one raw ADC channel (uint16 counts)."""

    neutral: float = _m(32768.0, "counts", 0.0, 65535.0, "raw value at rest (u = 0)")
    deadband: float = _m(200.0, "counts", 0.0, 16384.0, "|raw - neutral| at or below this gives u = 0")
    full_scale: float = _m(16384.0, "counts", 1.0, 65535.0, "|raw - neutral| that gives |u| = 1")
    gain: float = _m(1.0, "", -10.0, 10.0, "multiplies u (negative reverses the channel)")
    cutoff_hz: float = _m(8.0, "Hz", 0.0, 1000.0, "first-order low-pass cutoff; 0 = no filter")
    saturation: float = _m(1.0, "", 0.0, 10.0, "|u| is clipped to this")
    valid_min: float = _m(64.0, "counts", 0.0, 65535.0, "raw below this is out of range (rail: wire fault)")
    valid_max: float = _m(65471.0, "counts", 0.0, 65535.0, "raw above this is out of range")

    def __post_init__(self):
        if self.deadband >= self.full_scale:
            raise ValueError(f"deadband ({self.deadband}) must be < full_scale ({self.full_scale})")
        if not self.valid_min < self.valid_max:
            raise ValueError(f"valid_min ({self.valid_min}) must be < valid_max ({self.valid_max})")


@dataclass(frozen=True)
class SignalMapping:
    """Which channel drives which variable, the ranges, and the staleness bound."""

    channel_u1: int = _m(0, "", 0, 3, "raw channel of u1 (intensity -> v_w)")
    channel_u2: int = _m(1, "", 0, 3, "raw channel of u2 (azimuth -> phi)")
    channel_u3: int = _m(2, "", 0, 3, "raw channel of u3 (elevation -> theta)")
    v_max: float = _m(0.15, "m/s", 0.0, 1.0, "v_w at u1 = 1")
    signed_speed: bool = field(default=False, metadata={
        "doc": "v_w = v_max·u1 (may go backwards); false: v_w = v_max·max(u1, 0)"})
    phi_center: float = _m(0.0, "rad", -math.pi, math.pi, "phi at u2 = 0")
    phi_range: float = _m(math.pi / 2, "rad", 0.0, math.pi, "phi - phi_center at u2 = 1")
    theta_center: float = _m(0.0, "rad", -math.pi / 2, math.pi / 2, "theta at u3 = 0 (theta > 0 points down)")
    theta_range: float = _m(math.pi / 2, "rad", 0.0, math.pi / 2, "theta - theta_center at u3 = 1")
    max_age_s: float = _m(0.05, "s", 0.0, 5.0, "a sample older than this is stale: zero speed")
    v_w_rest: float = _m(0.012, "m/s", 0.0, 1.0,
                         "|v_w| at or below this is rest: v_w = 0 (a deadband continuous at its edge, "
                         "full scale kept) and alpha_s, gamma_w are held; keep >= v_max x "
                         "daemon.neutral_tolerance so what arming calls neutral never moves the arm")
    ch0: ChannelCalibration = field(default_factory=ChannelCalibration)
    ch1: ChannelCalibration = field(default_factory=ChannelCalibration)
    ch2: ChannelCalibration = field(default_factory=ChannelCalibration)
    ch3: ChannelCalibration = field(default_factory=ChannelCalibration)

    def __post_init__(self):
        chans = (self.channel_u1, self.channel_u2, self.channel_u3)
        if len(set(chans)) < 3:
            raise ValueError(f"channel_u1, channel_u2, channel_u3 = {', '.join(map(str, chans))}: three different "
                             f"raw channels are needed (one residual motion would drive two of v_w, phi, theta)")
        if self.v_max > 0.0 and self.v_w_rest >= self.v_max:
            raise ValueError(f"v_w_rest ({self.v_w_rest} m/s) must be < v_max ({self.v_max} m/s), "
                             f"or the wrist would never move")

    def channels(self) -> tuple[ChannelCalibration, ...]:
        """Calibrations of raw channels 0..3."""
        return (self.ch0, self.ch1, self.ch2, self.ch3)


def calibrate_channel(quiet_samples, excursion_samples, *, noise_sigmas: float = 4.0,
                      base: ChannelCalibration | None = None) -> ChannelCalibration:
    """Calibrate one channel from recorded raw counts.

    quiet_samples: the channel at rest; neutral = their mean, deadband = noise_sigmas · their standard
    deviation (at least 1 count). excursion_samples: the patient's full comfortable excursions (both
    directions if possible); full_scale = the larger |excursion - neutral| (a robust 99th percentile, so
    a single spike does not set it). Non-finite samples are dropped; too few usable samples, or an
    excursion no larger than the deadband, raise ValueError. Other fields come from `base`.
    """
    base = base or ChannelCalibration()
    quiet = np.asarray(quiet_samples, dtype=float).ravel()
    exc = np.asarray(excursion_samples, dtype=float).ravel()
    quiet, exc = quiet[np.isfinite(quiet)], exc[np.isfinite(exc)]
    if quiet.size < 10:
        raise ValueError(f"need >= 10 finite quiet samples, got {quiet.size}")
    if exc.size < 10:
        raise ValueError(f"need >= 10 finite excursion samples, got {exc.size}")
    neutral = float(np.mean(quiet))
    deadband = max(1.0, noise_sigmas * float(np.std(quiet)))
    full_scale = float(np.percentile(np.abs(exc - neutral), 99.0))
    if not full_scale > deadband * 1.5:
        raise ValueError(f"excursion ({full_scale:.1f} counts) too small against the deadband "
                         f"({deadband:.1f} counts): no usable range")
    return ChannelCalibration(neutral=neutral, deadband=deadband, full_scale=full_scale, gain=base.gain,
                              cutoff_hz=base.cutoff_hz, saturation=base.saturation,
                              valid_min=base.valid_min, valid_max=base.valid_max)


@njit(cache=True)
def normalise_scalar(raw, neutral, deadband, full_scale, gain, saturation):
    """One raw sample -> u (before the low-pass): deadband, rescale, gain, saturate."""
    d = raw - neutral
    ad = abs(d)
    if ad <= deadband:
        return 0.0
    u = math.copysign((ad - deadband) / (full_scale - deadband), d) * gain
    return min(saturation, max(-saturation, u))


@njit(cache=True)
def rest_deadband(v_w, v_rest, v_max):
    """v_w (m/s) with |v_w| <= v_rest as rest (0), rescaled beyond so v_max stays v_max (continuous)."""
    av = abs(v_w)
    if av <= v_rest:
        return 0.0
    return math.copysign((av - v_rest) * v_max / (v_max - v_rest), v_w)


@njit(cache=True)
def lowpass_alpha(cutoff_hz, dt):
    """Smoothing factor of y += alpha·(x - y) for a first-order low-pass at cutoff_hz over dt (exact)."""
    if cutoff_hz <= 0.0:
        return 1.0
    return 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * dt)


def normalise(raw, cal: ChannelCalibration = ChannelCalibration()) -> np.ndarray:
    """Vectorised `normalise_scalar` (no low-pass, no validity check): raw counts -> u."""
    raw = np.asarray(raw, dtype=float)
    d = raw - cal.neutral
    u = np.where(np.abs(d) <= cal.deadband, 0.0,
                 np.copysign((np.abs(d) - cal.deadband) / (cal.full_scale - cal.deadband), d) * cal.gain)
    return np.clip(u, -cal.saturation, cal.saturation)
