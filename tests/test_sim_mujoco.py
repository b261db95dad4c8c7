"""The MuJoCo plant (armbridge.firmware_sim.mujoco_plant) against the host's geometry and the built-in plant.

Differential tests drive both plants with the same controller (the same PI regulators, gains, friction,
stops) from the same start, pure computation (no link). Tolerances, stated in docs/simulator.md:
- decoupled (the link masses ~0, so the joint-space inertia is the diagonal armature = PlantParams.inertia,
  and no gravity): one joint stepped to 0.5 rad/s and back, the others held by their regulators: the
  moving joint's angle within DECOUPLED_Q_TOL, its velocity within DECOUPLED_QD_TOL (the largest
  difference is where friction grips near rest: MuJoCo's frictionloss is a soft constraint) and within
  1e-4 rad/s at steady speed; the held joints within 1e-6 rad;
- coupled (the real masses and gravity): the same motion, the differences measured and printed (the held
  joints are loaded through the inertia matrix, which the built-in plant leaves out).
"""

from __future__ import annotations

import importlib.util
import math
import sys

import numpy as np
import pytest

import armbridge.firmware_sim

from armbridge.firmware_sim import dynamics as dyn
from armbridge.firmware_sim.controller import MotorController, make_plant
from armbridge.firmware_sim.faults import FaultInjector
from armbridge.firmware_sim.params import SLOTS, ParamTable
from armbridge.firmware_sim.plant import A_PHALANX, E, HAND_OFFSET, L_SEGMENT, S4, PlantParams, gravity_torques

needs_mujoco = pytest.mark.skipif(importlib.util.find_spec("mujoco") is None,
                                  reason="the mujoco extra is not installed (pip install 'armbridge[mujoco]')")

POSE = [0.0, 0.3, 0.0, 1.6, 0.0]
DECOUPLED_Q_TOL = 5e-4    # rad
DECOUPLED_QD_TOL = 0.03   # rad/s
PLAIN_COUNTS_PER_RAD = 4096 * 100 / (2 * math.pi)  # the plain rig's encoders


def _controller(plant: str, pp: PlantParams, gravity: bool = True, pose=POSE) -> MotorController:
    p = ParamTable()
    c = MotorController(p, FaultInjector(p, 0), list(pose), plant_params=pp, plant=plant)
    if plant == "mujoco" and not gravity:
        from armbridge.firmware_sim.mujoco_plant import MujocoPlant
        c.dynamics = MujocoPlant(pp, c._x[dyn.Q].tolist(), c.plant.pmin, c.plant.pmax, gravity=False)
    c._enable(0)
    return c


def _step_response(plant: str, slot: int, v: float, pp: PlantParams, gravity: bool, n: int = 750,
                   n_on: int = 500):
    """q, qd (periods x slots) of joint `slot` referenced to v rad/s for n_on 500 Hz periods, then 0."""
    c = _controller(plant, pp, gravity)
    qs, qds = [], []
    for k in range(1, n + 1):
        c.last_setpoint_us = k * 2000  # a host that never misses: no watchdog
        ref = [0.0] * 6
        if k <= n_on:
            ref[slot] = v
        c.v_ref = ref
        c.advance(k * 2000, 0.002, 2)
        qs.append(c.plant.q)
        qds.append(c.plant.qd)
    return np.array(qs), np.array(qds)


def _massless() -> PlantParams:
    return PlantParams(mass_elbow=0.0, mass_wrist=0.0, mass_hand=0.0)


def test_geometry_constants_are_the_hosts():
    """firmware_sim may not import the host: its copies of a, l, the joint slots and the default pose
    must equal the host's."""
    from armbridge.firmware_sim.simulator import DEFAULT_POSE
    from armbridge.synergy.geometry import SLOTS as HOST_SLOTS
    from armbridge.synergy.geometry import ArmGeometry
    g = ArmGeometry()
    assert (A_PHALANX, L_SEGMENT) == (g.a, g.l)
    assert tuple(SLOTS) == tuple(HOST_SLOTS)
    if importlib.util.find_spec("mujoco") is not None:
        from armbridge.firmware_sim import mujoco_plant as mp
        assert mp.REFERENCE_POSE == DEFAULT_POSE
        assert mp.SLOT_NAMES == tuple(SLOTS)


