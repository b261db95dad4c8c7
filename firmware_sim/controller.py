"""The motor-controller firmware: set-points, watchdog, enable/disable/e-stop, status, PARAM protocol.

One `MotorController` owns the regulators, the plant and the encoders. The simulator hands it every
decoded message (`handle`) and advances it one stream period at a time (`advance`); it returns the
messages to send. Time is integer microseconds of device time. No I/O here.

State machine (ARM_CONTROLLER_STATE): DISABLED --enable--> ENABLED; any --e-stop--> ESTOP (latched);
a firmware fault --> FAULT (latched); disable from any state clears the latches (then enable again).
Outside ENABLED the torque is off and the holding brakes hold every joint (velocity 0).

Encoder calibration: set-points are joint rad/s. The controller turns them into motor references with
its own calibration (as flashed; reported read-only as the ENC_* parameters), so a joint moves at
v * k_own / k_mounted (k: signed counts per joint radian): the commanded way when the firmware was
flashed for the rig it drives, the wrong way or speed when not (the regulators and the plant run in true
joint space; the reference scale is that ratio).

Watchdog: no valid set-point for WD_TIMEOUT_MS -> a stop of category 1 (SS1): the references ramp to
zero at AMAX_<joint>, and once they are zero and the joints are at rest (|v| < WD_REST_V, or WD_HOLD_S
after the ramp at the latest) the holding brakes engage. The next valid set-point releases them.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from typing import Sequence

from armbridge.drivers import armlink as al
from armbridge.drivers.names import MOTOR_CONTROLLER
from armbridge.firmware_sim import dynamics as dyn
from armbridge.firmware_sim.faults import JUMP_COUNTS, JUMP_PERIOD_FRAMES, FaultInjector
from armbridge.firmware_sim.params import SLOTS, ParamError, ParamTable
from armbridge.firmware_sim.plant import N_JOINTS, S4, Encoders, Plant, PlantParams
from armbridge.firmware_sim.rig import PLAIN, JointEncoder

log = logging.getLogger(__name__)

WD_REST_V = 0.01   # rad/s
WD_HOLD_S = 0.05   # s
PARAMS_PER_PERIOD = 2  # PARAM_VALUE frames trickled per stream period while answering a list request

_F_ENABLED, _F_LOW, _F_HIGH = al.ARM_JOINT_FLAGS_ENABLED, al.ARM_JOINT_FLAGS_LIMIT_LOW, al.ARM_JOINT_FLAGS_LIMIT_HIGH
_F_SAT, _F_STALLED = al.ARM_JOINT_FLAGS_TORQUE_SATURATED, al.ARM_JOINT_FLAGS_STALLED
_F_ENC, _F_WATCHDOG = al.ARM_JOINT_FLAGS_ENCODER_FAULT, al.ARM_JOINT_FLAGS_WATCHDOG
DISABLED, ENABLED, ESTOP, FAULT = (al.ARM_CONTROLLER_STATE_DISABLED, al.ARM_CONTROLLER_STATE_ENABLED,
                                   al.ARM_CONTROLLER_STATE_ESTOP, al.ARM_CONTROLLER_STATE_FAULT)


class AnswerTiming:
    """Per period, how old the host's answer in force is when a state is sampled (pure, no I/O).

    lag of state k = k - the state answered by the set-point in force (1: the answer to the previous
    state arrived in time). Periods are held as pending until the next set-point arrives and then
    committed, so the periods after the host's last set-point (it stopped, or this run ends) are not
    counted as late: they are `pending`. `unanswered`: states no applied set-point ever answered (the
    host skipped them, or they were lost), counted when a later answer arrives."""

    def __init__(self) -> None:
        self.lag: Counter[int] = Counter()
        self._pending: Counter[int] = Counter()
        self.unanswered = 0
        self.last_answered: int | None = None

    def on_setpoint(self, state_seq: int) -> None:
        last = self.last_answered
        if last is None or state_seq > last:
            if last is not None:
                self.unanswered += state_seq - last - 1
            self.last_answered = state_seq
        if self._pending:
            self.lag.update(self._pending)
            self._pending.clear()

    def on_state(self, seq: int) -> None:
        if self.last_answered is not None:
            self._pending[seq - self.last_answered] += 1

    def summary(self) -> dict:
        n = sum(self.lag.values())
        return {"periods": n, "in_time": self.lag.get(1, 0), "late": n - self.lag.get(1, 0),
                "lag_max": max(self.lag) if self.lag else None, "unanswered": self.unanswered,
                "pending": sum(self._pending.values()),
                "lag_counts": {str(k): v for k, v in sorted(self.lag.items())}}


PLANTS = ("builtin", "mujoco")


def make_plant(name: str, params: PlantParams, x, pmin, pmax, scene=False):
    """The plant called `name` (PLANTS) on the kernel state x (its rows Q, QD, AT_LOW, AT_HIGH hold the
    start); `scene` (True or an armbridge.firmware_sim.scene.Scene): MuJoCo's table, cup, mouth and
    targets. ValueError for an unknown name, for "mujoco" without the mujoco package, or for a scene on the built-in plant."""
    if scene and name != "mujoco":
        raise ValueError("a scene (table, cup, contacts) needs the MuJoCo plant (--plant mujoco)")
    if name == "builtin":
        return dyn.BuiltinPlant(params)
    if name == "mujoco":
        try:  # mujoco is an optional extra, imported only when asked for
            from armbridge.firmware_sim import mujoco_plant
        except ImportError as err:
            raise ValueError("the MuJoCo plant needs the mujoco package: pip install 'armbridge[mujoco]' "
                             f"(or 'mujoco>=4.0,<4.1') ({err})") from err
        return mujoco_plant.MujocoPlant(params, x[dyn.Q].tolist(), pmin, pmax, scene=scene)
    raise ValueError(f"unknown plant {name!r} (one of {', '.join(PLANTS)})")


def _for_me(target_system: int, target_component: int) -> bool:
    return target_system in (0, MOTOR_CONTROLLER.sysid) and target_component in (0, MOTOR_CONTROLLER.compid)


class MotorController:
    def __init__(self, params: ParamTable, faults: FaultInjector, q0: list[float], *,
                 s4_actuated: bool = False, encoders: Sequence[JointEncoder] = PLAIN.joints,
                 calibration: Sequence[JointEncoder] | None = None, plant_params: PlantParams | None = None,
                 plant: str = "builtin", scene=False):
        """`encoders`: the rig's encoders as mounted (armbridge.firmware_sim.rig); `calibration`: the firmware's
        own idea of them, as flashed (None: right for the rig), which its ENC_* parameters report.
        `plant`: "builtin" (armbridge.firmware_sim.plant, compiled, the fast default) or "mujoco"
        (armbridge.firmware_sim.mujoco_plant: the arm as one multibody, needs the mujoco package); `scene`:
        its table, cup, mouth and targets, a contact reported as ARM_JOINT_FLAGS_CONTACT / ARM_FAULT_CONTACT."""
        self.params = params
        self.faults = faults
        self.s4_actuated = s4_actuated
        pp = plant_params or PlantParams()
        pp.s4_actuated = s4_actuated
        self.encoders = Encoders(encoders)
        # signed counts per joint radian, the firmware's idea; the reference scale joint rad/s -> true
        # joint rad/s is 1 when it was flashed for this rig
        self._k_own = [j.counts_per_rad for j in calibration] if calibration is not None else \
            list(self.encoders.counts_per_rad)
        self._ref_scale = [ko / km for ko, km in zip(self._k_own, self.encoders.counts_per_rad)]
        # The regulators and the plant run in armbridge.firmware_sim.dynamics, one compiled call per period; _x is
        # their state, _prm their parameters.
        self._x = dyn.new_state()
        # The plant's state is the first rows of the kernel's (its q, qd, at_low, at_high read it).
        self.plant = Plant(pp, q0, self._slot_params("PMIN"), self._slot_params("PMAX"), state=self._x[:4])
        self._prm = dyn.new_params(pp)
        # the plant behind the regulators: advance_period / holding_torques / set_limits (dyn.BuiltinPlant)
        self.dynamics = make_plant(plant, pp, self._x, self._slot_params("PMIN"), self._slot_params("PMAX"),
                                   scene)
        self._prm_version = -1
        self._sync_params()
        self._bits = dyn.new_bits()  # per joint: limit, saturation and stall flag bits
        self._bits[:] = [(_F_LOW if lo else 0) | (_F_HIGH if hi else 0)
                         for lo, hi in zip(self.plant.at_low, self.plant.at_high)]
        self.state = DISABLED
        self.fault_flags = 0
        self.rejected_setpoints = 0
        self.watchdog_trips = 0
        self.setpoint = [0.0] * N_JOINTS      # last valid set-point, rad/s
        self.v_ref = [0.0] * N_JOINTS         # regulator reference, rad/s (ramps under the watchdog)
        self.setpoint_seq = 0
        self.setpoint_time_usec = 0
        self.last_setpoint_us: int | None = None
        self.watchdog = False
        self.wd_brake = False
        self._wd_hold_s = 0.0
        self.joint_flags = [0] * N_JOINTS
        self.state_seq = 0
        self.answers = AnswerTiming()  # per period: was the answer to the previous state in force
        self._stuck_counts: list[int | None] = [None] * N_JOINTS
        self._any_stuck = False
        self._enc_key: tuple | None = None
        self._enc_lim: list[float] = []
        self._prev_reported: list[int] | None = None
        self._param_queue: list[int] = []

    # -- helpers -------------------------------------------------------------------------------------
    _cache_version = -1

    def _slot_params(self, prefix: str) -> list[float]:
        """Per-slot values of one parameter family, cached until a parameter changes."""
        if self.params.version != self._cache_version:
            self._cache_version = self.params.version
            self._cache = {}
        v = self._cache.get(prefix)
        if v is None:
            v = self._cache[prefix] = [self.params[f"{prefix}_{s}"] for s in SLOTS]
        return v

    def _n_active(self) -> int:
        return N_JOINTS if self.s4_actuated else N_JOINTS - 1

    def _sync_params(self) -> None:
        """Gains, torque limits, joint limits and ramp rates into the kernel's parameters; on every
        parameter change (PARAM_SET, a scheduled --at, a fault switch), checked once per period."""
        self._prm_version = self.params.version
        prm = self._prm
        for row, prefix in ((dyn.KP, "KP"), (dyn.KI, "KI"), (dyn.TMAX, "TMAX"), (dyn.PMIN, "PMIN"),
                            (dyn.PMAX, "PMAX"), (dyn.AMAX, "AMAX")):
            prm[row] = self._slot_params(prefix)
        self.plant.pmin, self.plant.pmax = self._slot_params("PMIN"), self._slot_params("PMAX")
        self.dynamics.set_limits(self.plant.pmin, self.plant.pmax)

    def gains(self) -> dict[str, list[float]]:
        """The gains and torque limits the regulators run with now, per slot: KP, KI, TMAX."""
        return {"KP": self._prm[dyn.KP].tolist(), "KI": self._prm[dyn.KI].tolist(),
                "TMAX": self._prm[dyn.TMAX].tolist()}

    def _preload(self) -> None:
        """Zero the regulators with the integral term at the gravity-holding torque (PIRegulator.reset)."""
        grav = self.dynamics.holding_torques(self.plant.q)
        ki = self._prm[dyn.KI]
        self._x[dyn.INTEG] = [g / k if k > 0 else 0.0 for g, k in zip(grav, ki.tolist())]
        self._x[dyn.SAT] = 0.0

    def _ack(self, command: int, result: int, msg) -> object:
        return al.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def _enable(self, now_us: int) -> None:
        self.state = ENABLED
        self._preload()  # brake release without a sag: start at the holding torque
        self.v_ref = [0.0] * N_JOINTS
        self.setpoint = [0.0] * N_JOINTS
        self.last_setpoint_us = now_us
        self.watchdog = False
        self.wd_brake = False
        log.info("enabled")

    def _release_brake(self) -> None:
        self.wd_brake = False
        self._wd_hold_s = 0.0
        self._preload()

    def _torque_off(self, state: int, fault_bit: int) -> None:
        self.state = state
        self.fault_flags |= fault_bit
        self.v_ref = [0.0] * N_JOINTS
        self.watchdog = False
        self.wd_brake = False

    # -- messages ------------------------------------------------------------------------------------
    def handle(self, msg, now_us: int) -> list:
        """Apply one decoded message from the host; returns replies (COMMAND_ACK, PARAM_VALUE)."""
        t = msg.get_type()
        if t == "ARM_SETPOINT":
            if _for_me(msg.target_system, msg.target_component):
                self._setpoint(msg, now_us)
            return []
        if t == "COMMAND_LONG":
            if not _for_me(msg.target_system, msg.target_component):
                return []
            return [self._command(msg, now_us)]
        if t == "PARAM_REQUEST_LIST":
            if _for_me(msg.target_system, msg.target_component):
                self._param_queue = list(range(len(self.params)))
            return []
        if t == "PARAM_REQUEST_READ":
            if not _for_me(msg.target_system, msg.target_component):
                return []
            name = msg.param_id
            if msg.param_index >= 0:
                if msg.param_index >= len(self.params):
                    log.warning("PARAM_REQUEST_READ: index %d out of range", msg.param_index)
                    return []
                name = self.params.name_at(msg.param_index)
            if name not in self.params.names():
                log.warning("PARAM_REQUEST_READ: unknown parameter %r", name)
                return []
            return [self._param_value(name)]
        if t == "PARAM_SET":
            if not _for_me(msg.target_system, msg.target_component):
                return []
            name = msg.param_id
            try:
                self.params.set(name, msg.param_value)
                log.info("PARAM_SET %s = %g", name, self.params[name])
            except ParamError as err:
                log.warning("PARAM_SET rejected: %s", err)
                if name not in self.params.names():
                    return []
            self._sync_params()
            return [self._param_value(name)]
        return []

    def count_rejected_setpoint(self) -> None:
        """A set-point refused before it got here (signing: unsigned, bad signature, replay): counted in
        ARM_CONTROLLER_STATUS.rejected_setpoints. No fault flag: it is not the host's set-point, and a
        forger on the wire must not be able to raise faults the real host then acts on."""
        self.rejected_setpoints += 1

    def _param_value(self, name: str):
        return al.MAVLink_param_value_message(name.encode(), self.params[name], al.MAV_PARAM_TYPE_REAL32,
                                              len(self.params), self.params.index(name))

    def _setpoint(self, msg, now_us: int) -> None:
        v = list(msg.velocity)
        vmax = self._slot_params("VMAX")
        n = self._n_active()
        bad = [i for i in range(N_JOINTS) if not math.isfinite(v[i]) or (i < n and abs(v[i]) > vmax[i])]
        if bad:
            self.rejected_setpoints += 1
            self.fault_flags |= al.ARM_FAULT_SETPOINT_REJECTED
            log.warning("set-point seq %d rejected (slots %s: %s); %d rejected so far", msg.seq,
                        [SLOTS[i] for i in bad], [v[i] for i in bad], self.rejected_setpoints)
            return
        if not self.s4_actuated:
            v[S4] = 0.0  # coupled mechanically: nothing to drive
        self.fault_flags &= ~(al.ARM_FAULT_SETPOINT_REJECTED | al.ARM_FAULT_WATCHDOG)
        self.setpoint = v
        self.setpoint_seq = msg.seq
        self.setpoint_time_usec = msg.time_usec
        self.last_setpoint_us = now_us
        self.answers.on_setpoint(msg.state_seq)
        if self.watchdog:
            log.info("watchdog cleared by set-point seq %d", msg.seq)
        self.watchdog = False
        if self.wd_brake:
            self._release_brake()
        if self.state == ENABLED:
            self.v_ref = list(v)

    def _command(self, msg, now_us: int):
        c = msg.command
        if c == al.MAV_CMD_COMPONENT_ARM_DISARM:
            if msg.param1 == 1.0:
                if self.state in (ESTOP, FAULT) or self.faults.firmware:
                    log.warning("enable denied in state %d (disable first)", self.state)
                    return self._ack(c, al.MAV_RESULT_DENIED, msg)
                if self.state != ENABLED:
                    self._enable(now_us)
                return self._ack(c, al.MAV_RESULT_ACCEPTED, msg)
            if msg.param1 == 0.0:
                self.state = DISABLED
                self.fault_flags = 0
                self.v_ref = [0.0] * N_JOINTS
                self.watchdog = False
                self.wd_brake = False
                log.info("disabled (latched faults cleared)")
                return self._ack(c, al.MAV_RESULT_ACCEPTED, msg)
            return self._ack(c, al.MAV_RESULT_DENIED, msg)
        if c == al.MAV_CMD_ARM_ESTOP:
            self._torque_off(ESTOP, al.ARM_FAULT_ESTOP)
            log.warning("E-STOP latched")
            return self._ack(c, al.MAV_RESULT_ACCEPTED, msg)
        return self._ack(c, al.MAV_RESULT_UNSUPPORTED, msg)

    # -- time ----------------------------------------------------------------------------------------
    def advance(self, now_us: int, period_s: float, n_sub: int) -> None:
        """Run the regulators and the plant for one stream period ending at now_us."""
        f = self.faults
        if f.firmware and self.state != FAULT:
            self._torque_off(FAULT, al.ARM_FAULT_FIRMWARE)
            f.count("firmware_faults")
            log.error("firmware fault: torque off")
        enabled = self.state == ENABLED
        n = self._n_active()
        if self.watchdog and not self.wd_brake and all(r == 0.0 for r in self.v_ref):
            self._wd_hold_s += period_s
            if all(abs(v) < WD_REST_V for v in self.plant.qd[:n]) or self._wd_hold_s >= WD_HOLD_S:
                self.wd_brake = True
                log.info("watchdog stop: joints at rest, holding brakes on")
        running = enabled and not self.wd_brake
        if enabled and self.last_setpoint_us is not None:
            timeout_us = self.params["WD_TIMEOUT_MS"] * 1000.0
            if not self.watchdog and now_us - self.last_setpoint_us > timeout_us:
                self.watchdog = True
                self.watchdog_trips += 1
                self.fault_flags |= al.ARM_FAULT_WATCHDOG
                log.warning("set-point watchdog expired (%d trips)", self.watchdog_trips)
        dt = period_s / n_sub
        stall = f.stall
        if stall >= 0:
            f.count("stall_periods")
        if self.params.version != self._prm_version:
            self._sync_params()
        x = self._x
        scale = self._ref_scale
        x[dyn.VREF] = [v * k for v, k in zip(self.v_ref, scale)]
        stalled = self.dynamics.advance_period(x, self._prm, n_sub, dt, running, self.watchdog, stall, self.s4_actuated,
                                     self._bits)
        if self.watchdog:
            self.v_ref = [v / k for v, k in zip(x[dyn.VREF].tolist(), scale)]
        if stalled:
            self.fault_flags |= al.ARM_FAULT_STALL
        if self.dynamics.contact:
            self.fault_flags |= al.ARM_FAULT_CONTACT

    def silent_period(self, now_us: int, period_s: float, n_sub: int) -> None:
        """A period whose state is not sent (the simulator was held up and skips it instead of sending a
        burst): the regulators and the plant run, the encoders are sampled (so the next velocity and
        plausibility check span one period, as in firmware that samples every period)."""
        self.advance(now_us, period_s, n_sub)
        counts, _ = self.encoders.sample(self._x[dyn.Q].tolist(), period_s)
        if self._prev_reported is not None:
            self._prev_reported = counts

    @property
    def stall_s(self) -> list[float]:
        """Seconds each joint has been stalled (commanded to move, not moving, not on a stop)."""
        return self._x[dyn.STALL].tolist()

    def joint_state(self, now_us: int, period_s: float):
        """Sample the encoders (with encoder faults applied) and build ARM_JOINT_STATE."""
        f = self.faults
        counts, vel = self.encoders.sample(self._x[dyn.Q].tolist(), period_s)
        stuck, jump = f.enc_stuck, f.enc_jump
        if stuck >= 0 or self._any_stuck:
            self._any_stuck = stuck >= 0
            for i in range(N_JOINTS):
                if i == stuck:
                    if self._stuck_counts[i] is None:
                        self._stuck_counts[i] = self._prev_reported[i] if self._prev_reported else counts[i]
                    counts[i] = self._stuck_counts[i]
                    vel[i] = 0.0
                    f.count("enc_stuck_frames")
                else:
                    self._stuck_counts[i] = None
        if jump >= 0:
            phase = (self.state_seq // JUMP_PERIOD_FRAMES) % 2
            counts[jump] += JUMP_COUNTS * phase
            f.count("enc_jump_frames")
            if self.state_seq % JUMP_PERIOD_FRAMES == 0:
                f.count("enc_jump_events")
        # Plausibility: a change bigger than twice the speed limit allows is an encoder fault.
        prev = self._prev_reported
        self._prev_reported = counts
        if prev is not None:
            key = (self.params.version, period_s)
            if key != self._enc_key:  # thresholds in counts, cached until a parameter or the period changes
                self._enc_key = key
                self._enc_lim = [2.0 * period_s * abs(k) * v + 2 for k, v in zip(self._k_own,
                                                                                  self._slot_params("VMAX"))]
            enc_bad = [abs(c - q) > t for c, q, t in zip(counts, prev, self._enc_lim)]
        else:
            enc_bad = [False] * N_JOINTS
        if True in enc_bad:
            self.fault_flags |= al.ARM_FAULT_ENCODER
        n = self._n_active()
        common = ((_F_ENABLED if self.state == ENABLED else 0) | (_F_WATCHDOG if self.watchdog else 0))
        bits = self._bits.tolist()
        flags = [b | common for b in bits[:n]] + bits[n:]
        if True in enc_bad:
            flags = [b | (_F_ENC if bad else 0) for b, bad in zip(flags, enc_bad)]
        self.joint_flags = flags
        self.answers.on_state(self.state_seq)
        msg = al.MAVLink_arm_joint_state_message(now_us, self.setpoint_time_usec, counts, vel,
                                                 self.state_seq & 0xFFFFFFFF,
                                                 self.setpoint_seq, flags)
        self.state_seq += 1
        return msg

    def status(self, now_us: int):
        return al.MAVLink_arm_controller_status_message(now_us, self.fault_flags, self.rejected_setpoints,
                                                        self.watchdog_trips, self.state, self.joint_flags)

    def status_key(self) -> tuple:
        return (self.state, self.fault_flags, self.rejected_setpoints, self.watchdog_trips)

    def heartbeat(self):
        base = al.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.state == ENABLED:
            base |= al.MAV_MODE_FLAG_SAFETY_ARMED
            status = al.MAV_STATE_ACTIVE
        elif self.state in (ESTOP, FAULT):
            status = al.MAV_STATE_CRITICAL
        else:
            status = al.MAV_STATE_STANDBY
        # MAV_AUTOPILOT_GENERIC (not INVALID): ground stations (MAVProxy, QGroundControl, pymavlink's
        # mavutil) take only a heartbeat with a real autopilot as their target vehicle; the transducer
        # board stays INVALID, a peripheral no ground station should target.
        return al.MAVLink_heartbeat_message(al.MAV_TYPE_GENERIC, al.MAV_AUTOPILOT_GENERIC, base,
                                            self.state, status, 3)

    def pending_params(self, limit: int = PARAMS_PER_PERIOD) -> list:
        """The next PARAM_VALUE frames of a list request, at most `limit` (the link's room this period)."""
        if not self._param_queue:
            return []
        out = []
        for _ in range(min(limit, len(self._param_queue))):
            out.append(self._param_value(self.params.name_at(self._param_queue.pop(0))))
        return out
