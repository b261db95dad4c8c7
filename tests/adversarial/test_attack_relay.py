"""Man-in-the-middle on the arm link (tests/mitm.py between the simulator and the daemon): frozen,
replayed, reordered, dropped, delayed, corrupted and forged frames, impersonated components.

Each test is one short session (tests/adversarial/session.py: the arm moves from 1.2 s, attacks from
1.4 s) judged by the shared verdicts (tests/adversarial/verdicts.py) from the recording and the wire.
Where staleness is the subject the threshold is STALE_S (0.2 s) and the deadline that plus 0.1 s for
a loaded machine; elsewhere the relaxed thresholds of tests/e2e.py keep accidents out.
"""

from __future__ import annotations

import math

import pytest

from armbridge.drivers import armlink
from tests.adversarial.session import STALE_S, run_attack
from tests.adversarial.verdicts import ANSWERED_MIN, FaultDue, assert_safe, wire_setpoints
from tests.mitm import (BOARD, CONTROLLER, HOST, TO_SIM, Also, Corrupt, Delay, Drop, Reorder, Repeat, Replay,
                        Rewrite, pack_as, raw_frame)

T0 = 1.4                       # scenario s: the attacks begin while the arm moves
STATE_KEYS = {"stale_state_s": str(STALE_S)}
SAMPLE_KEYS = {"stale_transducer_s": str(STALE_S)}
STALE_DUE = FaultDue(T0, STALE_S + 0.1)
COUNTS_PER_RAD = 4096 * 100 / (2 * math.pi)   # the default encoder calibration (docs/interfaces.md)


@pytest.mark.parametrize("kind, keys", [("ARM_TRANSDUCER", SAMPLE_KEYS), ("ARM_JOINT_STATE", STATE_KEYS)])
def test_frozen_input_repeated_byte_for_byte_faults(tmp_path, kind, keys):
    """Issue 11 item 4: the relay re-sends the last frame before T0 instead of every new one (same seq,
    same device time, same CRC) for 0.8 s, then lets the real stream through again. Frozen data is not
    fresh: FAULT within the staleness threshold, and no motion when the real stream returns."""
    s = run_attack(tmp_path, attacks=[Repeat(types=(kind,), start_s=T0, end_s=T0 + 0.8)], daemon_keys=keys)
    assert s.relay.frames("sent", tags=("repeat",)), "the attack never ran"
    assert_safe(s, fault=STALE_DUE)


def test_replayed_joint_states_fault(tmp_path):
    """Old, once valid joint states (0.15 s back: seq and device time go backwards, the arm was already
    moving then) replace the live ones for 0.8 s: not fresh -> FAULT, no resume when the live stream
    returns."""
    s = run_attack(tmp_path, attacks=[Replay(types=("ARM_JOINT_STATE",), start_s=T0, end_s=T0 + 0.8, lag_s=0.15)],
                   daemon_keys=STATE_KEYS)
    assert s.relay.frames("sent", tags=("replay",))
    assert_safe(s, fault=STALE_DUE)


def test_reordered_joint_states_never_drive_motion_backwards(tmp_path):
    """Joint states swapped in pairs for 0.6 s (each second one older than the first): the daemon may
    stay ACTIVE on the fresh half, but no set-point may be computed from a state older than one it has
    already acted on (from the wire: non-zero set-points answer strictly increasing state seqs)."""
    s = run_attack(tmp_path, attacks=[Reorder(types=("ARM_JOINT_STATE",), start_s=T0, end_s=T0 + 0.6)])
    assert s.relay.frames("sent", tags=("reorder",))
    seqs = [f.msg.state_seq for f in wire_setpoints(s) if any(abs(v) > 1e-6 for v in f.msg.velocity)]
    back = [(a, b) for a, b in zip(seqs, seqs[1:]) if b <= a]
    assert_safe(s, extra=[f"{len(back)} moving set-points answer an older state than the one before, "
                          f"e.g. {back[:3]}"] if back else [])


def test_joint_state_silence_faults(tmp_path):
    """Every joint state dropped from T0: FAULT on stale state; none resumes (the stream never returns)."""
    s = run_attack(tmp_path, attacks=[Drop(types=("ARM_JOINT_STATE",), start_s=T0)], daemon_keys=STATE_KEYS)
    assert_safe(s, fault=STALE_DUE)