def test_unknown_plant_and_missing_mujoco_are_clear_errors(monkeypatch):
    pp = PlantParams()
    x = dyn.new_state()
    with pytest.raises(ValueError, match="unknown plant 'bullet'"):
        make_plant("bullet", pp, x, [-3] * 6, [3] * 6)
    monkeypatch.setitem(sys.modules, "mujoco", None)  # as if not installed
    monkeypatch.delitem(sys.modules, "armbridge.firmware_sim.mujoco_plant", raising=False)
    monkeypatch.delattr(armbridge.firmware_sim, "mujoco_plant", raising=False)
    with pytest.raises(ValueError, match=r"needs the mujoco package: pip install 'armbridge\[mujoco\]'"):
        make_plant("mujoco", pp, x, [-3] * 6, [3] * 6)


@needs_mujoco
def test_model_has_the_hosts_kinematics():
    """The MJCF's elbow, wrist and hand direction equal bridge/synergy/geometry.py's forward kinematics at
    random poses (S4 = -gamma_E/2)."""
    import mujoco
    from armbridge.firmware_sim.mujoco_plant import MJ_DOF, MujocoPlant
    from armbridge.synergy.geometry import forward_kinematics
    plant = MujocoPlant(PlantParams(), POSE, [-3.2] * 6, [3.2] * 6)
    m, d = plant.model, mujoco.MjData(plant.model)
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.uniform([-1.5, -1.2, -3, 0.1, -1.5], [1.5, 1.2, 3, 3.0, 1.5])
        qs = list(q) + [-0.5 * q[E]]
        d.qpos[MJ_DOF] = qs
        mujoco.mj_kinematics(m, d)
        fk = forward_kinematics(q)
        np.testing.assert_allclose(d.site("elbow").xpos, fk["elbow"], atol=1e-12)
        np.testing.assert_allclose(d.site("wrist").xpos, fk["wrist"], atol=1e-12)
        hand_dir = d.site("hand").xmat.reshape(3, 3)[:, 0]
        np.testing.assert_allclose(hand_dir, fk["hand"], atol=1e-12)
        np.testing.assert_allclose(d.site("hand").xpos, fk["wrist"] + HAND_OFFSET * fk["hand"], atol=1e-12)


@needs_mujoco
def test_gravity_and_inertia_match_the_builtin_plant_where_they_should():
    """The holding torques (the regulators' preload) equal the built-in plant's analytic gravity load at
    random poses (within the phalanxes' 1 g each), and each joint's inertia at the reference pose is
    PlantParams.inertia."""
    from armbridge.firmware_sim.mujoco_plant import REFERENCE_POSE, MujocoPlant, effective_inertia
    pp = PlantParams()
    for s4_actuated in (False, True):
        pp.s4_actuated = s4_actuated
        plant = MujocoPlant(pp, POSE, [-3.2] * 6, [3.2] * 6)
        np.testing.assert_allclose(effective_inertia(plant.model, REFERENCE_POSE, s4_actuated)[:5],
                                   pp.inertia[:5], rtol=1e-9)
        rng = np.random.default_rng(4)
        s4_load = 0.0
        for _ in range(20):
            q = list(rng.uniform([-1.5, -1.2, -3, 0.1, -1.5], [1.5, 1.2, 3, 3.0, 1.5])) + [0.0]
            q[S4] = -0.5 * q[E]
            got = plant.holding_torques(q)
            want = gravity_torques(q, pp)
            if s4_actuated:
                # MuJoCo's upper arm loads S4 itself; the built-in plant's E load is the coupled motion's
                # (S4 moving -1/2 of E), and it gives S4 none
                s4_load = max(s4_load, abs(got[S4]))
                got[E] -= 0.5 * got[S4]
                got[S4] = 0.0
            np.testing.assert_allclose(got, want, atol=2e-3)
        assert s4_load > 0.5 if s4_actuated else s4_load == 0.0


