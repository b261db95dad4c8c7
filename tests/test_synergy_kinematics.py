"""Forward kinematics, C0 and C1 of armbridge.synergy against the chain of rotations (paper-notes.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from armbridge.synergy import (
    ArmGeometry, c0, c1, c1_branch, direction_angles, direction_vector, forward_kinematics, frames,
    hand_direction, relative_frames, rotation_to_quaternion, wrist_point, wrist_position, wrist_velocity,
)
from armbridge.synergy.converters import shoulder_direction_scalar
from armbridge.synergy.geometry import rot_x, rot_y, rot_z

GEO = ArmGeometry()

# away from the singularities: gamma_e not near 0 (straight arm) and the wrist not near the s1 axis
q_away = st.tuples(
    st.floats(-1.5, 1.5), st.floats(-1.0, 1.0), st.floats(-3.0, 3.0), st.floats(0.4, 2.8),
    st.floats(-1.5, 1.5))
direction = st.tuples(st.floats(-math.pi, math.pi), st.floats(-1.4, 1.4))


def _chain_by_hand(q, a, l):
    """Compose the chain step by step with 4x4 homogeneous transforms, independently of frames()."""
    def rot(r):
        t = np.eye(4)
        t[:3, :3] = r
        return t

    def tx(d):
        t = np.eye(4)
        t[0, 3] = d
        return t
    gs, bs, al, ge, gw = q
    seq = [rot(rot_z(gs)), tx(a), rot(rot_y(bs)), tx(a), rot(rot_x(al)), tx(a), rot(rot_z(-ge / 2)),
           tx(l), rot(rot_z(ge)), tx(l), rot(rot_z(gw))]
    t = np.eye(4)
    points = []
    for m in seq:
        t = t @ m
        points.append(t[:3, 3].copy())
    return points, t


@settings(max_examples=60, deadline=None)
@given(q_away)
def test_fk_matches_homogeneous_chain_and_closed_form(q):
    """frames() equals a 4x4 composition of the chain; the wrist equals A.1 and the hand equals B.4."""
    q = np.array(q)
    fk = forward_kinematics(q, GEO)
    pts, t = _chain_by_hand(q, GEO.a, GEO.l)
    np.testing.assert_allclose(fk["s2"], pts[1], atol=1e-12)
    np.testing.assert_allclose(fk["s3"], pts[3], atol=1e-12)
    np.testing.assert_allclose(fk["elbow"], pts[7], atol=1e-12)
    np.testing.assert_allclose(fk["wrist"], pts[9], atol=1e-12)
    np.testing.assert_allclose(fk["hand"], t[:3, 0], atol=1e-12)
    np.testing.assert_allclose(wrist_position(q, GEO), fk["wrist"], atol=1e-12)
    np.testing.assert_allclose(hand_direction(q), fk["hand"], atol=1e-12)
    # the coupling puts the wrist on the shoulder-to-wrist axis at R = 2a + 2l cos(ge/2) from S2
    r = np.linalg.norm(fk["wrist"] - fk["s2"])
    assert r == pytest.approx(2 * GEO.a + 2 * GEO.l * math.cos(q[3] / 2), rel=1e-12)


def test_fk_is_vectorised_and_quaternions_are_unit():
    """FK broadcasts over leading axes; rotations are orthonormal and convert to unit quaternions."""
    rng = np.random.default_rng(1)
    q = rng.uniform(-1, 1, size=(4, 3, 5))
    pos, rot = frames(q, GEO)
    assert pos.shape == (4, 3, 7, 3) and rot.shape == (4, 3, 7, 3, 3)
    np.testing.assert_allclose(rot @ np.swapaxes(rot, -1, -2), np.broadcast_to(np.eye(3), rot.shape),
                               atol=1e-12)
    quat = rotation_to_quaternion(rot)
    np.testing.assert_allclose(np.linalg.norm(quat, axis=-1), 1.0, atol=1e-12)
    # quaternion back to a matrix reproduces the rotation
    x, y, z, w = np.moveaxis(quat, -1, 0)
    back = np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)
    np.testing.assert_allclose(back, rot, atol=1e-9)
    with pytest.raises(ValueError):
        frames(np.zeros(4))


def _quaternion_matrix(quat):
    x, y, z, w = np.moveaxis(quat, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)


@settings(max_examples=60, deadline=None)
@given(q_away)
def test_wrist_point_is_wrist_position_of_one_pose(q):
    """The scalar form (the daemon's per tick) and the vectorised form are one formula."""
    geo = ArmGeometry(a=0.04, l=0.28)
    p = wrist_point(q, geo)
    assert isinstance(p, tuple) and all(type(c) is float for c in p)
    np.testing.assert_allclose(p, wrist_position(np.array(q), geo), rtol=0, atol=1e-15)


@settings(max_examples=40, deadline=None)
@given(q_away)
def test_relative_frames_compose_back_to_the_chain(q):
    """The /tf chain: each frame relative to its parent; composed from the body frame they give frames()."""
    pos, rot = frames(np.array(q), GEO)
    rel_p, rel_q = relative_frames(q, GEO)
    assert rel_p.shape == (7, 3) and rel_q.shape == (7, 4)
    np.testing.assert_allclose(np.linalg.norm(rel_q, axis=-1), 1.0, atol=1e-12)
    t_r, t_p = np.eye(3), np.zeros(3)
    for i in range(7):
        t_p = t_p + t_r @ rel_p[i]
        t_r = t_r @ _quaternion_matrix(rel_q[i])
        # rotation_to_quaternion's square roots lose digits near half turns (alpha_s up to 3 rad here),
        # and the composed positions carry that error
        np.testing.assert_allclose(t_p, pos[i], atol=1e-7)
        np.testing.assert_allclose(t_r, rot[i], atol=1e-7)


@settings(max_examples=150, deadline=None)
@given(q_away, st.floats(0.01, 0.3), direction)
def test_c0_rates_move_the_wrist_along_the_commanded_velocity(q, v_w, d):
    """Central finite differences of FK along C0's rates equal v_W·(cos φ cos ϑ, sin φ cos ϑ, -sin ϑ)."""
    phi, theta = d
    q = np.array(q)
    rates = c0(q, v_w, phi, theta, GEO)
    assert rates.shape == (3,)
    qd = np.zeros(5)
    qd[[0, 1, 3]] = rates
    h = 1e-6
    fd = (wrist_position(q + h * qd, GEO) - wrist_position(q - h * qd, GEO)) / (2 * h)
    want = v_w * direction_vector(phi, theta)
    np.testing.assert_allclose(fd, want, rtol=1e-6, atol=1e-6 * v_w)
    # and A.2 (the analytic forward velocity) agrees to rounding
    np.testing.assert_allclose(wrist_velocity(q, qd, GEO), want, rtol=1e-9, atol=1e-12)


def test_c0_broadcasts():
    """c0 broadcasts q (...,5) against scalar or array signals and returns last axis 3."""
    q = np.tile([0.1, 0.2, 0.0, 1.5, 0.0], (7, 1))
    out = c0(q, np.linspace(0, 0.1, 7), 0.3, -0.2, GEO)
    assert out.shape == (7, 3)
    np.testing.assert_allclose(out[0], 0.0)
    np.testing.assert_allclose(out[3], c0(q[3], 0.05, 0.3, -0.2, GEO), rtol=1e-15)
    assert c0(q[:, None, :], 0.1, np.zeros((7, 4)), 0.0, GEO).shape == (7, 4, 3)


@settings(max_examples=150, deadline=None)
@given(q_away, direction)
def test_c1_points_the_hand_along_the_commanded_direction(q, d):
    """With alpha_s, gamma_w from C1 (either branch), the FK hand direction is (φ, ϑ)'s unit vector."""
    phi, theta = d
    q = np.array(q)
    # away from the hand-on-the-axis singularity, where acos(x1) loses half the digits
    x1 = shoulder_direction_scalar(q[0], q[1], phi, theta)[0]
    assume(abs(x1) < 1 - 1e-6)
    al, gw = c1(q, phi, theta)
    q2 = q.copy()
    q2[2], q2[4] = al, gw
    want = direction_vector(phi, theta)
    np.testing.assert_allclose(forward_kinematics(q2, GEO)["hand"], want, atol=1e-9)
    # the other branch points the same way
    q3 = q.copy()
    q3[2], q3[4] = al + math.pi, -(gw + q[3] / 2) - q[3] / 2
    np.testing.assert_allclose(hand_direction(q3), want, atol=1e-9)


def _wide_geometry():
    from armbridge.synergy import JointLimit, JointLimits
    big = JointLimit(-2 * math.pi, 2 * math.pi, 1.0, 4.0)
    return ArmGeometry(limits=JointLimits(s1=big, s2=big, s3=big, e=JointLimit(0.1, 3.0, 1.0, 4.0),
                                          w=big, s4=big))


@settings(max_examples=100, deadline=None)
@given(q_away, direction)
def test_c1_branch_is_continuous_with_the_present_state(q, d):
    """The branch-aware C1 returns the candidate nearest the present (alpha_s, gamma_w), 2π-wrapped."""
    phi, theta = d
    geo = _wide_geometry()
    q = np.array(q)
    (al, gw), br, undefined, clamped = c1_branch(q, phi, theta, geo)
    assert not clamped
    q2 = q.copy()
    q2[2], q2[4] = al, gw
    if not undefined:
        np.testing.assert_allclose(hand_direction(q2), direction_vector(phi, theta), atol=1e-9)
        # no other 2π-equivalent of either branch is closer to the present state
        a0, g0 = c1(q, phi, theta)
        cands = [(a0 + k * 2 * math.pi, g0) for k in (-2, -1, 0, 1, 2)] + \
                [(a0 + math.pi + k * 2 * math.pi, -g0 - q[3]) for k in (-2, -1, 0, 1, 2)]
        best = min(abs(a - q[2]) + abs(g - q[4]) for a, g in cands
                   if -2 * math.pi <= a <= 2 * math.pi)
        assert abs(al - q[2]) + abs(gw - q[4]) <= best + 1e-9
    # a small move of the command moves the branch result a little (continuity)
    (al2, gw2), _, und2, _ = c1_branch(q2, phi + 1e-4, theta, geo)
    if not (undefined or und2):
        assert abs(al2 - al) < 0.05 and abs(gw2 - gw) < 0.05


def test_c1_branch_respects_limits_and_reports_clamping():
    """A branch outside the wrist's range loses to the one inside; no admissible branch -> clamped."""
    q = np.array([0.0, 0.0, 0.0, 1.0, 0.0])
    # a direction whose principal alpha_s is 3.1 rad: outside S3's ±3.0 (and so is 3.1 - 2π); the other
    # branch (alpha_s + π ≡ -0.04 rad, gamma_w = -acos(x1) - gamma_e/2 = -1.3 rad) is inside
    g = 0.8
    h1 = np.array([math.cos(g), math.cos(3.1) * math.sin(g), math.sin(3.1) * math.sin(g)])
    phi, theta = direction_angles(h1)  # gamma_s = beta_s = 0: shoulder frame = world frame
    (al, gw), br, und, cl = c1_branch(q, phi, theta, GEO)
    assert int(br) == 1 and not cl
    assert al == pytest.approx(3.1 - math.pi, abs=1e-9)
    assert GEO.limits.w.pos_min <= gw <= GEO.limits.w.pos_max
    q2 = q.copy()
    q2[2], q2[4] = al, gw
    np.testing.assert_allclose(hand_direction(q2), direction_vector(phi, theta), atol=1e-9)
    # pointing straight back: acos(x1) = π -> both branches need |gamma_w| > 2.6: clamped and reported
    (al, gw), br, und, cl = c1_branch(q, math.pi, 0.0, GEO)
    assert cl and GEO.limits.w.pos_min <= gw <= GEO.limits.w.pos_max


def test_c1_branch_holds_alpha_when_the_hand_is_on_the_shoulder_to_wrist_axis():
    """|x1| ≈ 1: alpha_s is undefined, the present alpha_s is held and gamma_w = -gamma_e/2."""
    q = np.array([0.3, -0.2, 1.234, 1.2, 0.4])
    # the direction of the shoulder-to-wrist axis in the world: R_z(gs) R_y(bs) x
    phi, theta = direction_angles(np.array([math.cos(0.3) * math.cos(-0.2), math.sin(0.3) * math.cos(-0.2),
                                            math.sin(0.2)]))
    (al, gw), br, und, cl = c1_branch(q, phi, theta, GEO)
    assert bool(und)
    assert al == pytest.approx(1.234)
    assert gw == pytest.approx(-0.6, abs=1e-6)
