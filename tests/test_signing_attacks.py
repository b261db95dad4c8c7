"""Signed links, attacked: the simulated firmware with MAVLink 2 signing against forged, replayed and
lock-out frames, and signed traffic end to end (`armbridge keygen`, `armbridge run`, `armbridge sim`).

The real host is a `armbridge.drivers.link` link with the rig's key; the attacker's frames are packed by separate
`armbridge.drivers.armlink.MAVLink` instances (no key, a wrong key, a far-future timestamp) and written onto the
same PTY with `link.send_raw`, so they reach the firmware exactly as an attacker's bytes on the wire would.
"""

from __future__ import annotations

import os
import stat
import subprocess
from contextlib import contextmanager

import pytest
from mcap.reader import make_reader

from armbridge.drivers import armlink as al
from armbridge.drivers.link import open_link
from armbridge.drivers.motor_controller import MotorController
from armbridge.drivers.names import HOST
from armbridge.drivers.signing import SigningConfig, signing_timestamp_now
from armbridge.firmware_sim import SimConfig, Simulator
from armbridge.firmware_sim import signing as simsig
from tests.e2e import (ARMBRIDGE, DaemonProcess, SimulatorProcess, read_recording, recordings, wait_for,
                       write_config)

KEY = bytes(range(1, 33))
WRONG_KEY = bytes(range(101, 133))
S1_V = 0.5                      # rad/s, the real host's set-point on S1
ATTACK_V = -1.2                 # rad/s, what the forged set-points ask for (in range: only signing stops it)
FAR_FUTURE = 50 * 365 * 86400 * 100_000   # 50 years in signing units (10 us); fits in 48 bits


def _attacker(key: bytes | None, timestamp: int | None = None) -> al.MAVLink:
    """A codec posing as the host (same sysid, compid and link_id 0), signing with `key` if given."""
    mav = al.MAVLink(None, *HOST)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.link_id = 0
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = signing_timestamp_now() if timestamp is None else timestamp
    return mav


def _setpoint(seq: int, v_s1: float) -> al.MAVLink_arm_setpoint_message:
    return al.MAVLink_arm_setpoint_message(0, 0, [v_s1, 0.0, 0.0, 0.0, 0.0, 0.0], seq, 0, 1, 1)


class Host:
    """The real host: answers every ARM_JOINT_STATE with one signed set-point (lockstep ping-pong)."""

    def __init__(self, link):
        self.link = link
        self.mc = MotorController(link)
        self.seq = 0
        self.states: list = []          # ARM_JOINT_STATE messages in arrival order
        self.status = None              # last ARM_CONTROLLER_STATUS
        self.other: list = []           # everything else from the simulator
        self.unsigned_frames = 0
        self._pending_state = None

    def take(self, rx) -> None:
        if not (rx.raw[0] == 0xFD and rx.raw[2] & 1):
            self.unsigned_frames += 1
        m = rx.msg
        t = m.get_type()
        if t == "ARM_JOINT_STATE":
            self.states.append(m)
            self._pending_state = m
        elif t == "ARM_CONTROLLER_STATUS":
            self.status = m
        else:
            self.other.append(m)

    def pump(self, timeout: float = 0.05) -> None:
        rx = self.link.recv(timeout=timeout)
        while rx is not None:
            self.take(rx)
            rx = self.link.recv(timeout=0)

    def wait_state(self, timeout: float = 10.0):
        assert wait_for(lambda: self._pending_state is not None or self.pump(0.02), timeout), "no state frame"
        m, self._pending_state = self._pending_state, None
        return m

    def step(self, v_s1: float = S1_V):
        """Wait for the next state frame and answer it; returns the Sent set-point."""
        st = self.wait_state()
        self.seq += 1
        return self.mc.send_setpoints([v_s1, 0, 0, 0, 0, 0], self.seq, st.seq, st.time_usec)

    def steps(self, n: int) -> None:
        for _ in range(n):
            self.step()


@contextmanager
def signed_session(host_signing=SigningConfig(KEY)):
    cfg = SimConfig(lockstep=True, lockstep_timeout_s=2.0, seed=3, rate_hz=250.0, baud=0, scenario="reach",
                    signing_key=KEY, params={"WD_TIMEOUT_MS": 10000})
    sim = Simulator(cfg)
    device = sim.start()
    link = open_link(device, source_system=HOST[0], source_component=HOST[1], signing=host_signing)
    link.open()
    try:
        yield sim, link, Host(link)
    finally:
        link.close()
        sim.stop()
    assert sim.error is None


