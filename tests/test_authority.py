"""Who may command the daemon (issue 11, item 9) and one validation for `run` and `--check-config` (item 11).

Authority comes from the link a command arrived on, the sender's ids and its signature, never from a field
the sender sets; with signing on, no unsigned frame drives a decision. Everything here runs over real
links: the simulator as a process (PTY or UDP, signed with --key-file where the rig is), the daemon as a
process or in-process over the same sockets, attack frames packed by pymavlink's generated codec and
written on the wire, outcomes read from the recording (`mcap` reader), the daemon's log and the ACKs.
"""

from __future__ import annotations

import gc
import json
import os
import socket
import stat
import subprocess
import sys
import threading
import time
import tomllib
from contextlib import contextmanager
from pathlib import Path

import pytest
from mcap.reader import make_reader

from armbridge.demo import SimulatorProcess
from armbridge.drivers import armlink as al
from armbridge.drivers.signing import SigningConfig, write_key
from tests.e2e import (ARMBRIDGE, RELAXED_CONFIG, DaemonProcess, read_recording, recordings, wait_for,
                       write_config)
from tests.link_helpers import Packer, free_udp_port, make_transport, recv_n

KEY = bytes(range(7, 39))
WRONG_KEY = bytes(range(140, 172))
GROUND_STATION = (255, 190)   # a listed command sender by default ([commands] command_senders)
CLI_IDS = (255, 25)           # `armbridge arm` ([commands] cli_senders)
STRANGER = (42, 42)
SIM_RELAXED = ["--param", "WD_TIMEOUT_MS=400"]


# --- helpers ---------------------------------------------------------------------------------------



def _quiet_scenario(tmp: Path, presses: tuple = ()) -> Path:
    """At neutral for a minute, TANGENTIAL selected; ARM pressed for 0.3 s at each time in `presses`."""
    rows = [{"t_s": 0.0, "u1": 0, "u2": 0, "u3": 0, "buttons": 0, "selector": 1}]
    for t in presses:
        rows += [{"t_s": t, "u1": 0, "u2": 0, "u3": 0, "buttons": 1, "selector": 1},
                 {"t_s": t + 0.3, "u1": 0, "u2": 0, "u3": 0, "buttons": 0, "selector": 1}]
    rows.append({"t_s": 60.0, "u1": 0, "u2": 0, "u3": 0, "buttons": 0, "selector": 1})
    p = tmp / "quiet.json"
    p.write_text(json.dumps(rows))
    return p


def _key_file(tmp: Path) -> Path:
    p = tmp / "rig.key"
    write_key(p, KEY)
    return p


def _command_long(target=(1, 191), param1=1.0, param3=0.0, command=al.MAV_CMD_COMPONENT_ARM_DISARM):
    return al.MAVLink_command_long_message(target[0], target[1], command, 0, param1, 0, param3, 0, 0, 0, 0)


class Wire:
    """An attacker's (or a plain ground station's) UDP socket: frames packed by the generated codec."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)

    def send(self, port: int, msg, sender=GROUND_STATION, key: bytes | None = None) -> bytes:
        raw = Packer(*sender, key=key).pack(msg)
        self.sock.sendto(raw, ("127.0.0.1", port))
        return raw

    def command(self, port: int, sender, param1=1.0, param3=0.0, key=None, wait_s=1.5) -> int | None:
        """Send an arm (param1 1) or disarm (0) request; the daemon's COMMAND_ACK result, or None."""
        self.send(port, _command_long(param1=param1, param3=param3), sender, key)
        return self.ack(sender, wait_s)

    def ack(self, sender, wait_s=1.5) -> int | None:
        """The result of the next COMMAND_ACK addressed to `sender`, or None."""
        mav = al.MAVLink(None, 0, 0)
        mav.robust_parsing = True
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            try:
                data = self.sock.recv(65535)
            except socket.timeout:
                continue
            for m in mav.parse_buffer(data) or []:
                if m.get_type() == "COMMAND_ACK" and (m.target_system, m.target_component) == tuple(sender):
                    return m.result
        return None

    def close(self):
        self.sock.close()


