"""Who may command the daemon, pure: where a command came from in, its arm source (or why none) out.

Authority comes from facts the sender cannot choose freely: the link a COMMAND_LONG arrived on (a link
is a device, a socket the daemon bound), the sender's (sysid, compid) and, with signing on, a verified
signature (the link layer rejects unsigned commands; `trusted` below is the daemon's second check).
Nothing inside the command (param3 once meant "cli") counts. The ids are only as good as the signature:
without signing anyone on a command link can claim a listed sender's ids, and with it anyone holding the
rig's key can. docs/daemon.md ("Who may arm") has the rules, including why a stop is obeyed from anyone.
"""

from __future__ import annotations

from armbridge.config import CommandsConfig


def trusted(signing_on: bool, signed: bool) -> bool:
    """A frame may drive a decision: signing is off, or its signature verified. With signing on, an unsigned
    frame the link let through (`[signing] allow_unsigned`, e.g. HEARTBEAT) counts for liveness only."""
    return signed or not signing_on


def command_source(commands: CommandsConfig, link: str, sender: tuple[int, int]) -> tuple[str | None, str]:
    """The arm source ("cli" or "command") a command from `sender` on `link` speaks for, and "", or None and
    the reason it speaks for none."""
    if link not in commands.links:
        return None, f"commands are not accepted on the {link} link ([commands] links)"
    if sender in commands.cli_senders:
        return "cli", ""
    if sender in commands.command_senders:
        return "command", ""
    return None, (f"sender {sender[0]}/{sender[1]} is not an operator ([commands] cli_senders, "
                  "command_senders)")