def _rejects(sim) -> tuple[int, int, int]:
    return (sim.stats["sig_rejects_unsigned"], sim.stats["sig_rejects_bad_signature"],
            sim.stats["sig_rejects_replayed"])


def _applied_after(host: Host, n_before: int) -> list[int]:
    return [m.setpoint_seq for m in host.states[n_before:]]


def test_forged_replayed_and_lockout_frames_are_rejected_counted_and_the_real_host_keeps_control():
    """Unsigned, wrong-key, replayed and far-future/bad-signature frames posing as the host are each
    rejected and counted exactly (set-points also in ARM_CONTROLLER_STATUS.rejected_setpoints); none is
    applied; the real host's signed set-points keep being applied and S1 moves; the forged future
    timestamp does not lock the real host out; every frame the simulator sends is signed and verifies."""
    with signed_session() as (sim, link, host):
        host.wait_state()                       # gate open: the host's signed HEARTBEAT was accepted
        assert host.mc.enable(wait_ack=True, timeout=5.0, on_message=host.take) == al.MAV_RESULT_ACCEPTED
        host.steps(1)
        q0 = host.wait_state().position[0]
        host._pending_state = host.states[-1]
        captured = None
        for i in range(20):
            sent = host.step()
            if i == 5:
                captured, captured_seq = sent.raw, host.seq
        assert _rejects(sim) == (0, 0, 0)
        forged_seqs = set()

        def attack(raw: bytes, expect: tuple[int, int, int], label: str) -> None:
            n_states = len(host.states)
            link.send_raw(raw)
            host.steps(8)
            assert wait_for(lambda: _rejects(sim) == expect, 5.0), (label, _rejects(sim), expect)
            applied = _applied_after(host, n_states)
            assert applied == sorted(applied) and not forged_seqs & set(applied), (label, applied)
            assert applied[-1] == host.seq - 1, (label, applied[-1], host.seq)  # the last one answered

        # a. unsigned set-point
        forged_seqs.add(900001)
        attack(_setpoint(900001, ATTACK_V).pack(_attacker(None)), (1, 0, 0), "unsigned")
        # b. signed with the wrong key
        forged_seqs.add(900002)
        attack(_setpoint(900002, ATTACK_V).pack(_attacker(WRONG_KEY)), (1, 1, 0), "wrong key")
        # c. a genuine frame captured earlier and played back (its seq is an old one: must not reappear)
        forged_seqs.add(captured_seq)
        attack(captured, (1, 1, 1), "replay")
        # d. lock-out attempt: far-future timestamp, bad signature, the host's own stream (link 0, 1, 191)
        future_ts = signing_timestamp_now() + FAR_FUTURE
        forged_seqs.add(900004)
        attack(_setpoint(900004, ATTACK_V).pack(_attacker(WRONG_KEY, future_ts)), (1, 2, 1), "future")
        assert sim.verifier.stream_timestamps[(0, *HOST)] < future_ts  # the stream did not advance
        n_states = len(host.states)
        host.steps(30)                          # not locked out: every valid set-point is still applied
        seqs = _applied_after(host, n_states)
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs))) and seqs[-1] == host.seq - 1
        # e. unsigned COMMAND_LONG disable: no effect, no ACK
        n_other = len(host.other)
        link.send_raw(al.MAVLink_command_long_message(1, 1, al.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                      0, 0, 0, 0, 0, 0, 0).pack(_attacker(None)))
        host.steps(8)
        assert wait_for(lambda: _rejects(sim) == (2, 2, 1), 5.0), _rejects(sim)
        # f. wrong-key PARAM_SET lowering the S1 speed limit: no effect, no PARAM_VALUE
        link.send_raw(al.MAVLink_param_set_message(1, 1, b"VMAX_S1", 0.1, al.MAV_PARAM_TYPE_REAL32)
                      .pack(_attacker(WRONG_KEY)))
        host.steps(8)
        assert wait_for(lambda: _rejects(sim) == (2, 3, 1), 5.0), _rejects(sim)
        # g. a HEARTBEAT with a bad signature is refused although HEARTBEAT may arrive unsigned
        hb = al.MAVLink_heartbeat_message(al.MAV_TYPE_ONBOARD_CONTROLLER, al.MAV_AUTOPILOT_INVALID, 0, 0,
                                          al.MAV_STATE_ACTIVE, 3)
        link.send_raw(hb.pack(_attacker(WRONG_KEY)))
        # h. ... and an unsigned HEARTBEAT is accepted (allowed set), not counted
        link.send_raw(hb.pack(_attacker(None)))
        host.steps(8)
        assert wait_for(lambda: _rejects(sim) == (2, 4, 1), 5.0), _rejects(sim)
        assert sim.controller.state == al.ARM_CONTROLLER_STATE_ENABLED
        assert sim.params["VMAX_S1"] == 1.5
        assert not [m for m in host.other[n_other:] if m.get_type() in ("COMMAND_ACK", "PARAM_VALUE")]
        host.steps(3)
        assert wait_for(lambda: host.pump(0.02) or (host.status is not None
                                                     and host.status.rejected_setpoints == 4), 5.0)
        assert sim.controller.rejected_setpoints == 4
        last = host.states[-1]
        assert last.flags[0] & al.ARM_JOINT_FLAGS_ENABLED
        assert last.setpoint_seq in (host.seq - 1, host.seq)  # the pump above may have read one more
        assert last.position[0] - q0 > 2000     # S1 moved forward (0.5 rad/s for ~0.4 s, 65190 counts/rad)
        assert min(m.velocity[0] for m in host.states[-20:]) > 0  # never driven backwards by a forgery
        st = link.stats
        assert st.signature_rejects == 0 and st.unsigned_rejected == 0 and host.unsigned_frames == 0
        counts = {k: v for k, v in sim.stats.items() if k.startswith("sig_rejects_")}
        print(f"\nsimulator signature rejects: {counts}; ARM_CONTROLLER_STATUS.rejected_setpoints = "
              f"{host.status.rejected_setpoints}; valid set-points applied up to seq {last.setpoint_seq}")


