"""MAVLink 2 signing: key files, the keygen command, the signing policy, and the timestamp lock-out fix."""

from __future__ import annotations

import os
import stat
import struct
import subprocess
import sys
from pathlib import Path

import pytest

from armbridge.drivers import armlink
from armbridge.drivers.link import LinkInitializationError, open_link
from armbridge.drivers.signing import (KIND_SIGNATURE, KIND_UNSIGNED, ArmlinkMAVLink, SigningConfig, SigningError,
                             load_key, signing_timestamp_now)
from tests.link_helpers import Packer, drain_until_bytes, make_transport

KEY = bytes(range(100, 132))
ARMBRIDGE = [str(Path(sys.executable).with_name("armbridge"))]  # the installed console script


def setpoint(seq: int = 1):
    return armlink.MAVLink_arm_setpoint_message(1000 + seq, 900, [0.1, 0.2, 0.3, 0.4, 0.5, 0.0], seq, seq, 1, 1)


def forged_future_frame(genuine: bytes, future_ts: int) -> bytes:
    """An attacker's copy of a genuine signed frame: timestamp moved far ahead, signature wrong (the
    attacker has no key), so the frame is well-formed and passes CRC."""
    f = bytearray(genuine)
    f[-12:-6] = struct.pack("<Q", future_ts)[:6]
    f[-6:] = b"\x00" * 6
    return bytes(f)


def receiver(codec_cls):
    mav = codec_cls(None, 1, 1)
    mav.robust_parsing = True
    mav.signing.secret_key = KEY
    mav.signing.timestamp = signing_timestamp_now()
    mav.signing.allow_unsigned_callback = lambda m, msg_id: False
    return mav


def accepted(mav, frame: bytes) -> bool:
    out = mav.parse_buffer(frame) or []
    return len(out) == 1 and not isinstance(out[0], armlink.MAVLink_bad_data)


def test_generated_codec_is_locked_out_by_a_forged_future_timestamp():
    """The flaw being fixed, shown on the unmodified generated codec: after one forged frame with a future
    timestamp and a bad signature, the genuine sender's next frame is rejected."""
    sender = Packer(1, 191, KEY)
    rx = receiver(armlink.MAVLink)
    assert accepted(rx, sender.pack(setpoint(1)))
    forged = forged_future_frame(sender.pack(setpoint(2)), signing_timestamp_now() + 10 ** 9)
    assert not accepted(rx, forged)
    assert not accepted(rx, sender.pack(setpoint(3)))   # locked out


def test_verified_codec_rejects_the_forgery_and_keeps_accepting_the_sender():
    """ArmlinkMAVLink verifies the signature before it advances the stream timestamp: the forged frame
    is rejected as a signature failure and the genuine sender's next frames are still accepted."""
    sender = Packer(1, 191, KEY)
    rx = receiver(ArmlinkMAVLink)
    assert accepted(rx, sender.pack(setpoint(1)))
    forged = forged_future_frame(sender.pack(setpoint(2)), signing_timestamp_now() + 10 ** 9)
    out = rx.parse_buffer(forged)
    assert len(out) == 1 and out[0]._kind == KIND_SIGNATURE
    for seq in (3, 4, 5):
        assert accepted(rx, sender.pack(setpoint(seq)))


def test_forgery_through_a_link_is_counted_and_the_sender_still_accepted():
    """Over a real PTY with signing on: forged future-timestamp frame -> signature_rejects 1; the real
    sender's following frames are all delivered."""
    link, peer = make_transport("pty", signing=SigningConfig(KEY))
    try:
        sender = Packer(1, 1, KEY)
        first = sender.pack(setpoint(1))
        forged = forged_future_frame(sender.pack(setpoint(2)), signing_timestamp_now() + 10 ** 9)
        later = [sender.pack(setpoint(s)) for s in (3, 4, 5)]
        stream = [first, forged, *later]
        peer.write(b"".join(stream))
        got = drain_until_bytes(link, sum(map(len, stream)))
        assert [r.raw for r in got] == [first, *later]
        assert (link.stats.signature_rejects, link.stats.frames_in) == (1, 4)
    finally:
        link.close()
        peer.close()