@contextmanager
def udp_sim(tmp: Path, scenario: Path, key: Path | None = None):
    """`armbridge sim --udp 0` (unpaced) as a process; yields its URL."""
    cmd = ARMBRIDGE + ["sim", "--udp", "0", "--baud", "0", "--rate", "250", "--seed", "1",
                       "--scenario", str(scenario)] + SIM_RELAXED + (["--key-file", str(key)] if key else [])
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        line = p.stdout.readline()
        assert line.startswith("device: udp://"), line
        yield line.split(":", 1)[1].strip()
    finally:
        p.terminate()
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
        p.stdout.close()


@contextmanager
def in_process_daemon(tmp: Path, link_url: str, extra_toml: str = "", operator_port: int | None = None,
                      duration_s: float = 30.0):
    """armbridge.daemon.Daemon over a real UDP link, run on a thread; yields it once its links are open.
    On exit it stops, and `daemon.recording` is the recording read back."""
    from armbridge.config import from_mapping
    from armbridge.daemon import Daemon

    text = RELAXED_CONFIG + "\n" + extra_toml
    config = from_mapping(tomllib.loads(text), source="test.toml", text=text)
    op = f"udp://127.0.0.1:{operator_port}?listen=1" if operator_port else ""
    daemon = Daemon(config, [link_url], operator_url=op, out_dir=tmp / "logs")
    switch = sys.getswitchinterval()
    t = threading.Thread(target=daemon.run, kwargs={"duration_s": duration_s}, daemon=True)
    t.start()
    try:
        assert wait_for(lambda: daemon.arm_link.is_open and daemon.arm_link.address is not None, 10)
        yield daemon
    finally:
        daemon.stop()
        t.join(30)
        assert not t.is_alive(), "the daemon did not stop"
        # run() tunes the process for its loop; give the rest of the test session its defaults back
        sys.setswitchinterval(switch)
        gc.unfreeze()
    daemon.recording = read_recording(recordings(tmp / "logs")[0])


def _raw_frames(path: Path, topic: str) -> list[bytes]:
    with open(path, "rb") as f:
        return [bytes(m.data) for _, ch, m in make_reader(f).iter_messages(topics=[topic])]


def _states(daemon) -> list[str]:
    return [s[0] for s in daemon.summary.transitions]


# --- item 9: who may arm -----------------------------------------------------------------------------