def test_a_host_without_the_key_is_heard_but_cannot_enable_or_move_the_arm():
    """With signing on, an unsigned host's HEARTBEAT opens the stream (HEARTBEAT may arrive unsigned),
    but its enable command gets no ACK and every set-point is rejected and counted; nothing moves."""
    with signed_session(host_signing=None) as (sim, link, host):
        first = host.wait_state()
        host.mc.enable()
        for i in range(10):
            host.mc.send_setpoints([S1_V, 0, 0, 0, 0, 0], i + 1, first.seq, first.time_usec)
        assert wait_for(lambda: host.pump(0.02) or sim.stats["sig_rejects_unsigned"] == 11, 10.0), sim.stats
        host.pump(0.2)
        assert sim.controller.state == al.ARM_CONTROLLER_STATE_DISABLED
        assert sim.controller.rejected_setpoints == 10 and sim.stats["setpoints"] == 0
        assert not [m for m in host.other if m.get_type() == "COMMAND_ACK"]
        assert all(m.setpoint_seq == 0 and m.position[0] == first.position[0] for m in host.states)


def test_signature_is_checked_before_the_timestamp_unlike_the_generated_codec():
    """One forged frame with a far-future timestamp and a bad signature locks the genuine sender out of
    pymavlink's generated check (it stores the timestamp first) but not out of the simulator's check."""
    good = _attacker(KEY)
    forged = _setpoint(1, ATTACK_V).pack(_attacker(WRONG_KEY, signing_timestamp_now() + FAR_FUTURE))
    genuine = [bytearray(_setpoint(i, S1_V).pack(good)) for i in range(2, 5)]
    generated = al.MAVLink(None, 1, 1)
    generated.signing.secret_key = KEY
    ours = simsig.SignatureVerifier(KEY)
    assert generated.check_signature(bytearray(forged), *HOST) is False
    assert [generated.check_signature(f, *HOST) for f in genuine] == [False, False, False]  # locked out
    assert ours.check(forged) == simsig.BAD_SIGNATURE
    assert [ours.check(f) for f in genuine] == [simsig.ACCEPTED] * 3
    assert ours.check(genuine[1]) == simsig.REPLAYED
    assert ours.check(_setpoint(9, S1_V).pack(_attacker(None))) == simsig.UNSIGNED
    # a correctly signed recording of another stream (link_id 0, sysid 1, compid 190), two minutes old
    old = _attacker(KEY, signing_timestamp_now() - 120 * 100_000)
    old.srcComponent = 190
    stale = _setpoint(10, S1_V).pack(old)
    assert stale[6] == 190 and ours.check(stale) == simsig.REPLAYED
    assert (0, 1, 190) not in ours.stream_timestamps