def test_how_the_codec_reports_a_bad_signature():
    """pymavlink raises MAVError('Invalid signature') in strict mode and returns BAD_DATA with that
    reason in robust mode; ArmlinkMAVLink (always robust) tags it as a signature or unsigned rejection."""
    frame = Packer(1, 1, bytes(32)).pack(setpoint())
    strict = receiver(armlink.MAVLink)
    strict.robust_parsing = False
    with pytest.raises(armlink.MAVError, match="Invalid signature"):
        strict.parse_buffer(frame)
    robust = receiver(armlink.MAVLink)
    bad = robust.parse_buffer(frame)[0]
    assert isinstance(bad, armlink.MAVLink_bad_data) and bad.reason == "Invalid signature"
    mine = ArmlinkMAVLink(None)
    mine.configure_signing(SigningConfig(KEY))
    assert mine.parse_buffer(frame)[0]._kind == KIND_SIGNATURE
    assert mine.parse_buffer(Packer(1, 1).pack(setpoint()))[0]._kind == KIND_UNSIGNED


def test_replayed_wrongly_signed_and_unsigned_frames_are_rejected():
    """Replay (same timestamp again), a frame signed with another key, an unsigned set-point and a
    HEARTBEAT whose signature is wrong are all rejected; an unsigned HEARTBEAT is allowed."""
    mav = ArmlinkMAVLink(None)
    mav.configure_signing(SigningConfig(KEY))
    good = Packer(1, 1, KEY).pack(setpoint(1))
    hb = armlink.MAVLink_heartbeat_message(0, 8, 0, 0, 3, 3)
    assert accepted(mav, good)
    assert mav.parse_buffer(good)[0]._kind == KIND_SIGNATURE                      # replay
    assert mav.parse_buffer(Packer(1, 2, bytes(32)).pack(setpoint()))[0]._kind == KIND_SIGNATURE
    assert mav.parse_buffer(Packer(1, 3).pack(setpoint()))[0]._kind == KIND_UNSIGNED
    assert mav.parse_buffer(Packer(1, 4, bytes(32)).pack(hb))[0]._kind == KIND_SIGNATURE  # forged HB
    assert accepted(mav, Packer(1, 5).pack(hb))


def test_a_frame_signed_before_the_link_opened_is_refused_for_a_stream_not_heard_yet():
    """A signed arm copied from an earlier session's recording, replayed to a restarted daemon: its replay
    memory starts empty, and the frame is less than a minute old. Refused: a stream the link has not
    heard yet must be signed after the link was opened (3 s of slack, for a device's frames that waited
    in the port's buffer: such a frame is accepted). A frame signed after that is accepted. (Base:
    accepted, and the restarted daemon armed.)"""
    from armbridge.drivers.signing import NOT_BEFORE_SLACK

    first = Packer(255, 190, KEY)                        # the first session, 10 s before the restart
    first.mav.signing.timestamp = signing_timestamp_now() - 1_000_000
    old = first.pack(setpoint(1))
    buffered = Packer(255, 191, KEY)                     # a device's frame that waited in the port's buffer
    buffered.mav.signing.timestamp = signing_timestamp_now() - NOT_BEFORE_SLACK // 3
    waited = buffered.pack(setpoint(1))
    mav = ArmlinkMAVLink(None)
    mav.configure_signing(SigningConfig(KEY))            # the restarted daemon's link
    assert mav.parse_buffer(old)[0]._kind == KIND_SIGNATURE
    assert accepted(mav, waited)
    assert accepted(mav, Packer(255, 190, KEY).pack(setpoint(2)))