def test_strangers_and_the_cli_ids_cannot_arm_when_sources_exclude_them(tmp_path):
    """[daemon] sources = [button, command] (the CLI may not arm). Defect on 8161f93: the source was
    param3's ("cli" iff param3 == 1), so a stranger sysid, or the CLI leaving param3 at 0, armed the rig.
    Now a sender outside [commands] is DENIED and never arms, nor does the CLI's (255, 25) with any param3;
    a listed ground station still arms (the rig was armable all along), but only with param1 exactly 1
    (on 8161f93 param1 >= 0.5 armed), and a disarm from the stranger is obeyed (stop wins: docs/daemon.md)."""
    port = free_udp_port()
    out = tmp_path / "logs"
    cfg = write_config(tmp_path, base=RELAXED_CONFIG.replace("[daemon]\n", '[daemon]\nsources = ["button", "command"]\n'))
    wire = Wire()
    try:
        with SimulatorProcess(scenario=str(_quiet_scenario(tmp_path)), rate_hz=250, baud=921600, seed=1,
                              extra=SIM_RELAXED) as sim:
            d = DaemonProcess(sim.device, out, cfg, ["--operator", f"udp://127.0.0.1:{port}?listen=1",
                                                      "--duration", "12"]).start()
            try:
                assert wait_for(lambda: "DISCONNECTED -> DISARMED" in d.log, 30), d.log[-2000:]
                time.sleep(0.6)  # past arm_neutral_hold_s: an allowed request would arm now
                acks = {
                    "stranger": wire.command(port, STRANGER, param3=0.0),
                    "stranger param3=1": wire.command(port, STRANGER, param3=1.0),
                    "cli ids, param3=0": wire.command(port, CLI_IDS, param3=0.0),
                }
                time.sleep(0.5)
                armed_early = "-> ACTIVE" in d.log
                assert not armed_early, f"armed by a sender that may not arm: {acks}\n{d.log[-1500:]}"
                assert acks == {k: al.MAV_RESULT_DENIED for k in acks}, acks
                # only param1 == 1 arms: 2 (or NaN) from a real operator is a malformed request, taken as a
                # stop and ACKed DENIED (a tool that meant to arm must not read "accepted")
                assert wire.command(port, GROUND_STATION, param1=2.0) == al.MAV_RESULT_DENIED
                assert wire.command(port, GROUND_STATION, param1=float("nan")) == al.MAV_RESULT_DENIED
                time.sleep(0.5)
                assert "-> ACTIVE" not in d.log, d.log[-1500:]
                assert wire.command(port, STRANGER, param1=0.0) == al.MAV_RESULT_ACCEPTED  # a stop: obeyed
                # the stop is judged in its own observation (one tick); an arm in the same one is refused
                time.sleep(0.2)
                assert wire.command(port, GROUND_STATION) == al.MAV_RESULT_ACCEPTED
                assert wait_for(lambda: "DISARMED -> ACTIVE" in d.log, 10), d.log[-2000:]
                assert wire.command(port, STRANGER, param1=0.0) == al.MAV_RESULT_ACCEPTED
                assert wait_for(lambda: "ACTIVE -> DISARMED" in d.log, 10), d.log[-2000:]
            finally:
                d.signal(2)
                rc = d.wait(30)
    finally:
        wire.close()
    assert rc == 0, d.log[-2000:]
    states = read_recording(recordings(out)[0]).states()
    active = [s for s in states if s["state"] == "ACTIVE"]
    assert [s["reason"] for s in active] == ["armed by command"], states
    assert any(s["reason"] == "disarmed by stop from 42/42 on the operator link" for s in states), states
    assert "refused" in d.log and "42/42" in d.log
    out_lines = d.proc.stdout.read()
    assert "commands refused: 3," in out_lines, out_lines


def test_command_long_on_the_arm_link_cannot_arm(tmp_path):
    """Defect on 8161f93: COMMAND_LONG was obeyed on any link, so a frame on the arm link (here a datagram
    to the daemon's UDP socket, from a listed ground station's ids) armed the rig. Now only the links in
    [commands] links (the operator link by default) carry commands, and a UDP arm link hears only its
    device: the stranger's datagrams are not even delivered (not in the recording, nothing refused, no
    reply on the arm link); the same command on the operator link arms. (A COMMAND_LONG that does reach
    the arm link, from the device's side of the wire, is refused: tests/adversarial/test_attack_operator.py.)"""
    port = free_udp_port()
    wire = Wire()
    try:
        with udp_sim(tmp_path, _quiet_scenario(tmp_path)) as url, \
                in_process_daemon(tmp_path, url, operator_port=port) as d:
            assert wait_for(lambda: d.supervisor.state.value == "DISARMED", 30), _states(d)
            time.sleep(0.6)
            arm_port = d.arm_link.address[1]
            sent = [wire.send(arm_port, _command_long(), GROUND_STATION) for _ in range(5)]
            time.sleep(1.0)
            assert d.supervisor.state.value == "DISARMED", d.summary.transitions
            assert d.summary.commands_refused == 0, d.summary.commands_refused   # never delivered
            # a disarm and an arm in one datagram reach one observation: stop wins, and the arm's ACK says
            # so (on 48277d5 it said ACCEPTED, for an arm the daemon then refused)
            both = Packer(*STRANGER).pack(_command_long(param1=0.0)) + Packer(*GROUND_STATION).pack(_command_long())
            wire.sock.sendto(both, ("127.0.0.1", port))
            assert wire.ack(GROUND_STATION) == al.MAV_RESULT_TEMPORARILY_REJECTED
            assert d.supervisor.state.value == "DISARMED", d.summary.transitions
            # the ACK of an arm carries the verdict: ACCEPTED means ACTIVE already
            assert wire.command(port, GROUND_STATION) == al.MAV_RESULT_ACCEPTED
            assert d.supervisor.state.value == "ACTIVE", d.summary.transitions
    finally:
        wire.close()
    rx = _raw_frames(d.recording.path, "/mavlink/rx/arm")
    assert not any(s in rx for s in sent), "a stranger's datagram reached the connected arm link"
    assert rx, "nothing recorded from the arm link: the test proves nothing"
    tx = _raw_frames(d.recording.path, "/mavlink/tx/arm")
    mav = al.MAVLink(None, 0, 0)
    assert not any(mav.decode(bytearray(f)).get_type() == "COMMAND_ACK" for f in tx), "a reply on the arm link"
    assert [s["reason"] for s in d.recording.states() if s["state"] == "ACTIVE"] == ["armed by command"]