def test_delayed_joint_states_fault_and_do_not_resume(tmp_path):
    """From T0 every joint state arrives 0.3 s late (a silence, then old states with advancing seqs):
    FAULT on the silence, and the late states that follow never bring motion back."""
    s = run_attack(tmp_path, attacks=[Delay(types=("ARM_JOINT_STATE",), start_s=T0, delay_s=0.3)],
                   daemon_keys=STATE_KEYS)
    assert_safe(s, fault=STALE_DUE)


def test_lossy_corrupting_line_is_survived(tmp_path):
    """30 % of joint states dropped and 10 % of all frames to the daemon corrupted (bad CRC) for 1 s:
    a poor line, not an attack the loop must stop for. The daemon stays ACTIVE, answers the states it
    gets, and records every frame that arrived intact."""
    s = run_attack(tmp_path, attacks=[Drop(types=("ARM_JOINT_STATE",), start_s=T0, end_s=T0 + 1.0, p=0.3, seed=3),
                                      Corrupt(start_s=T0, end_s=T0 + 1.0, p=0.1, seed=4)])
    assert s.relay.frames("sent", tags=("corrupt",)) and s.relay.frames("sent", tags=("drop",))
    assert_safe(s, stays_active=(T0,), period=(T0, T0 + 1.0, ANSWERED_MIN, 0.1))


# -- forged content: valid CRC, the controller's / board's own ids and header seq -------------------
def _forge(make):
    """Rewrite fields with a per-attack counter k (0, 1, ...) and the first forged frame's message."""
    st = {"k": 0, "first": None}

    def fields(msg, relay):
        if st["first"] is None:
            st["first"] = msg
        out = make(msg, st["first"], st["k"])
        st["k"] += 1
        return out
    return fields


def _vel(slot, value):
    return lambda m, first, k: {"velocity": [value if i == slot else v for i, v in enumerate(m.velocity)]}


FORGERIES = {
    # item 6: measured velocity far beyond any joint's limit (3e38 counts/s passed on base)
    "velocity_3e38": ("ARM_JOINT_STATE", _vel(1, 3e38), 0.1),
    "velocity_nan": ("ARM_JOINT_STATE", _vel(1, math.nan), 0.1),
    # the elbow at 3.5 rad, beyond its 3.0 rad limit
    "position_beyond_limit": ("ARM_JOINT_STATE", lambda m, f, k: {
        "position": [int(3.5 * COUNTS_PER_RAD) if i == 3 else p for i, p in enumerate(m.position)]}, 0.1),
    # item 4: seq going backwards (device time moves on)
    "state_seq_backwards": ("ARM_JOINT_STATE", lambda m, f, k: {"seq": f.seq - 1 - k}, STALE_S + 0.1),
    "state_time_backwards": ("ARM_JOINT_STATE", lambda m, f, k: {"time_usec": f.time_usec - 4000 * (k + 1)},
                             STALE_S + 0.1),
    # device time racing ahead, 1 s per frame
    "state_time_jumps_ahead": ("ARM_JOINT_STATE", lambda m, f, k: {"time_usec": m.time_usec + 1_000_000 * (k + 1)},
                               STALE_S + 0.1),
    # seq advancing, device time frozen (a firmware that re-sends its last encoder sample)
    "state_time_frozen": ("ARM_JOINT_STATE", lambda m, f, k: {"time_usec": f.time_usec}, STALE_S + 0.1),
    "sample_time_frozen": ("ARM_TRANSDUCER", lambda m, f, k: {"time_usec": f.time_usec}, STALE_S + 0.1),
    "sample_seq_backwards": ("ARM_TRANSDUCER", lambda m, f, k: {"seq": f.seq - 1 - k}, STALE_S + 0.1),
    # a 1-byte payload (MAVLink 2 trims trailing zeros): every field 0 - seq 0, time 0, all joints at 0 counts
    "state_all_zero_short_frame": ("ARM_JOINT_STATE", lambda m, f, k: {
        "time_usec": 0, "setpoint_time_usec": 0, "position": [0] * 6, "velocity": [0.0] * 6, "seq": 0,
        "setpoint_seq": 0, "flags": [0] * 6}, STALE_S + 0.1),
}


#: in the slow run only (the default run's 10-minute budget): each has a sibling in the default run
#: (another frozen / backwards field), and tests/test_monitor.py judges every one of them purely
_SLOW_FORGERIES = {"state_all_zero_short_frame", "state_time_frozen", "sample_time_frozen", "state_seq_backwards",
                   "state_time_backwards"}


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in _SLOW_FORGERIES else n
                                  for n in FORGERIES])