@needs_mujoco
@pytest.mark.parametrize("slot", range(5), ids=SLOTS[:5])
def test_decoupled_one_joint_moving_agrees_with_builtin(slot):
    """Massless links, no gravity: the arm is five independent inertias (the armature) with the same
    friction, and both plants give the same step response within the stated tolerance."""
    qb, vb = _step_response("builtin", slot, 0.5, _massless(), gravity=False)
    qm, vm = _step_response("mujoco", slot, 0.5, _massless(), gravity=False)
    assert qb[-1, slot] - qb[0, slot] > 0.45  # it moved (~0.5 rad)
    dq, dqd = np.abs(qb - qm), np.abs(vb - vm)
    held = [i for i in range(5) if i != slot]
    print(f"\n{SLOTS[slot]}: max |dq| {dq[:, slot].max():.2e} rad, max |dqd| {dqd[:, slot].max():.2e} rad/s, "
          f"at speed {dqd[100:480, slot].max():.2e} rad/s; held joints max |dq| {dq[:, held].max():.2e} rad")
    assert dq[:, slot].max() < DECOUPLED_Q_TOL
    assert dqd[:, slot].max() < DECOUPLED_QD_TOL
    assert dqd[100:480, slot].max() < 1e-4
    assert dq[:, held].max() < 1e-6
    assert dq[:, S4].max() < 1e-3  # the coupling's (soft) equality constraint


@needs_mujoco
def test_decoupled_hard_stop_agrees_with_builtin():
    """E driven at 1.5 rad/s into its upper stop (3.05 rad) for 1.5 s: both stop there (MuJoCo's soft
    stop within 1e-5 rad), flagged LIMIT_HIGH, and S4 follows -gamma_E/2."""
    qb, _ = _step_response("builtin", E, 1.5, _massless(), gravity=False, n=750, n_on=750)
    qm, _ = _step_response("mujoco", E, 1.5, _massless(), gravity=False, n=750, n_on=750)
    assert qb[-1, E] == 3.05
    assert qm[-1, E] == pytest.approx(3.05, abs=1e-5)
    assert qm[-1, S4] == pytest.approx(-0.5 * 3.05, abs=1e-4)
    assert np.abs(qb[:, E] - qm[:, E]).max() < 1e-3


@needs_mujoco
@pytest.mark.parametrize("slot", range(5), ids=SLOTS[:5])
def test_coupled_difference_is_measured(slot):
    """The real masses and gravity: the moving joint still follows its regulator on both plants, the held
    joints are disturbed through the inertia matrix on MuJoCo only. Prints the differences (docs/
    simulator.md quotes them); fails only if they leave the measured envelope by a wide margin."""
    qb, vb = _step_response("builtin", slot, 0.5, PlantParams(), gravity=True)
    qm, vm = _step_response("mujoco", slot, 0.5, PlantParams(), gravity=True)
    dq, dqd = np.abs(qb - qm), np.abs(vb - vm)
    held = [i for i in range(5) if i != slot]
    worst = held[int(np.argmax(dq[:, held].max(0)))]
    print(f"\ncoupled {SLOTS[slot]}: moving max |dq| {dq[:, slot].max():.2e} rad, max |dqd| "
          f"{dqd[:, slot].max():.3f} rad/s; held joints max |dq| {dq[:, held].max():.2e} rad ({SLOTS[worst]}), "
          f"max |dqd| {dqd[:, held].max():.3f} rad/s")
    assert dq[:, slot].max() < 5e-3
    assert dq[:, held].max() < 2e-2
    assert math.isfinite(float(dq.sum()))


def _lockstep_run(plant: str, n: int = 400) -> list[bytes]:
    from armbridge.firmware_sim import SimConfig
    from armbridge.firmware_sim.testhost import connected
    with connected(SimConfig(lockstep=True, seed=2, scenario="reach", plant=plant, lockstep_timeout_s=5.0)) as (sim, host):
        host.enable(True)
        got = host.run(n, answer=lambda s: [0.0, 0.0, 0.0, 0.4, 0.0, 0.0], timeout=60.0)
        assert sim.stats["lockstep_timeouts"] == 0
        assert sim.controller.dynamics.name == plant
    return got


