"""Operator commands to a running daemon: `armbridge arm` and `armbridge disarm`.

    armbridge arm    [--to udp://127.0.0.1:14560] [--config rig.toml | --key-file KEY] [--timeout S]
    armbridge disarm [--to udp://127.0.0.1:14560] [--config rig.toml | --key-file KEY]

Sends COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM to the daemon (sysid 1, compid 191) on its operator
link (`armbridge run --operator udp://127.0.0.1:14560?listen=1`), waits for the COMMAND_ACK and prints
the daemon's STATUSTEXT replies (the outcome of the arming checks). Any ground station can do the same.

The CLI authenticates like any other operator: it sends as sysid 255, compid 25 (`--sysid`, `--compid`),
which the daemon's `[commands] cli_senders` names as the arm source "cli", and it signs with the rig's key
when it has one (`--key-file`, or `[signing] key_file` of `--config`, whose `[links] operator` also gives
the default `--to`). A daemon with signing on ignores unsigned commands; only a signed COMMAND_ACK counts.
"""

from __future__ import annotations

import argparse
import sys
import time
import urllib.parse

from armbridge.drivers import armlink
from armbridge.drivers.names import CLI, HOST

DEFAULT_URL = "udp://127.0.0.1:14560"
RESULTS = {v: k for k, v in vars(armlink).items() if k.startswith("MAV_RESULT_") and isinstance(v, int)}


#: The daemon's safety state in its HEARTBEAT (ARM_HOST_STATE in custom_mode) and as MAV_STATE in
#: system_status, so a stock ground station shows it too (MAVProxy, QGroundControl: armed, critical).
_HOST_STATES = {v: k.removeprefix("ARM_HOST_STATE_") for k, v in vars(armlink).items()
                if k.startswith("ARM_HOST_STATE_") and k != "ARM_HOST_STATE_ENUM_END"}
_MAV_STATE = {"DISCONNECTED": armlink.MAV_STATE_UNINIT, "DISARMED": armlink.MAV_STATE_STANDBY,
              "ACTIVE": armlink.MAV_STATE_ACTIVE, "FAULT": armlink.MAV_STATE_CRITICAL}


def host_heartbeat(state: str) -> armlink.MAVLink_heartbeat_message:
    """The daemon's HEARTBEAT in safety state `state` (a bridge.daemon.safety.State value): what an
    operator tool knows of the rig from the operator link alone, once a second."""
    base = armlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if state == "ACTIVE":
        base |= armlink.MAV_MODE_FLAG_SAFETY_ARMED
    return armlink.MAVLink_heartbeat_message(
        type=armlink.MAV_TYPE_ONBOARD_CONTROLLER, autopilot=armlink.MAV_AUTOPILOT_INVALID, base_mode=base,
        custom_mode=getattr(armlink, f"ARM_HOST_STATE_{state}"), system_status=_MAV_STATE[state],
        mavlink_version=3)


def host_state(msg) -> str | None:
    """The safety state a daemon's HEARTBEAT reports, or None if it reports none (another component,
    a daemon from before ARM_HOST_STATE, or values out of range: nothing is guessed)."""
    state = _HOST_STATES.get(msg.custom_mode)
    if not msg.base_mode & armlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED or state is None:
        return None
    if bool(msg.base_mode & armlink.MAV_MODE_FLAG_SAFETY_ARMED) != (state == "ACTIVE"):
        return None   # inconsistent flags: not a state to show
    return state


def arm_command(arm: bool) -> armlink.MAVLink_command_long_message:
    """COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM to the daemon: param1 1 asks to arm, 0 disarms."""
    # param3 carries nothing: the daemon knows the sender by its link, ids and signature
    return armlink.MAVLink_command_long_message(HOST.sysid, HOST.compid, armlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                                0, 1.0 if arm else 0.0, 0, 0, 0, 0, 0, 0)


def daemon_reply(rx, signing, sender: tuple[int, int]) -> tuple[str, object] | None:
    """What a received frame tells an operator tool that sent as `sender`: ("ack", result) for the
    daemon's COMMAND_ACK of an arm/disarm to it, ("text", str) for its STATUSTEXT, ("heartbeat", msg),
    or None (another sender, or unsigned while the tool signs: only the daemon's signed replies count)."""
    if rx is None or (rx.msg.get_srcSystem(), rx.msg.get_srcComponent()) != HOST:
        return None
    if signing is not None and not rx.signed:
        return None
    m = rx.msg
    kind = m.get_type()
    if kind == "COMMAND_ACK" and m.command == armlink.MAV_CMD_COMPONENT_ARM_DISARM \
            and (m.target_system, m.target_component) == tuple(sender):
        return "ack", m.result
    if kind == "STATUSTEXT":
        return "text", m.text
    if kind == "HEARTBEAT":
        return "heartbeat", m
    return None