@pytest.mark.slow  # run by .ci/run's second step (pytest -m slow): the default run's 10-minute budget
def test_unsigned_heartbeat_claiming_disabled_does_not_fault_a_signed_active_rig(tmp_path):
    """Defect on 8161f93: with signing on, HEARTBEAT may arrive unsigned (for liveness), and the daemon set
    the controller's enabled state from any HEARTBEAT's custom_mode, so a stream of unsigned HEARTBEATs
    from "(1, 1)" saying DISABLED faulted an ACTIVE rig ("controller not enabled ... after arming"). Now an
    unsigned frame drives nothing (tests/adversarial/test_attack_operator.py::
    test_forged_unsigned_disabled_heartbeat_does_not_drive_a_signed_rig injects them on the wire itself),
    and here, sent from another local port to the UDP arm link, they are not even delivered: the link's
    socket is connected to its device. The rig (armed by the patient's signed button) stays ACTIVE."""
    key = _key_file(tmp_path)
    wire = Wire()
    forged = al.MAVLink_heartbeat_message(al.MAV_TYPE_GENERIC, al.MAV_AUTOPILOT_INVALID, 0,
                                          al.ARM_CONTROLLER_STATE_DISABLED, al.MAV_STATE_STANDBY, 3)
    try:
        with udp_sim(tmp_path, _quiet_scenario(tmp_path, presses=(3.0, 6.0, 9.0, 12.0)), key) as url, \
                in_process_daemon(tmp_path, url, f'[signing]\nkey_file = "{key}"\n') as d:
            assert wait_for(lambda: d.supervisor.state.value == "ACTIVE", 30), d.summary.transitions
            time.sleep(d.config.daemon.enable_timeout_s + 0.3)
            assert d.supervisor.state.value == "ACTIVE", d.summary.transitions
            arm_port = d.arm_link.address[1]
            sent = []
            t_end = time.monotonic() + 1.5
            while time.monotonic() < t_end:
                sent.append(wire.send(arm_port, forged, sender=(1, 1)))
                time.sleep(0.002)
            time.sleep(0.2)
            assert d.supervisor.state.value == "ACTIVE", d.summary.transitions
            assert not d.summary.faults, d.summary.faults
    finally:
        wire.close()
    rx = set(_raw_frames(d.recording.path, "/mavlink/rx/arm"))
    delivered = sum(1 for s in sent if s in rx)
    assert len(sent) > 300 and delivered == 0, f"{delivered}/{len(sent)} forged heartbeats reached the daemon"
    assert rx, "nothing recorded from the arm link: the test proves nothing"
    assert not [s for s in d.recording.states() if s["state"] == "FAULT"]
    # replay applies the daemon's rule (unsigned frames drive nothing) and stays bit-exact
    r = subprocess.run([sys.executable, "-m", "armbridge.cli", "replay", str(d.recording.path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "bit-identical" in r.stdout, r.stdout + r.stderr


@pytest.fixture(scope="module")
def signed_operator_session(tmp_path_factory):
    """A signed rig (daemon and simulator as processes, one key) with an operator link; on it: an unsigned
    arm request, one signed with the wrong key, then `armbridge arm --key-file`, `armbridge disarm
    --key-file`. Outcomes collected for the tests below (each is its own defect on 8161f93)."""
    tmp = tmp_path_factory.mktemp("signed_operator")
    key = _key_file(tmp)
    port = free_udp_port()
    out = tmp / "logs"
    cfg = write_config(tmp, f'[signing]\nkey_file = "{key}"\n')
    res = {}
    wire = Wire()
    to = ["--to", f"udp://127.0.0.1:{port}", "--key-file", str(key)]
    try:
        with SimulatorProcess(scenario=str(_quiet_scenario(tmp)), rate_hz=250, baud=921600, seed=1,
                              extra=SIM_RELAXED + ["--key-file", str(key)]) as sim:
            # ended by the signal below, not by a duration (two CLI start-ups take seconds on a loaded box)
            d = DaemonProcess(sim.device, out, cfg, ["--operator", f"udp://127.0.0.1:{port}?listen=1",
                                                      "--duration", "120"]).start()
            try:
                assert wait_for(lambda: "DISCONNECTED -> DISARMED" in d.log, 30), d.log[-2000:]
                time.sleep(0.6)
                res["unsigned_ack"] = wire.command(port, GROUND_STATION)
                res["wrong_key_ack"] = wire.command(port, GROUND_STATION, key=WRONG_KEY)
                time.sleep(0.5)
                res["armed_unauthenticated"] = "-> ACTIVE" in d.log
                r = subprocess.run(ARMBRIDGE + ["arm"] + to, capture_output=True, text=True, timeout=30)
                res["arm"] = (r.returncode, r.stdout + r.stderr)
                res["active_after_cli"] = wait_for(lambda: "DISARMED -> ACTIVE" in d.log, 10)
                r = subprocess.run(ARMBRIDGE + ["disarm"] + to, capture_output=True, text=True, timeout=30)
                res["disarm"] = (r.returncode, r.stdout + r.stderr)
                res["disarmed_after_cli"] = wait_for(lambda: "ACTIVE -> DISARMED" in d.log, 10)
            finally:
                d.signal(2)
                res["rc"] = d.wait(30)
    finally:
        wire.close()
    res["log"] = d.log
    res["rec"] = read_recording(recordings(out)[0])
    return res


def test_an_unsigned_or_wrongly_signed_command_cannot_arm_a_signed_rig(signed_operator_session):
    """Defect on 8161f93: the operator link was opened without signing, so one unsigned COMMAND_LONG
    armed a rig configured for signing. Now the operator link is signed: both requests are rejected by
    the link (counted as unsigned_rejected / signature_rejects in /link/stats), unanswered, and the rig
    stays DISARMED."""
    res = signed_operator_session
    assert not res["armed_unauthenticated"], res["log"][-2000:]
    assert res["unsigned_ack"] is None and res["wrong_key_ack"] is None, res
    op = [d for _, d in res["rec"].topics["/link/stats"] if d["link"] == "operator"]
    assert op and op[-1]["signature_rejects"] >= 1, op[-1:]
    rx = _raw_frames(res["rec"].path, "/mavlink/tx/operator")
    assert rx and all(f[0] == 0xFD and f[2] & al.MAVLINK_IFLAG_SIGNED for f in rx), "unsigned replies"


def test_armbridge_arm_with_the_key_arms_a_signed_rig_and_disarm_disarms(signed_operator_session):
    """`armbridge arm --key-file K` signs its request (as the CLI's ids, source "cli") and only counts the
    daemon's signed ACK: the signed rig goes ACTIVE; `armbridge disarm --key-file K` returns it to
    DISARMED. On 8161f93 `--key-file` does not exist (exit 2), and an unsigned CLI would not be heard."""
    res = signed_operator_session
    assert res["arm"][0] == 0 and "ACCEPTED" in res["arm"][1], res["arm"]
    assert res["active_after_cli"], res["log"][-2000:]
    assert res["disarm"][0] == 0 and res["disarmed_after_cli"], (res["disarm"], res["log"][-2000:])
    assert res["rc"] == 0
    states = res["rec"].states()
    assert [s["reason"] for s in states if s["state"] == "ACTIVE"] == ["armed by cli"], states
    assert any(s["reason"] == "disarmed by operator command" for s in states), states


# --- the link tells whether a frame was signed ---------------------------------------------------

def test_received_says_whether_the_signature_was_verified():
    """armbridge.drivers.link.Received.signed: True only for a frame whose signature verified against the link's key;
    an unsigned HEARTBEAT the policy lets through is False; a signed frame on a link without a key is
    False (nothing verified it). On 8161f93 Received has no such field: the daemon could not tell."""
    hb = al.MAVLink_heartbeat_message(al.MAV_TYPE_GENERIC, al.MAV_AUTOPILOT_INVALID, 0, 1, 4, 3)
    link, peer = make_transport("pty", signing=SigningConfig(KEY))
    try:
        peer.write(Packer(1, 1, KEY).pack(hb) + Packer(1, 1).pack(hb))
        got = recv_n(link, 2)
        assert [r.signed for r in got] == [True, False]
    finally:
        link.close()
        peer.close()
    link, peer = make_transport("pty")
    try:
        peer.write(Packer(1, 1, KEY).pack(hb) + Packer(1, 1).pack(hb))
        assert [r.signed for r in recv_n(link, 2)] == [False, False]
    finally:
        link.close()
        peer.close()


# --- the config: allow_unsigned, [commands] -------------------------------------------------------

DECISION_MESSAGES = ["COMMAND_LONG", "ARM_TRANSDUCER", "ARM_JOINT_STATE", "ARM_CONTROLLER_STATUS",
                     "COMMAND_ACK", "PARAM_VALUE", "ARM_SETPOINT"]


@pytest.mark.parametrize("name", DECISION_MESSAGES)
def test_allow_unsigned_refuses_every_message_that_drives_a_decision(tmp_path, name):
    """`[signing] allow_unsigned` naming a message the daemon acts on is a ConfigError naming the key and
    the message. On 8161f93 only ARM_SETPOINT was refused; the others loaded."""
    from armbridge.config import ConfigError, load_config
    p = tmp_path / "au.toml"
    p.write_text(f'[signing]\nallow_unsigned = ["HEARTBEAT", "{name.lower()}"]\n')
    with pytest.raises(ConfigError, match=rf"\[signing\] allow_unsigned\[1\]: {name} is never accepted "
                                          r"unsigned while signing is on \("):
        load_config(p)


def test_check_config_refuses_command_long_in_allow_unsigned(tmp_path):
    """The same through `armbridge run --check-config`: exit 2, one line (on 8161f93: "OK", exit 0)."""
    p = tmp_path / "au.toml"
    p.write_text('[links]\narm = "loop://x"\n[signing]\nallow_unsigned = ["HEARTBEAT", "COMMAND_LONG"]\n')
    r = subprocess.run(ARMBRIDGE + ["run", "--config", str(p), "--check-config"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and r.stdout == "", (r.returncode, r.stdout, r.stderr)
    assert r.stderr.strip().splitlines() == [
        f"armbridge run: {p}: [signing] allow_unsigned[1]: COMMAND_LONG is never accepted unsigned while "
        "signing is on (commands arm and disarm)"]


@pytest.mark.parametrize("toml, words", [
    ('links = ["operator", "radio"]', "[commands] links[1]: unknown link 'radio'"),
    ("cli_senders = [[255]]", "[commands] cli_senders[0]: expected [sysid, compid]"),
    ("command_senders = [[0, 190]]", "[commands] command_senders[0]: expected [sysid, compid], each 1..255"),
    ("cli_senders = [[255, 190]]", "sender [255, 190] is in both cli_senders and command_senders"),
])
def test_commands_section_is_validated(tmp_path, toml, words):
    from armbridge.config import ConfigError, load_config
    p = tmp_path / "c.toml"
    p.write_text(f"[commands]\n{toml}\n")
    with pytest.raises(ConfigError) as info:
        load_config(p)
    assert str(p) in str(info.value) and words in str(info.value), str(info.value)


def test_command_source_comes_from_link_and_sender_only():
    """armbridge.daemon.authority.command_source: the arm source of a (link, sender), or None and why."""
    from armbridge.daemon.authority import command_source, trusted
    from armbridge.config import CommandsConfig
    c = CommandsConfig()
    assert command_source(c, "operator", CLI_IDS) == ("cli", "")
    assert command_source(c, "operator", GROUND_STATION) == ("command", "")
    src, why = command_source(c, "operator", STRANGER)
    assert src is None and "42/42 is not an operator" in why
    src, why = command_source(c, "arm", GROUND_STATION)
    assert src is None and "not accepted on the arm link" in why
    c2 = CommandsConfig(links=("operator", "arm"))
    assert command_source(c2, "arm", GROUND_STATION) == ("command", "")
    assert trusted(signing_on=False, signed=False) and trusted(True, True) and not trusted(True, False)


def test_the_cli_finds_the_daemon_and_the_key_from_its_config(tmp_path):
    """`armbridge arm --config F`: the key from [signing] key_file, the address from [links] operator
    without `listen`."""
    from armbridge.daemon.operator import _client_url, _target
    key = _key_file(tmp_path)
    p = tmp_path / "c.toml"
    p.write_text(f'[links]\noperator = "udp://127.0.0.1:14999?listen=1"\n[signing]\nkey_file = "{key}"\n')

    class Args:
        config, key_file, to = str(p), None, None
    url, signing = _target(Args)
    assert url == "udp://127.0.0.1:14999" and signing.key == KEY
    assert _client_url("tcp://127.0.0.1:5?listen=1") == "tcp://127.0.0.1:5"


# --- item 11: one validation for `run` and `--check-config` ---------------------------------------

def _bad_key_cases(tmp: Path) -> dict:
    missing = tmp / "missing.key"
    folder = tmp / "keydir"
    folder.mkdir()
    fifo = tmp / "key.fifo"
    os.mkfifo(fifo)
    real = tmp / "open.key"
    real.write_bytes(KEY)
    os.chmod(real, 0o644)
    link = tmp / "link.key"
    link.symlink_to(real)
    return {
        "missing": (missing, f"signing key file {missing}: cannot stat: No such file or directory"),
        "directory": (folder, f"signing key file {folder}: not a regular file (a directory)"),
        "fifo": (fifo, f"signing key file {fifo}: not a regular file (a FIFO)"),
        "0644-behind-symlink": (link, f"signing key file {link} (a symlink to {real}) has mode 0644: it must "
                                      f"not be readable by group or others (run: chmod 600 {link})"),
    }


def _run(args, timeout=60):
    return subprocess.run(ARMBRIDGE + ["run"] + args, capture_output=True, text=True, timeout=timeout)


def _error_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("armbridge run: ")]


@pytest.mark.parametrize("case", ["missing", "directory", "fifo", "0644-behind-symlink"])
def test_check_config_and_run_refuse_the_same_bad_key_file_with_the_same_line(tmp_path, case):
    """On 8161f93 `--check-config` said OK to each of these (it checked the file's syntax only) while `run`
    refused it. Now both exit 2 with the same single line naming [signing] key_file and what is wrong."""
    path, what = _bad_key_cases(tmp_path)[case]
    cfg = tmp_path / "rig.toml"
    cfg.write_text(f'[links]\narm = "loop://authority-{case}"\n[signing]\nkey_file = "{path}"\n')
    expected = f"armbridge run: {cfg}: [signing] key_file: {what}"
    r = _run(["--config", str(cfg), "--check-config"])
    assert (r.returncode, r.stdout, r.stderr.strip().splitlines()) == (2, "", [expected]), r
    r = _run(["--config", str(cfg), "--no-record", "--duration", "1"])
    assert r.returncode == 2 and _error_lines(r.stderr) == [expected], r.stderr[-2000:]


@pytest.mark.parametrize("url, key, words", [
    ("ftp://example.org/arm", "[links] arm", "link URL 'ftp://example.org/arm': unknown scheme 'ftp'"),
    ("udp://127.0.0.1:14560?bogus=1", "[links] arm", "unknown option(s) bogus"),
    ("udp://127.0.0.1:14560?listen=maybe", "[links] arm", "URL option listen='maybe': expected 1/0"),
    ("serial:///dev/ttyUSB0?baud=0", "[links] arm", "baud must be positive"),
])
def test_check_config_and_run_refuse_the_same_bad_link_url(tmp_path, url, key, words):
    """The URL goes through the link handler's own parsing (armbridge.drivers.link.check_url) in both. On 8161f93
    `--check-config` said OK."""
    cfg = tmp_path / "rig.toml"
    cfg.write_text(f'[links]\narm = "{url}"\n')
    r = _run(["--config", str(cfg), "--check-config"])
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r
    assert lines[0].startswith(f"armbridge run: {cfg}: {key}: ") and words in lines[0], lines
    r2 = _run(["--config", str(cfg), "--no-record", "--duration", "1"])
    assert r2.returncode == 2 and _error_lines(r2.stderr) == lines, r2.stderr[-2000:]


def test_check_config_names_the_operator_url_and_the_command_line(tmp_path):
    """A bad --operator / --link given on the command line is named as such."""
    cfg = tmp_path / "ok.toml"
    cfg.write_text("")
    r = _run(["--config", str(cfg), "--link", "loop://a", "--operator", "ftp://x", "--check-config"])
    assert r.returncode == 2 and r.stderr.startswith("armbridge run: --operator: link URL 'ftp://x'"), r.stderr
    r = _run(["--config", str(cfg), "--link", "tcp://nohost", "--check-config"])
    assert r.returncode == 2 and "armbridge run: --link: link URL 'tcp://nohost': expected HOST:PORT" in r.stderr


def test_check_config_accepts_a_good_signed_config_and_prints_warnings(tmp_path):
    """A good key (0600, behind a symlink is fine) and good URLs: OK, exit 0; a source allowed with no sender
    to have it is a warning, not an error."""
    key = _key_file(tmp_path)
    (tmp_path / "via.key").symlink_to(key)
    cfg = tmp_path / "rig.toml"
    cfg.write_text(f'[links]\narm = "udp://127.0.0.1:14555"\noperator = "udp://127.0.0.1:14560?listen=1"\n'
                   f'[commands]\ncli_senders = []\n[signing]\nkey_file = "{tmp_path / "via.key"}"\n')
    r = _run(["--config", str(cfg), "--check-config"])
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() == [
        f"{cfg}: warning: [daemon] sources allows 'cli' but [commands] cli_senders is empty: no sender has it",
        f"{cfg}: OK"]
    assert stat.S_IMODE(key.stat().st_mode) == 0o600


def test_a_huge_key_file_is_refused_without_reading_it(tmp_path):
    """Size is checked before reading: a 1 GiB sparse file is refused at once."""
    from armbridge.drivers.signing import SigningError, load_key
    p = tmp_path / "huge.key"
    with open(p, "wb") as f:
        f.truncate(1 << 30)
    os.chmod(p, 0o600)
    t0 = time.monotonic()
    with pytest.raises(SigningError, match=r"1073741824 bytes, too large for a key"):
        load_key(p)
    assert time.monotonic() - t0 < 1.0


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))