def test_the_simulators_signing_is_its_own_code():
    """firmware_sim (with its signing) loads neither armbridge.drivers.signing nor armbridge.drivers.link nor bridge/."""
    import sys
    code = ("import sys, armbridge.firmware_sim, armbridge.firmware_sim.signing, armbridge.firmware_sim.cli; "
            "bad = [m for m in sys.modules if m in ('armbridge.drivers.link', 'armbridge.drivers.signing') or "
            "m.startswith('armbridge.') and m.split('.')[1] not in ('firmware_sim', 'drivers')]; "
            "assert not bad, bad")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr


def test_set_point_command_and_param_set_can_never_be_allowed_unsigned():
    """SimConfig refuses a policy that would accept ARM_SETPOINT, COMMAND_LONG or PARAM_SET unsigned,
    and an unknown message name."""
    for name in ("ARM_SETPOINT", "command_long", "PARAM_SET", "NO_SUCH_MESSAGE"):
        with pytest.raises(ValueError):
            Simulator(SimConfig(signing_key=KEY, signing_allow_unsigned=frozenset({"HEARTBEAT", name})))


def test_keygen_writes_0600_and_an_open_key_is_refused_by_sim_and_daemon(tmp_path):
    """`armbridge keygen` writes a 32-byte key with mode 0600; a key with mode 0644 is refused with a clear
    message by `armbridge sim --key-file` and by `armbridge run` ([signing] key_file), exit status 2."""
    key = tmp_path / "rig.key"
    r = subprocess.run(ARMBRIDGE + ["keygen", str(key)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert stat.S_IMODE(key.stat().st_mode) == 0o600 and len(key.read_bytes()) == 32
    assert simsig.load_key(key) == key.read_bytes()
    os.chmod(key, 0o644)
    r = subprocess.run(ARMBRIDGE + ["sim", "--key-file", str(key)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "device:" not in r.stdout
    assert f"{key} has mode 0644" in r.stderr and "chmod 600" in r.stderr, r.stderr
    cfg = write_config(tmp_path, f'[signing]\nkey_file = "{key}"\n')
    r = subprocess.run(ARMBRIDGE + ["run", "--link", "loop://nothing", "--config", str(cfg), "--out",
                                    str(tmp_path / "logs"), "--duration", "1"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert "mode 0644" in r.stderr and "chmod 600" in r.stderr, r.stderr[-2000:]


def test_signed_daemon_and_signed_simulator_arm_and_move_end_to_end(tmp_path):
    """`armbridge run` with [signing] key_file against `armbridge sim --key-file` (same key, reach
    scenario) as real processes: the bridge reaches ACTIVE, non-zero set-points are sent and applied,
    and no frame is rejected on the host side."""
    key = tmp_path / "rig.key"
    assert subprocess.run(ARMBRIDGE + ["keygen", str(key)], capture_output=True, timeout=60).returncode == 0
    cfg = write_config(tmp_path, f'[signing]\nkey_file = "{key}"\n')
    out = tmp_path / "logs"
    with SimulatorProcess(scenario="reach", rate_hz=250.0, baud=921600, seed=1,
                          extra=["--key-file", str(key), "--param", "WD_TIMEOUT_MS=400"]) as sim:
        d = DaemonProcess(sim.device, out, cfg, ["--duration", "4"]).start()
        rc = d.wait(timeout=90)
    assert rc == 0, d.log[-3000:]
    recs = recordings(out)
    assert recs, d.log[-3000:]
    rec = read_recording(recs[0])
    assert "ACTIVE" in [s["state"] for s in rec.states()], rec.states()
    sp = rec.field("/arm/setpoint", "velocity")
    assert len(sp) and abs(sp).max() > 0.01, "no non-zero set-point sent"
    applied = [d["setpoint_seq"] for _, d in rec.topics["/arm/joint_state"]]
    assert max(applied) > 100, "the simulator applied (almost) no set-point"
    arm_stats = [d for _, d in rec.topics["/link/stats"] if d["link"] == "arm"]
    assert arm_stats and arm_stats[-1]["signature_rejects"] == 0 and arm_stats[-1]["frames_in"] > 100
    # every frame on the wire, both directions, carries a signature
    with open(recs[0], "rb") as f:
        raw = [(ch.topic, bytes(m.data)) for _, ch, m in make_reader(f).iter_messages(
            topics=["/mavlink/rx/arm", "/mavlink/tx/arm"])]
    for topic in ("/mavlink/rx/arm", "/mavlink/tx/arm"):
        frames = [b for t, b in raw if t == topic]
        assert len(frames) > 100, topic
        assert all(b[0] == 0xFD and b[2] & 1 for b in frames), topic