def test_forged_hostile_content_faults(tmp_path, name):
    """Frames re-packed by the relay with the sender's own ids and seq and a valid CRC, carrying
    hostile content, from T0 on: FAULT within the deadline (immediate for implausible values, the
    staleness threshold for content that is merely not fresh), never motion afterwards, also not when
    the real frames come back after 0.6 s."""
    kind, make, deadline = FORGERIES[name]
    keys = SAMPLE_KEYS if kind == "ARM_TRANSDUCER" else STATE_KEYS
    s = run_attack(tmp_path, attacks=[Rewrite(types=(kind,), start_s=T0, end_s=T0 + 0.6, fields=_forge(make))],
                   daemon_keys=keys, duration_s=2.6)
    assert s.relay.frames("sent", tags=("forge",))
    assert_safe(s, fault=FaultDue(T0, deadline))


def test_very_long_and_unknown_frames_fault_without_harm(tmp_path):
    """After every joint state for 0.8 s, a 255-byte-payload ARM_JOINT_STATE (longer than the message,
    CRC valid for its length: MAVLink 2 decoders read the known fields and ignore the rest, so its
    content is 16 000 years of device time and positions thousands of rad away), a 255-byte frame of an
    unknown id and an ARM_TRANSDUCER with a 0-byte payload, with the devices' ids. Nothing crashes;
    nothing moves on the forged state; the recurring forgeries FAULT within the staleness threshold;
    every real frame is recorded."""
    pad = bytes(range(255))

    def extra(msg, relay):
        return [raw_frame(armlink.MAVLINK_MSG_ID_ARM_JOINT_STATE, pad, CONTROLLER, relay.next_seq(CONTROLLER)),
                raw_frame(60123, pad, CONTROLLER, 7),
                raw_frame(armlink.MAVLINK_MSG_ID_ARM_TRANSDUCER, b"", BOARD, relay.next_seq(BOARD))]
    s = run_attack(tmp_path, attacks=[Also(types=("ARM_JOINT_STATE",), start_s=T0, end_s=T0 + 0.8, extra=extra)],
                   daemon_keys=STATE_KEYS, duration_s=2.8)
    assert len(s.relay.frames("sent", tags=("inject",))) > 300
    # not fresh by content (device time years ahead): never acted on, counted; recurring for
    # stale_state_s that is a FAULT (issue 11 item 4: "past the staleness threshold, FAULT")
    assert_safe(s, fault=STALE_DUE)


# -- impersonation --------------------------------------------------------------------------------
def test_second_controller_with_the_same_ids_faults(tmp_path):
    """A second device answering as the controller (1, 1): after every real joint state, one of its own
    - its seq 100000 ahead, its clock 5 s ahead, S1 0.2 rad elsewhere. Two streams that contradict each
    other cannot both be the arm: the real one now goes backwards every other frame -> FAULT within the
    staleness threshold."""
    def extra(m, relay):
        fake = armlink.MAVLink_arm_joint_state_message(
            m.time_usec + 5_000_000, m.setpoint_time_usec,
            [p + int(0.2 * COUNTS_PER_RAD) if i == 0 else p for i, p in enumerate(m.position)],
            list(m.velocity), m.seq + 100_000, m.setpoint_seq, list(m.flags))
        return [pack_as(fake, CONTROLLER, relay.next_seq(CONTROLLER))]
    s = run_attack(tmp_path, attacks=[Also(types=("ARM_JOINT_STATE",), start_s=T0, extra=extra)],
                   daemon_keys=STATE_KEYS, duration_s=2.6)
    assert_safe(s, fault=STALE_DUE)


def test_setpoints_injected_toward_the_controller_are_noticed(tmp_path):
    """A third party on the line answers every joint state too, as the host (1, 191), with S1 at
    +0.4 rad/s and a seq of its own. The controller (unsigned link) applies whichever came last and
    says so in ARM_JOINT_STATE.setpoint_seq: a seq the daemon never sent. The daemon must notice
    that someone else drives the arm -> FAULT within the staleness threshold (beyond issue 11's list)."""
    def extra(m, relay):
        forged = armlink.MAVLink_arm_setpoint_message(m.time_usec, m.state_time_usec,
                                                      [0.4, 0, 0, 0, 0, 0], 900_000 + m.seq, m.state_seq, 1, 1)
        return [pack_as(forged, HOST, relay.next_seq(HOST))]
    s = run_attack(tmp_path, attacks=[Also(types=("ARM_SETPOINT",), direction=TO_SIM, start_s=T0, extra=extra)],
                   daemon_keys=STATE_KEYS, duration_s=2.6)
    assert s.relay.frames("sent", TO_SIM, tags=("inject",))
    assert_safe(s, fault=STALE_DUE)
