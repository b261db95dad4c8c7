"""Signal mapping of armbridge.synergy: calibration, deadband/gain/saturation, low-pass, bad samples."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from _synergy_sim import raw_from_u

from armbridge.synergy import (
    ChannelCalibration, SignalMapping, SynergyConfig, SynergyInputs, SynergyState, calibrate_channel,
    normalise, step,
)

Q = (0.0, -0.3, 0.5, 1.6, 0.2)


def _inp(raw, age=0.002, dt=0.01, sel=1, active=True, q=Q):
    return SynergyInputs(dt_s=dt, q_measured=q, raw_channels=raw, sample_age_s=age, selector=sel,
                         active=active)


def test_default_mapping_follows_the_interface_convention():
    """raw = 32768 + u·16384 gives u back; v_w = 0.15·max(u1, 0) less the rest deadband (v_w_rest, rescaled
    to keep full scale), phi = u2·π/2, theta = u3·π/2."""
    cfg = SynergyConfig.default()
    out, _ = step(cfg, SynergyState.initial(), _inp(raw_from_u(0.8, -0.5, 0.25)))
    cal = cfg.mapping.ch0
    assert out.signal_valid and out.reason == ""
    d = 0.8 * 16384
    assert out.u[0] == pytest.approx((d - cal.deadband) / (cal.full_scale - cal.deadband), rel=1e-12)
    rest = cfg.mapping.v_w_rest
    assert out.v_w == pytest.approx((0.15 * out.u[0] - rest) * 0.15 / (0.15 - rest), rel=1e-12)
    assert out.phi == pytest.approx(out.u[1] * math.pi / 2, rel=1e-12)
    assert out.theta == pytest.approx(out.u[2] * math.pi / 2, rel=1e-12)
    assert out.u[1] < 0 and out.u[2] > 0
    # negative intensity: no speed unless signed
    out, _ = step(cfg, SynergyState.initial(), _inp(raw_from_u(-0.5, 0, 0)))
    assert out.v_w == 0.0
    signed = dataclasses.replace(cfg, mapping=dataclasses.replace(cfg.mapping, signed_speed=True))
    out, _ = step(signed, SynergyState.initial(), _inp(raw_from_u(-0.5, 0, 0)))
    assert out.v_w < 0


def test_deadband_gain_saturation():
    """Inside the deadband u = 0; just outside it u starts from 0 (continuous); gain scales; |u| saturates."""
    cal = ChannelCalibration(neutral=30000, deadband=100, full_scale=10000, gain=2.0, saturation=1.5)
    u = normalise([30000, 30099, 29901, 30101, 40000, 20000, 60000], cal)
    np.testing.assert_allclose(u[:3], 0.0)
    assert u[3] == pytest.approx(2.0 * 1 / 9900)
    assert u[4] == pytest.approx(1.5) and u[5] == pytest.approx(-1.5) and u[6] == pytest.approx(1.5)


def test_channel_assignment_is_configuration():
    """Swapping channel_u2/channel_u3 swaps which raw channel drives phi and theta."""
    cfg = SynergyConfig.default()
    swapped = dataclasses.replace(cfg, mapping=dataclasses.replace(cfg.mapping, channel_u2=2, channel_u3=3))
    raw = raw_from_u(0.5, 0.2, -0.4, 0.6)
    a, _ = step(cfg, SynergyState.initial(), _inp(raw))
    b, _ = step(swapped, SynergyState.initial(), _inp(raw))
    assert b.phi == pytest.approx(a.theta)      # channel 2 now drives phi
    assert b.theta > 0 and a.phi > 0


def test_lowpass_is_first_order_with_the_configured_cutoff():
    """After a step of u2 the filtered value follows 1 - exp(-2π fc t) (state carried in the state)."""
    fc, dt = 2.0, 0.01
    cfg = SynergyConfig.default()
    mp = cfg.mapping
    cfg = dataclasses.replace(cfg, mapping=dataclasses.replace(
        mp, ch1=dataclasses.replace(mp.ch1, cutoff_hz=fc, deadband=0.0)))
    st = SynergyState.initial()
    _, st = step(cfg, st, _inp(raw_from_u(0, 0, 0)))       # primes the filter at 0
    vals = []
    for _ in range(50):
        out, st = step(cfg, st, _inp(raw_from_u(0, 0.5, 0)))
        vals.append(out.u[1])
    t = dt * np.arange(1, 51)
    np.testing.assert_allclose(vals, 0.5 * (1 - np.exp(-2 * math.pi * fc * t)), rtol=1e-9)
    assert st.filters is not None and st.filters[1] == pytest.approx(vals[-1])


def test_calibration_from_synthetic_recorded_data():
    """calibrate_channel: neutral = mean of quiet, deadband = 4σ of quiet, full scale from the excursion."""
    rng = np.random.default_rng(7)
    quiet = 31000 + rng.normal(0, 25, 2000)
    t = np.linspace(0, 10, 5000)
    excursion = 31000 + 12000 * np.sin(2 * math.pi * 0.3 * t) + rng.normal(0, 25, t.size)
    excursion[100] = 65535  # a spike must not set the range
    excursion[200] = np.nan  # dropped
    cal = calibrate_channel(quiet, excursion)
    assert cal.neutral == pytest.approx(31000, abs=3)
    assert cal.deadband == pytest.approx(100, rel=0.1)
    assert cal.full_scale == pytest.approx(12000, rel=0.02)
    # the calibrated channel maps the patient's full excursion to |u| ≈ 1 and rest to 0
    assert normalise(31000 + 12000, cal) == pytest.approx(1.0, abs=0.02)
    assert normalise(31000 + 30, cal) == 0.0
    with pytest.raises(ValueError, match="quiet"):
        calibrate_channel([1, 2, 3], excursion)
    with pytest.raises(ValueError, match="too small"):
        calibrate_channel(quiet, quiet)


@pytest.mark.parametrize("raw, age, reason", [
    ((float("nan"), 32768, 32768, 32768), 0.002, "raw channel 0 non-finite"),
    ((40000, 0, 32768, 32768), 0.002, "raw channel 1 out of range"),
    ((40000, 32768, 65535, 32768), 0.002, "raw channel 2 out of range"),
    ((40000, 32768, 32768, 32768), 0.08, "stale"),
    ((40000, 32768, 32768, 32768), float("inf"), "age invalid"),
    ((40000, 32768, 32768, 32768), -0.01, "age invalid"),
])
def test_bad_samples_give_zero_speed_and_a_reason(raw, age, reason):
    """Stale, non-finite or out-of-range samples: zero set-points, signal_invalid, a specific reason."""
    cfg = SynergyConfig.default()
    st = SynergyState.initial()
    out, st = step(cfg, st, _inp((40000, 33000, 32768, 32768)))
    for _ in range(10):   # moving first, so zero is not just the acceleration ramp's start
        out, st = step(cfg, st, _inp((40000, 33000, 32768, 32768)))
    assert any(abs(v) > 0 for v in out.qdot_cmd)
    out, st = step(cfg, st, _inp(raw, age=age))
    assert out.qdot_cmd == (0.0,) * 6
    assert out.v_w == 0.0 and not out.signal_valid
    assert out.limit == "signal_invalid" and out.scale == 0.0
    assert reason in out.reason
    assert math.isnan(out.phi)


def test_spare_channel_garbage_is_ignored():
    """A non-finite value on the unmapped channel 3 does not invalidate the signals."""
    out, _ = step(SynergyConfig.default(), SynergyState.initial(),
                  _inp((40000, 32768, 32768, float("nan"))))
    assert out.signal_valid and out.v_w > 0


def test_staleness_bound_is_configurable():
    """max_age_s is configuration (default 50 ms)."""
    cfg = SynergyConfig.default()
    assert cfg.mapping.max_age_s == 0.05
    lax = dataclasses.replace(cfg, mapping=dataclasses.replace(cfg.mapping, max_age_s=0.2))
    assert not step(cfg, SynergyState.initial(), _inp(raw_from_u(0.5, 0, 0), age=0.1))[0].signal_valid
    assert step(lax, SynergyState.initial(), _inp(raw_from_u(0.5, 0, 0), age=0.1))[0].signal_valid


def test_mapping_rejects_inconsistent_calibration():
    """A deadband not below full scale, or a bad valid window, is a ValueError (the loader reports it)."""
    with pytest.raises(ValueError, match="deadband"):
        ChannelCalibration(deadband=20000, full_scale=16384)
    with pytest.raises(ValueError, match="valid_min"):
        ChannelCalibration(valid_min=5000, valid_max=4000)
    assert SignalMapping().channels()[0] == ChannelCalibration()


def test_two_signals_on_one_raw_channel_is_a_config_error_naming_the_keys():
    """channel_u1 = channel_u2 (a copy-paste slip in rig.toml): one residual motion would drive both the
    wrist's speed and its azimuth. Refused with the file, the table and the channels; three different
    channels load. (Base: `--check-config` accepted it.)"""
    from armbridge.config import ConfigError, build
    from armbridge.synergy.config import SynergyConfig

    with pytest.raises(ConfigError, match=r"rig\.toml.*channel_u1, channel_u2, channel_u3 = 0, 0, 2"):
        build(SynergyConfig, {"mapping": {"channel_u1": 0, "channel_u2": 0, "channel_u3": 2}}, "rig.toml", "synergy")
    cfg = build(SynergyConfig, {"mapping": {"channel_u1": 3, "channel_u2": 1, "channel_u3": 2}}, "rig.toml", "synergy")
    assert (cfg.mapping.channel_u1, cfg.mapping.channel_u2, cfg.mapping.channel_u3) == (3, 1, 2)