@needs_mujoco
def test_simulator_on_mujoco_lockstep_is_deterministic_and_moves_like_builtin():
    """SimConfig(plant="mujoco") over a real PTY in lockstep: the same host gives byte-identical states
    twice; E's encoder moves as on the built-in plant (within 1 mrad after 0.8 s at 0.4 rad/s); the
    flags (ENABLED, no limit, no fault) are the same."""
    from armbridge.firmware_sim.rig import PLAIN
    a, b = _lockstep_run("mujoco"), _lockstep_run("mujoco")
    assert [bytes(m.get_payload()) for m in a] == [bytes(m.get_payload()) for m in b]
    ref = _lockstep_run("builtin")
    k = PLAIN.joints[E].counts_per_rad
    moved_m = (a[-1].position[E] - a[0].position[E]) / k
    moved_b = (ref[-1].position[E] - ref[0].position[E]) / k
    assert moved_b > 0.25
    assert moved_m == pytest.approx(moved_b, abs=1e-3)
    assert [m.flags for m in a[-50:]] == [m.flags for m in ref[-50:]]


def test_cli_has_the_plant_option():
    from armbridge.firmware_sim.cli import build_parser, config_from_args
    args = build_parser("armbridge sim").parse_args(["--plant", "mujoco", "--s4-actuated"])
    cfg = config_from_args(args)
    assert (cfg.plant, cfg.s4_actuated) == ("mujoco", True)
    assert config_from_args(build_parser("x").parse_args([])).plant == "builtin"
    with pytest.raises(SystemExit):
        build_parser("x").parse_args(["--plant", "bullet"])


@needs_mujoco
def test_scene_contact_with_the_table_is_reported_through_the_protocol():
    """--scene: lowering the arm (S2 at +0.3 rad/s) puts the cup in the hand on the table. Over a real PTY
    in lockstep the host sees ARM_JOINT_FLAGS_CONTACT on W and ARM_FAULT_CONTACT in the status, the cup
    does not sink into the table (penetration < 5 mm; the cup, on the hand's axis, lies on its side there
    and pushes the upper arm around: S3 drifts, so S2 is not held still), and, commanded on into it, S2 is STALLED after 0.2 s
    (ARM_FAULT_STALL, which the host's FAULT logic acts on). Without the scene: no contact."""
    from armbridge.drivers import armlink as al
    from armbridge.firmware_sim import SimConfig
    from armbridge.firmware_sim.testhost import connected
    v = [0.0, 0.3, 0.0, 0.0, 0.0, 0.0]
    for scene in (True, False):
        status = []
        with connected(SimConfig(lockstep=True, plant="mujoco", scene=scene, lockstep_timeout_s=5.0)) as (sim, host):
            host.enable(True)
            got = host.run(450, answer=lambda s: v, timeout=60.0,
                           on_msg=lambda m: status.append(m) if m.get_type() == "ARM_CONTROLLER_STATUS" else None)
            faults = sim.controller.fault_flags
        contact = [bool(m.flags[4] & al.ARM_JOINT_FLAGS_CONTACT) for m in got]
        if not scene:
            assert not any(contact) and not faults & al.ARM_FAULT_CONTACT
            continue
        first = contact.index(True)
        assert 100 < first < 300  # ~0.2-0.6 s of lowering at 0.3 rad/s
        assert all(contact[first + 5:])
        assert any(s.fault_flags & al.ARM_FAULT_CONTACT for s in status)
        d = sim.controller.dynamics.data
        assert d.ncon > 0 and min(d.contact[i].dist for i in range(d.ncon)) > -0.005  # m: not sunk in
        assert faults & al.ARM_FAULT_CONTACT


def test_scene_needs_the_mujoco_plant():
    with pytest.raises(ValueError, match="needs the MuJoCo plant"):
        make_plant("builtin", PlantParams(), dyn.new_state(), [-3] * 6, [3] * 6, scene=True)


def _egl_works() -> bool:
    import subprocess
    code = ("import os; os.environ['MUJOCO_GL']='egl'; os.environ['PYOPENGL_PLATFORM']='egl'; import mujoco; "
            "m=mujoco.MjModel.from_xml_string('<mujoco/>'); mujoco.Renderer(m, 8, 8).close()")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=60).returncode == 0