def send_arm_command(url: str, arm: bool, timeout_s: float = 2.0, *, signing=None,
                     sender: tuple[int, int] = CLI) -> tuple[int | None, list[str]]:
    """Send an arm (or disarm) request as `sender`, signed with `signing` (a armbridge.drivers.signing.SigningConfig)
    if given; return the daemon's ACK result (None on timeout) and its status texts."""
    from armbridge.drivers.link import open_link

    texts: list[str] = []
    with open_link(url, source_system=sender[0], source_component=sender[1], signing=signing,
                   heartbeat=False, name="operator") as link:
        link.send(arm_command(arm))
        result = None
        deadline = time.monotonic() + timeout_s
        settle = None
        while time.monotonic() < (settle or deadline):
            reply = daemon_reply(link.recv(timeout=0.05), signing, sender)
            if reply is None:
                continue
            if reply[0] == "ack" and result is None:
                result = reply[1]
                settle = time.monotonic() + 0.5  # collect the daemon's verdict texts
            elif reply[0] == "text":
                texts.append(reply[1])
        return result, texts


def _client_url(operator_url: str) -> str:
    """The daemon's operator URL as a client reaches it: the same address without `listen`."""
    u = urllib.parse.urlsplit(operator_url)
    query = [(k, v) for k, v in urllib.parse.parse_qsl(u.query, keep_blank_values=True) if k != "listen"]
    return urllib.parse.urlunsplit(u._replace(query=urllib.parse.urlencode(query)))


ARM_HELP = ("Ask a running daemon to arm: COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM param1=1 to the daemon "
            f"{HOST} on its operator link. The daemon arms only from DISARMED, with the patient's inputs at "
            "neutral, the calibration confirmed and this sender allowed ([commands] cli_senders, signed when "
            "signing is on); its STATUSTEXT replies say why not.")
DISARM_HELP = ("Ask a running daemon to disarm: COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM param1=0. Stop wins: "
               "the daemon obeys a disarm from any sender whose frame its link accepts, in any state, and "
               "sends zero set-points and disables the controller.")
EXIT_HELP = ("Exit 0 accepted (for arm: the rig is ACTIVE), 1 refused or no COMMAND_ACK, 2 bad arguments "
             "(URL, key file, config).")


def cli(argv: list[str], prog: str = "armbridge arm") -> int:
    arm = not prog.endswith("disarm")
    ap = argparse.ArgumentParser(prog=prog, description=f"{ARM_HELP if arm else DISARM_HELP} {EXIT_HELP}")
    ap.add_argument("--to", metavar="URL",
                    help=f"daemon's operator link (default: [links] operator of --config, else {DEFAULT_URL})")
    ap.add_argument("--config", metavar="FILE", help="the daemon's TOML config: its signing key and operator link")
    ap.add_argument("--key-file", metavar="PATH", help="sign with this key (default: [signing] key_file of --config)")
    ap.add_argument("--sysid", type=int, default=CLI.sysid, help=f"sender sysid (default {CLI.sysid})")
    ap.add_argument("--compid", type=int, default=CLI.compid, help=f"sender compid (default {CLI.compid})")
    ap.add_argument("--timeout", type=float, default=2.0, metavar="S", help="wait this long for the ACK")
    args = ap.parse_args(argv)
    try:
        url, signing = _target(args)
        result, texts = send_arm_command(url, arm, args.timeout, signing=signing, sender=(args.sysid, args.compid))
    except Exception as err:
        print(f"{prog}: {err}", file=sys.stderr)
        return 2
    for t in texts:
        print(f"daemon: {t}")
    if result is None:
        print(f"{prog}: no COMMAND_ACK from the daemon at {url} within {args.timeout:g} s"
              + ("" if signing else " (unsigned: a daemon with signing on ignores it; --key-file)"), file=sys.stderr)
        return 1
    print(f"{prog}: {RESULTS.get(result, result)}")
    return 0 if result == armlink.MAV_RESULT_ACCEPTED else 1


def _target(args) -> tuple[str, object]:
    return resolve_target(args.to, args.config, args.key_file)


def resolve_target(to: str | None, config_path: str | None, key_file: str | None) -> tuple[str, object]:
    """The daemon's operator URL (`to`, else `[links] operator` of the config as a client reaches it, else
    DEFAULT_URL) and the signing to use (`key_file`, else `[signing] key_file` of the config; None)."""
    from armbridge.drivers.signing import SigningConfig

    operator_url, allow = "", None
    if config_path:
        from armbridge.config import load_config
        config = load_config(config_path)
        key_file = key_file or config.signing.key_file
        operator_url = config.links.operator
        allow = set(config.signing.allow_unsigned)
    url = to or (_client_url(operator_url) if operator_url else DEFAULT_URL)
    signing = None
    if key_file:
        signing = SigningConfig.from_key_file(key_file, **({} if allow is None else {"allow_unsigned": allow}))
    return url, signing