def test_a_frame_stamped_more_than_a_minute_ahead_is_refused_and_locks_no_one_out():
    """A genuine key holder's frame stamped an hour ahead (a clock in local time before NTP stepped it
    back) is refused; an operator tool with a correct clock is then accepted as a new stream. (Base: the
    frame was accepted, moved the link's reference an hour ahead, and every later new stream, the
    operator's disarm among them, was "more than a minute in the past".)"""
    from armbridge.drivers.signing import FUTURE_LIMIT

    mav = ArmlinkMAVLink(None)
    mav.configure_signing(SigningConfig(KEY))
    ahead = Packer(255, 190, KEY)
    ahead.mav.signing.timestamp = signing_timestamp_now() + 3600 * 100_000
    assert mav.parse_buffer(ahead.pack(setpoint(1)))[0]._kind == KIND_SIGNATURE
    assert accepted(mav, Packer(255, 191, KEY).pack(setpoint(2)))
    near = Packer(255, 192, KEY)
    near.mav.signing.timestamp = signing_timestamp_now() + FUTURE_LIMIT // 2   # within a minute: clock skew
    assert accepted(mav, near.pack(setpoint(3)))


def test_set_points_can_never_be_allowed_unsigned():
    """Putting ARM_SETPOINT into allow_unsigned is refused; unknown names are refused too."""
    with pytest.raises(SigningError, match="ARM_SETPOINT"):
        SigningConfig(KEY, allow_unsigned={"HEARTBEAT", "arm_setpoint"})
    with pytest.raises(SigningError, match="NOT_A_MESSAGE"):
        SigningConfig(KEY, allow_unsigned={"NOT_A_MESSAGE"})
    cfg = SigningConfig(KEY, allow_unsigned={"heartbeat", "ARM_TRANSDUCER"})
    assert cfg.allow_unsigned == {"HEARTBEAT", "ARM_TRANSDUCER"}
    mav = ArmlinkMAVLink(None)
    mav.configure_signing(cfg)
    tr = armlink.MAVLink_arm_transducer_message(1, [1, 2, 3, 4], 1, 0, 0)
    assert accepted(mav, Packer(1, 158).pack(tr))


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o660])
def test_key_file_readable_by_others_is_refused(tmp_path, mode):
    """A key file with any group/other permission bit is refused, naming the file and its mode."""
    p = tmp_path / "arm.key"
    p.write_bytes(KEY)
    os.chmod(p, mode)
    with pytest.raises(SigningError, match=rf"{p} has mode {mode:04o}"):
        load_key(p)
    with pytest.raises(LinkInitializationError, match=rf"{p} has mode {mode:04o}"):
        open_link("loop://k", signing=p)


def test_key_file_formats_and_errors(tmp_path):
    """Raw 32 bytes and 64 hex digits load; a missing file or a wrong length fails clearly."""
    raw, hexf, short = tmp_path / "raw", tmp_path / "hex", tmp_path / "short"
    raw.write_bytes(KEY)
    hexf.write_text(KEY.hex() + "\n")
    short.write_bytes(b"abc")
    for p in (raw, hexf, short):
        os.chmod(p, 0o600)
    assert load_key(raw) == KEY and load_key(hexf) == KEY
    with pytest.raises(SigningError, match="expected 32 raw bytes"):
        load_key(short)
    with pytest.raises(SigningError, match="cannot stat"):
        load_key(tmp_path / "missing")


def test_keygen_command_writes_a_private_random_key(tmp_path):
    """`armbridge keygen PATH` writes 32 random bytes with mode 0600, refuses to overwrite without
    --force, and the key it writes is accepted by a link."""
    p = tmp_path / "rig.key"
    r = subprocess.run([*ARMBRIDGE, "keygen", str(p)], capture_output=True, text=True, timeout=60,
                       cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr
    assert stat.S_IMODE(p.stat().st_mode) == 0o600
    key = p.read_bytes()
    assert len(key) == 32 and key != bytes(32)
    r2 = subprocess.run([*ARMBRIDGE, "keygen", str(p)], capture_output=True, text=True, timeout=60,
                        cwd=Path(__file__).resolve().parents[1])
    assert r2.returncode == 2 and "exists" in r2.stderr  # a usage error: README "Exit status"
    assert p.read_bytes() == key
    link = open_link("loop://keygen", signing=p)
    assert link.signing.key == key