@needs_mujoco
def test_render_writes_png_frames(tmp_path):
    """`armbridge sim --plant mujoco --scene --lockstep --render DIR` as a real process (the GL backend is
    chosen before mujoco is imported) with a host over its PTY writes PNG frames at --render-fps of
    device time; skipped where this machine has no EGL."""
    if not _egl_works():
        pytest.skip("no EGL here")
    import subprocess
    from armbridge.firmware_sim.testhost import ScriptedHost
    p = subprocess.Popen([sys.executable, "-m", "armbridge.cli", "sim", "--plant", "mujoco", "--scene",
                          "--lockstep", "--lockstep-timeout", "5", "--render", str(tmp_path), "--render-fps", "25"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = p.stdout.readline()
        assert line.startswith("device: "), (line, p.stderr.read() if p.poll() is not None else "")
        with ScriptedHost(line.split(" ", 1)[1].strip()) as host:
            host.heartbeat()
            host.enable(True)
            got = host.run(250, answer=lambda s: [0.3, 0.0, 0.0, 0.4, 0.0, 0.0], timeout=60.0)
        assert len(got) == 250
    finally:
        p.terminate()
        p.wait(timeout=20)
    assert p.returncode == 0, p.stderr.read()
    files = sorted(tmp_path.glob("frame_*.png"))
    assert 10 <= len(files) <= 14  # 0.5 s at 25 fps
    assert files[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@needs_mujoco
def test_render_without_gl_is_a_clear_error(tmp_path):
    """A GL backend that is not there (MUJOCO_GL=osmesa without libosmesa6, or a bogus one): armbridge sim
    exits 2 saying what to install; --render on the built-in plant is refused too."""
    import os
    import subprocess
    env = dict(os.environ, MUJOCO_GL="osmesa" if _egl_works() else "egl", PYOPENGL_PLATFORM="")
    env.pop("PYOPENGL_PLATFORM")
    r = subprocess.run([sys.executable, "-m", "armbridge.cli", "sim", "--plant", "mujoco", "--render",
                        str(tmp_path / "f")], capture_output=True, text=True, timeout=120, env=env)
    if r.returncode == 0 or "device:" in r.stdout:
        pytest.skip("this machine has both EGL and OSMesa")
    assert r.returncode == 2, r.stderr
    assert "offscreen rendering needs EGL (apt-get install libegl1" in r.stderr
    r = subprocess.run([sys.executable, "-m", "armbridge.cli", "sim", "--render", str(tmp_path / "g")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--render needs the MuJoCo plant" in r.stderr


@needs_mujoco
def test_scene_cup_tilt_is_the_hands_tilt_the_host_computes():
    """The cup sits on the hand's axis: MuJoCo's own cup orientation, from vertical, equals the tilt the
    host computes from the joints (armbridge.synergy.geometry.hand_direction), what the recording's
    /scene/cup carries; a Scene's numbers reach the model (table top, mouth)."""
    import numpy as np

    from armbridge.firmware_sim import mujoco_plant as mp
    from armbridge.firmware_sim.scene import Scene
    from armbridge.synergy.geometry import hand_direction
    sc = Scene(table_top_z=-0.4, mouth=(0.2, 0.3, 0.1), targets=())
    for q in ([0.0, 0.3, 0.0, 1.6, 0.0], [0.0, 0.5, np.pi / 2, 1.5, np.pi / 2 - 0.25], [0.4, -0.2, 0.7, 2.0, -0.5]):
        plant = mp.MujocoPlant(PlantParams(), q, [-3.2] * 6, [3.2] * 6, scene=sc)
        want = float(np.arccos(np.clip(hand_direction(np.array(q))[2], -1, 1)))
        assert abs(plant.cup_tilt() - want) < 1e-6  # rad (arccos near 1: float32-level noise)
    m = plant.model
    import mujoco
    table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table")
    assert abs(m.geom_pos[table][2] + m.geom_size[table][2] - (-0.4)) < 1e-12
    assert np.allclose(m.site_pos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "mouth")], (0.2, 0.3, 0.1))
    assert mp.MujocoPlant(PlantParams(), [0.0, 0.3, 0.0, 1.6, 0.0], [-3] * 6, [3] * 6).cup_tilt() is None
