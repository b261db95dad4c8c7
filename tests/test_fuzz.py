"""Property-based fuzzing of every armbridge parser that takes outside bytes (issue 7, item 1).

What is fuzzed, and the property each test asserts, is in docs/fuzzing.md. The budget is small and
fixed for the default run (derandomized, so every run tries the same inputs); the long campaign scales
it with ARMBRIDGE_FUZZ_EXAMPLES (the number of examples of the biggest test; others scale with it):

    ARMBRIDGE_FUZZ_EXAMPLES=20000 .venv/bin/python -m pytest tests/test_fuzz.py -q
    ARMBRIDGE_FUZZ_SEED=7 ...          # a different (still reproducible) sequence of inputs

Crashes found by fuzzing are pinned as `xfail(strict=True)` regression tests at the end of this file;
the owner of the part fixes it and removes the mark.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import signal
import struct
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, note, seed, settings
from hypothesis import strategies as st

from armbridge.drivers import armlink as al
from armbridge.drivers.link import open_link
from armbridge.drivers.signing import SigningConfig

# --- budget -----------------------------------------------------------------------------------------

_BASE = 200  # examples of the biggest test in the default run
_N = int(os.environ.get("ARMBRIDGE_FUZZ_EXAMPLES", _BASE))
#: Inputs of a crash already pinned by an xfail regression below are left out of the generators unless
#: ARMBRIDGE_FUZZ_KNOWN_BUGS=1, so a known bug does not stop the campaign from finding the next one.
#: Remove an entry (and its filter) when the owner fixes the bug and removes the xfail mark.
_KNOWN_BUGS = os.environ.get("ARMBRIDGE_FUZZ_KNOWN_BUGS") == "1"
_SEED = os.environ.get("ARMBRIDGE_FUZZ_SEED")


def budget(share: float):
    """settings for a test that gets `share` of the campaign's examples (at least 5)."""
    n = max(5, int(_N * share))
    s = settings(max_examples=n, deadline=None, derandomize=_SEED is None, database=None,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                        HealthCheck.function_scoped_fixture, HealthCheck.filter_too_much])

    def deco(fn):
        fn = s(fn)
        return seed(int(_SEED))(fn) if _SEED is not None else fn
    return deco


class Hang(Exception):
    """A parser took longer than the watchdog allows on one input."""


@contextlib.contextmanager
def watchdog(seconds: float):
    """Fail (rather than hang the run) if the body takes longer than `seconds` of wall time. Generous:
    it only catches a parser that loops, not a slow machine."""
    def fire(signum, frame):
        raise Hang(f"no result after {seconds} s")
    old = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


# --- message generation (any dialect message, any field values) ------------------------------------

_INT_RANGES = {
    "int8_t": (-2**7, 2**7 - 1), "uint8_t": (0, 2**8 - 1), "int16_t": (-2**15, 2**15 - 1),
    "uint16_t": (0, 2**16 - 1), "int32_t": (-2**31, 2**31 - 1), "uint32_t": (0, 2**32 - 1),
    "int64_t": (-2**63, 2**63 - 1), "uint64_t": (0, 2**64 - 1), "uint8_t_mavlink_version": (0, 255),
}
_MSG_TYPES = sorted(al.mavlink_map.values(), key=lambda c: c.id)
#: The messages the rig actually exchanges; drawn most of the time (the dialect has ~200 others).
_RIG_TYPES = [getattr(al, f"MAVLink_{n.lower()}_message") for n in (
    "ARM_SETPOINT", "ARM_JOINT_STATE", "ARM_TRANSDUCER", "ARM_CONTROLLER_STATUS", "HEARTBEAT", "COMMAND_LONG",
    "COMMAND_ACK", "PARAM_SET", "PARAM_VALUE", "PARAM_REQUEST_READ", "PARAM_REQUEST_LIST")]
_FLOAT32_SPECIAL = [math.nan, math.inf, -math.inf, 0.0, -0.0, 3.4e38, -3.4e38, 1e-45]


def _scalar(ftype: str):
    if ftype == "float":
        return st.one_of(st.sampled_from(_FLOAT32_SPECIAL), st.floats(width=32, allow_nan=True))
    if ftype == "double":
        return st.one_of(st.sampled_from(_FLOAT32_SPECIAL), st.floats(allow_nan=True))
    lo, hi = _INT_RANGES[ftype]
    return st.one_of(st.sampled_from([lo, hi, 0]), st.integers(lo, hi))


@st.composite
def any_message(draw, types=None):
    """A message of any dialect type (or one of `types`) with arbitrary field values, NaN/inf included."""
    if types is None:  # an explicit draw per rig type: sampled_from alone favours the list's head
        rig = draw(st.integers(0, len(_RIG_TYPES) + 4))
        cls = _RIG_TYPES[rig] if rig < len(_RIG_TYPES) else draw(st.sampled_from(_MSG_TYPES))
    else:
        cls = draw(st.sampled_from(types))
    alens = dict(zip(cls.ordered_fieldnames, cls.array_lengths))  # array_lengths is in wire order
    args = {}
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes):
        alen = alens[name]
        if ftype == "char":
            args[name] = draw(st.binary(max_size=max(alen, 1)))
        elif alen:
            args[name] = draw(st.lists(_scalar(ftype), min_size=alen, max_size=alen))
        else:
            args[name] = draw(_scalar(ftype))
    return cls(**args)


def same_value(a, b) -> bool:
    """Field equality where NaN equals NaN (bit-level for floats: -0.0 != 0.0)."""
    if isinstance(a, float) and isinstance(b, float):
        return struct.pack("<d", a) == struct.pack("<d", b) or (math.isnan(a) and math.isnan(b))
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(same_value(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


def reference_decode(raw: bytes):
    """The generated pymavlink codec, unmodified: the reference every decoded field is compared with."""
    ref = al.MAVLink(None, 0, 0)
    ref.robust_parsing = True
    msgs = [m for m in ref.parse_buffer(bytes(raw)) or [] if m.get_type() != "BAD_DATA"]
    assert len(msgs) == 1, f"reference codec does not decode {bytes(raw).hex()}"
    return msgs[0]


def assert_same_message(got, raw: bytes) -> None:
    want = reference_decode(raw)
    assert got.get_type() == want.get_type()
    hg, hw = got.get_header(), want.get_header()
    assert (hg.srcSystem, hg.srcComponent, hg.seq, hg.msgId) == (hw.srcSystem, hw.srcComponent, hw.seq, hw.msgId)
    for name in want.fieldnames:
        g, w = getattr(got, name), getattr(want, name)
        assert same_value(g, w), f"{want.get_type()}.{name}: link decoded {g!r}, reference {w!r}"


# --- the link over a real loop:// socket pair --------------------------------------------------------

_pair_ids = itertools.count()
FLUSH = bytes(300)  # > the longest frame (280 B): completes any bogus frame a stray start byte began


@contextlib.contextmanager
def loop_pair(**rx_kwargs):
    """(sender, receiver) links joined by a fresh loop:// socket pair; heartbeats off."""
    name = f"loop://fuzz-{os.getpid()}-{next(_pair_ids)}"
    tx = open_link(name, heartbeat=False, source_system=200, source_component=1).open()
    rx = open_link(name, heartbeat=False, **rx_kwargs).open()
    try:
        yield tx, rx
    finally:
        rx.close()
        tx.close()


def deliver(tx, rx, chunks: list[bytes], timeout: float = 20.0) -> list:
    """Write each chunk and recv() until the receiver has read it (so frames straddle reads as chunked);
    returns every Received."""
    out = []
    total = rx.stats.bytes_in
    for chunk in chunks:
        if not chunk:
            continue
        tx.send_raw(chunk)
        total += len(chunk)
        deadline = time.monotonic() + timeout
        while rx.stats.bytes_in < total:
            assert time.monotonic() < deadline, "bytes written into the loop never arrived"
            r = rx.recv(timeout=0.002)  # returns early with a frame; None once bytes were eaten
            if r is not None:
                out.append(r)
    while (r := rx.recv(timeout=0)) is not None:
        out.append(r)
    return out


def split(data: bytes, cuts: list[int]) -> list[bytes]:
    cuts = sorted({c % (len(data) + 1) for c in cuts} | {0, len(data)})
    return [data[a:b] for a, b in zip(cuts, cuts[1:])]


@budget(0.5)
@given(data=st.binary(max_size=3000), cuts=st.lists(st.integers(0, 3000), max_size=6))
def test_link_recv_survives_arbitrary_bytes(data, cuts):
    """Arbitrary bytes in arbitrary read sizes: recv() never raises, and every byte is accounted for:
    bytes_in = accepted frame bytes + bytes_discarded + bytes still buffered in the parser."""
    with loop_pair() as (tx, rx):
        got = deliver(tx, rx, split(data, cuts))
        s = rx.stats
        assert s.bytes_in == len(data)
        assert s.frames_in == len(got)
        assert sum(len(r.raw) for r in got) + s.bytes_discarded + rx.mav.buf_len() == s.bytes_in
        for r in got:  # anything accepted from noise must be a real frame (a CRC-16 collision)
            assert_same_message(r.msg, r.raw)


_DAMAGE = st.sampled_from(["flip", "truncate", "byte", "splice"])


@st.composite
def damaged_stream(draw):
    """Valid frames (any message type) interleaved with garbage, some frames damaged.
    Returns (stream bytes, [(packed bytes, intact?)], damage_count)."""
    mav = al.MAVLink(None, draw(st.integers(0, 255)), draw(st.integers(0, 255)))
    mav.seq = draw(st.integers(0, 255))
    items, parts, damaged = [], [], 0
    for _ in range(draw(st.integers(1, 8))):
        if draw(st.booleans()):
            parts.append(draw(st.binary(max_size=300)))
        raw = bytearray(draw(any_message()).pack(mav))
        mav.seq = (mav.seq + 1) % 256
        how = draw(st.one_of(st.none(), _DAMAGE))
        bad = raw
        if how == "flip":
            bit = draw(st.integers(0, len(raw) * 8 - 1))
            bad = bytearray(raw)
            bad[bit // 8] ^= 1 << (bit % 8)
        elif how == "byte":
            i = draw(st.integers(0, len(raw) - 1))
            v = draw(st.integers(0, 255).filter(lambda v, i=i: v != raw[i]))
            bad = bytearray(raw)
            bad[i] = v
        elif how == "truncate":
            bad = raw[: draw(st.integers(1, len(raw) - 1))]
        elif how == "splice":
            i = draw(st.integers(1, len(raw) - 1))
            bad = raw[:i] + draw(st.binary(min_size=1, max_size=40)) + raw[i:]
        intact = bytes(bad) == bytes(raw)
        damaged += not intact
        items.append((bytes(raw), intact))
        parts.append(bytes(bad))
    return b"".join(parts), items, damaged


@pytest.mark.slow  # run by .ci/run's second step (pytest -m slow): the default run's 10-minute budget
@budget(1.0)
@given(case=damaged_stream(), cuts=st.lists(st.integers(0, 4000), max_size=5))
def test_link_decodes_every_intact_frame_among_garbage(case, cuts):
    """Valid frames among garbage, bit flips, truncations and splices, read in arbitrary pieces: recv()
    never raises; every intact frame is delivered, in order, with exactly the fields the reference codec
    decodes from the same bytes; frames_in counts what was delivered; every byte is accounted for; and
    a frame that was damaged shows in crc_errors / bytes_discarded."""
    stream, items, damaged = case
    with loop_pair() as (tx, rx):
        got = deliver(tx, rx, split(stream + FLUSH, cuts))
        s = rx.stats
        assert s.frames_in == len(got)
        assert s.bytes_in == len(stream) + len(FLUSH)
        assert rx.mav.buf_len() == 0
        assert sum(len(r.raw) for r in got) + s.bytes_discarded == s.bytes_in
        intact = [raw for raw, ok in items if ok]
        raws = [bytes(r.raw) for r in got]
        it = iter(raws)  # intact frames are an ordered subsequence of what was delivered
        missing = [raw for raw in intact if not any(raw == x for x in it)]
        assert not missing, f"intact frame(s) not delivered: {[m.hex() for m in missing]}"
        # Extra frames are only possible as CRC-16 collisions of damaged bytes, never parser inventions.
        assert len(got) - len(intact) <= damaged + 1
        for r in got:
            assert_same_message(r.msg, r.raw)
        if damaged:
            assert s.crc_errors + s.bytes_discarded - len(FLUSH) > 0


@st.composite
def crc_fixed_mutation(draw):
    """One frame whose header / payload was mutated and whose CRC was then recomputed (with the crc_extra
    of the message id it now claims), so the mutation reaches past the CRC check into the decoder."""
    mav = al.MAVLink(None, draw(st.integers(0, 255)), draw(st.integers(0, 255)))
    raw = bytearray(draw(any_message()).pack(mav))
    body = raw[10:-2]
    for _ in range(draw(st.integers(1, 3))):
        how = draw(st.sampled_from(["payload_byte", "insert", "delete", "msgid", "incompat", "compat", "len"]))
        if how == "payload_byte" and body:
            body[draw(st.integers(0, len(body) - 1))] = draw(st.integers(0, 255))
        elif how == "insert":
            i = draw(st.integers(0, len(body)))
            body[i:i] = draw(st.binary(min_size=1, max_size=40))
        elif how == "delete" and body:
            i = draw(st.integers(0, len(body) - 1))
            del body[i:i + draw(st.integers(1, 8))]
        elif how == "msgid":
            mid = draw(st.one_of(st.sampled_from(sorted(al.mavlink_map)), st.integers(0, 2**24 - 1)))
            raw[7:10] = mid.to_bytes(3, "little")
        elif how == "incompat":
            raw[2] = draw(st.one_of(st.just(0), st.integers(2, 255)))
        elif how == "compat":
            raw[3] = draw(st.integers(0, 255))
        elif how == "len":
            raw[1] = draw(st.integers(0, 255))
    body = body[:255]
    head = bytearray(raw[:10])
    if draw(st.integers(0, 3)):
        head[1] = len(body)  # usually keep the length byte honest, so the frame is well-formed
    mid = int.from_bytes(head[7:10], "little")
    cls = al.mavlink_map.get(mid)
    crc = al.x25crc(bytes(head[1:]) + bytes(body))
    crc.accumulate(bytes([cls.crc_extra if cls else draw(st.integers(0, 255))]))
    return bytes(head + body) + struct.pack("<H", crc.crc)


@budget(0.6)
@given(frame=crc_fixed_mutation(), prefix=st.binary(max_size=8))
def test_link_agrees_with_reference_codec_past_the_crc(frame, prefix):
    """A frame with a valid CRC but mutated contents (payload longer or shorter than the message's,
    unknown or changed message id, odd flags): recv() never raises, and the link delivers exactly what
    the reference pymavlink codec decodes from the same bytes (same fields), except that the link also
    refuses frames with unknown incompat flags (MAVLink 2 requires it)."""
    ref = al.MAVLink(None, 0, 0)
    ref.robust_parsing = True
    # The reference does not re-synchronise after a stray start byte, so it reads the frame alone.
    want = [m for m in ref.parse_buffer(frame + FLUSH) or [] if m.get_type() != "BAD_DATA" and not isinstance(m, al.MAVLink_unknown)]
    if frame[2] & ~al.MAVLINK_IFLAG_SIGNED:
        want = [m for m in want if not (m.get_header().incompat_flags & ~al.MAVLINK_IFLAG_SIGNED)]
    with loop_pair() as (tx, rx):
        got = deliver(tx, rx, [prefix, frame, FLUSH])
        s = rx.stats
        assert s.frames_in == len(got)
        assert sum(len(r.raw) for r in got) + s.bytes_discarded == s.bytes_in
    assert [m.get_type() for m in want] == [r.msg.get_type() for r in got]
    for m, r in zip(want, got):
        for name in m.fieldnames:
            assert same_value(getattr(r.msg, name), getattr(m, name)), (m.get_type(), name)


# --- signing ----------------------------------------------------------------------------------------

_ALLOWABLE = sorted(n for n in ("HEARTBEAT", "ARM_TRANSDUCER", "ARM_JOINT_STATE", "COMMAND_LONG",
                                 "PARAM_VALUE", "ARM_CONTROLLER_STATUS") if hasattr(al, f"MAVLINK_MSG_ID_{n}"))


def _setpoint(draw, velocity=None, target=(1, 1)):
    return al.MAVLink_arm_setpoint_message(
        time_usec=draw(st.integers(0, 2**64 - 1)), state_time_usec=draw(st.integers(0, 2**64 - 1)),
        velocity=velocity if velocity is not None else draw(st.lists(_scalar("float"), min_size=6, max_size=6)),
        seq=draw(st.integers(0, 2**32 - 1)), state_seq=draw(st.integers(0, 2**32 - 1)),
        target_system=target[0], target_component=target[1])


@st.composite
def signing_case(draw):
    key = draw(st.binary(min_size=32, max_size=32))
    allow = frozenset(draw(st.lists(st.sampled_from(_ALLOWABLE), unique=True, max_size=4)))
    frames = []  # (bytes, how)
    ts = draw(st.integers(0, 2**48 - 1))
    for _ in range(draw(st.integers(1, 10))):
        how = draw(st.sampled_from(["unsigned", "wrong_key", "right_key", "forged_flag", "replay", "other"]))
        mav = al.MAVLink(None, 1, draw(st.sampled_from([1, 158, 191])))
        mav.seq = draw(st.integers(0, 255))
        msg = _setpoint(draw) if how != "other" else draw(any_message())
        if how in ("wrong_key", "right_key", "replay"):
            mav.signing.secret_key = key if how != "wrong_key" else draw(
                st.binary(min_size=32, max_size=32).filter(lambda k: k != key))
            mav.signing.sign_outgoing = True
            mav.signing.link_id = draw(st.integers(0, 255))
            ts = draw(st.one_of(st.just(ts + 1), st.integers(0, 2**48 - 2)))
            mav.signing.timestamp = ts
        raw = bytearray(msg.pack(mav))
        if how == "forged_flag":  # claims a signature (flag set, CRC made to match), signature random
            raw[2] |= al.MAVLINK_IFLAG_SIGNED
            crc = al.x25crc(bytes(raw[1:-2]))
            crc.accumulate(bytes([type(msg).crc_extra]))
            raw[-2:] = struct.pack("<H", crc.crc)
            raw += draw(st.binary(min_size=13, max_size=13))
        frames.append((bytes(raw), how))
        if how == "replay":
            frames.append((bytes(raw), "replayed"))
    return key, allow, frames


def _signature_ok(raw: bytes, key: bytes) -> bool:
    import hashlib
    return (len(raw) > 13 and raw[2] & al.MAVLINK_IFLAG_SIGNED
            and hashlib.sha256(key + raw[:-6]).digest()[:6] == raw[-6:])


@budget(0.5)
@given(case=signing_case(), garbage=st.binary(max_size=64))
def test_signing_never_accepts_an_unsigned_or_forged_setpoint(case, garbage):
    """With signing on (random key, random allow_unsigned set), ARM_SETPOINT arriving unsigned, signed
    with another key, with a forged signature flag or replayed is never delivered; every delivered frame
    of a type outside allow_unsigned carries a valid signature; accepted timestamps of a stream strictly
    increase; rejections are counted."""
    key, allow, frames = case
    cfg = SigningConfig(key=key, allow_unsigned=allow, sign_outgoing=False)
    with loop_pair(signing=cfg) as (tx, rx):
        got = deliver(tx, rx, [garbage] + [raw for raw, _ in frames] + [FLUSH])
        s = rx.stats
        assert s.frames_in == len(got)
        allowed_ids = cfg.allow_unsigned_ids
        last_ts: dict = {}
        for r in got:
            raw = bytes(r.raw)
            mid = r.msg.get_msgId()
            if mid == al.MAVLINK_MSG_ID_ARM_SETPOINT or mid not in allowed_ids:
                assert _signature_ok(raw, key), f"{r.msg.get_type()} accepted without a valid signature"
            if _signature_ok(raw, key):
                k = (raw[-13], raw[5], raw[6])
                t = int.from_bytes(raw[-12:-6], "little")
                assert t > last_ts.get(k, -1), "a replayed / older timestamp was accepted"
                last_ts[k] = t
        n_unsigned_sp = sum(1 for raw, how in frames if how == "unsigned")
        assert s.unsigned_rejected >= n_unsigned_sp
        n_bad_sig = sum(1 for raw, how in frames if how in ("wrong_key", "replayed", "forged_flag"))
        assert s.signature_rejects + s.crc_errors >= n_bad_sig


# --- config loader ----------------------------------------------------------------------------------

def _toml_key(k: str) -> str:
    return k if k and all(c.isalnum() or c in "-_" for c in k) and k.isascii() else _toml_str(k)


def _toml_str(s: str) -> str:
    out = ['"']
    for c in s:
        if c in '"\\':
            out.append("\\" + c)
        elif ord(c) < 0x20 or ord(c) == 0x7F or 0xD800 <= ord(c) <= 0xDFFF:
            out.append(f"\\u{ord(c):04x}" if ord(c) < 0x10000 else f"\\U{ord(c):08x}")
        else:
            out.append(c)
    out.append('"')
    return "".join(out)


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


def toml_dump(doc: dict) -> str:
    """A small TOML writer: top-level scalars, then one [table] per dict value (inline tables below)."""
    lines = [f"{_toml_key(k)} = {toml_value(v)}" for k, v in doc.items() if not isinstance(v, dict)]
    for k, v in doc.items():
        if isinstance(v, dict):
            lines.append(f"\n[{_toml_key(k)}]")
            lines += [f"{_toml_key(kk)} = {toml_value(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"


def _known_keys() -> dict[str, list[str]]:
    import dataclasses

    from armbridge import config as C
    out = {name: [f.name for f in dataclasses.fields(cls)] for name, cls in (
        ("links", C.LinksConfig), ("daemon", C.DaemonConfig), ("recording", C.RecordingConfig),
        ("signing", C.SigningConfig))}
    out["encoders.S1"] = [f.name for f in dataclasses.fields(C.EncoderConfig)]
    try:
        from armbridge.synergy import SynergyConfig
        syn = SynergyConfig.default()
        for f in dataclasses.fields(syn):
            sub = getattr(syn, f.name)
            if dataclasses.is_dataclass(sub):
                out[f"synergy.{f.name}"] = [g.name for g in dataclasses.fields(sub)]
    except Exception:  # noqa: BLE001 - the synergy level may not be importable yet
        pass
    return out


KNOWN = _known_keys()
_ALL_KEYS = sorted({k for ks in KNOWN.values() for k in ks})

toml_scalars = st.one_of(
    st.booleans(), st.integers(-2**63, 2**63 - 1), st.integers(), st.floats(allow_nan=True),
    st.sampled_from([0, 1, -1, 0.0, 1e308, -1e-308, math.nan, math.inf, 10**30]
                    + [-(10**400)]),
    st.text(max_size=20), st.sampled_from(["", "button", "HEARTBEAT", "udp://127.0.0.1:1", "zstd"]))
toml_values = st.recursive(toml_scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(min_size=1, max_size=8), inner, max_size=3)),
    max_leaves=8)


# Values a key may get: mostly of a plausible type (so validation goes deep), sometimes anything.
plausible = st.one_of(
    st.floats(allow_nan=True), st.integers(-2**63, 2**63 - 1),
    st.sampled_from([0, 1, -1, 2, 0.5, 1e-9, 1e308, math.nan, -math.inf, 2**64, 10**30]
                    + [10**400, -(10**400)]),  # found by fuzzing: OverflowError (fixed)
    st.booleans(), st.sampled_from(["", "button", "command", "cli", "HEARTBEAT", "ARM_SETPOINT", "zstd",
                                    "udp://127.0.0.1:1", "TANGENTIAL", "x"]),
    st.lists(st.one_of(st.floats(allow_nan=True), st.integers(), st.sampled_from(["button", "cli", 10**40]),
                       st.text(max_size=4)), max_size=6))


@st.composite
def config_doc(draw):
    """A TOML document that mostly uses the real section and key names, with random values."""
    doc: dict = {}
    sections = st.one_of(st.sampled_from(sorted(KNOWN)), st.text(min_size=1, max_size=8))
    for _ in range(draw(st.integers(0, 5))):
        section = draw(st.sampled_from(sorted(KNOWN)) if draw(st.integers(0, 9)) else sections)
        keys = KNOWN.get(section, _ALL_KEYS)
        table = {}
        for _ in range(draw(st.integers(0, 4))):
            k = draw(st.sampled_from(keys) if draw(st.integers(0, 9)) else st.text(min_size=1, max_size=8))
            table[k] = draw(plausible if draw(st.integers(0, 4)) else toml_values)
        # dotted sections are nested tables in TOML
        head, _, tail = section.partition(".")
        if tail and head in ("encoders", "synergy"):
            doc.setdefault(head, {})
            if isinstance(doc[head], dict):
                doc[head][tail] = table
        else:
            doc[section] = table
    if not draw(st.integers(0, 9)):
        doc[draw(st.text(min_size=1, max_size=6))] = draw(toml_values)
    return doc


def _dump_nested(doc: dict) -> str:
    # [encoders] / [synergy] hold sub-tables: write them as inline tables, valid TOML either way.
    return toml_dump(doc)


def _load_expecting_clean_outcome(path: Path):
    from armbridge.config import Config, ConfigError, load_config
    with watchdog(20):
        try:
            cfg = load_config(path)
        except ConfigError as err:
            assert str(path) in str(err), f"ConfigError does not name the file: {err}"
            return err
    assert isinstance(cfg, Config)
    return cfg


@budget(0.6)
@given(doc=config_doc())
def test_config_loader_loads_or_raises_config_error(doc, tmp_path_factory):
    """Random TOML documents over the real section/key names: load_config either returns a Config or
    raises ConfigError naming the file; no other exception, and every loaded float is finite."""
    path = tmp_path_factory.mktemp("cfg") / "fuzz.toml"
    text = _dump_nested(doc)
    path.write_text(text, encoding="utf-8")
    note(text)
    out = _load_expecting_clean_outcome(path)
    if not isinstance(out, Exception):
        import dataclasses

        def walk(obj):
            if dataclasses.is_dataclass(obj):
                for f in dataclasses.fields(obj):
                    walk(getattr(obj, f.name))
            elif isinstance(obj, dict):
                for v in obj.values():
                    walk(v)
            elif isinstance(obj, (list, tuple)):
                for v in obj:
                    walk(v)
            elif isinstance(obj, float):
                assert math.isfinite(obj), "a non-finite value passed the loader"
        walk(out)
        # found by fuzzing (fixed): the loader let through elements the daemon then died on
        SigningConfig(key=bytes(32), allow_unsigned=set(out.signing.allow_unsigned))


@budget(0.3)
@given(data=st.one_of(st.binary(max_size=400), st.text(max_size=300).map(lambda s: s.encode("utf-8", "surrogatepass"))))
def test_config_loader_on_arbitrary_bytes(data, tmp_path_factory):
    """Arbitrary bytes or text as a config file: a Config or a ConfigError naming the file."""
    path = tmp_path_factory.mktemp("cfg") / "bytes.toml"
    path.write_bytes(data)
    _load_expecting_clean_outcome(path)


_WRONG = {
    bool: st.one_of(st.integers(), st.text(max_size=5), st.floats()),
    int: st.one_of(st.booleans(), st.text(max_size=5), st.floats(), st.lists(st.integers(), max_size=2)),
    float: st.one_of(st.booleans(), st.text(max_size=5), st.lists(st.floats(), max_size=2)),
    str: st.one_of(st.booleans(), st.integers(), st.floats(), st.lists(st.text(max_size=3), max_size=2)),
    tuple: st.one_of(st.booleans(), st.integers(), st.floats(), st.text(max_size=5)),
}


def _typed_fields():
    import dataclasses
    import typing

    from armbridge import config as C
    out = []
    for section, cls in (("daemon", C.DaemonConfig), ("recording", C.RecordingConfig),
                         ("links", C.LinksConfig), ("signing", C.SigningConfig), ("encoders.W", C.EncoderConfig)):
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            h = hints[f.name]
            h = tuple if (h is tuple or typing.get_origin(h) is tuple) else h
            if h in _WRONG:
                out.append((section, f.name, h))
    return out


@budget(0.3)
@given(field=st.sampled_from(_typed_fields()), data=st.data())
def test_config_known_key_with_wrong_type_names_the_key(field, data, tmp_path_factory):
    """A known key given a value of the wrong type is a ConfigError naming the file and the key."""
    from armbridge.config import ConfigError, load_config
    section, key, hint = field
    value = data.draw(_WRONG[hint])
    head, _, sub = section.partition(".")
    doc = {head: {sub: {key: value}}} if sub else {head: {key: value}}
    path = tmp_path_factory.mktemp("cfg") / "typed.toml"
    path.write_text(toml_dump(doc), encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    msg = str(info.value)
    assert str(path) in msg and key in msg, msg


# --- firmware simulator command handling ------------------------------------------------------------

def _controller():
    from armbridge.firmware_sim.controller import MotorController
    from armbridge.firmware_sim.faults import FaultInjector
    from armbridge.firmware_sim.params import ParamTable
    params = ParamTable()
    return MotorController(params, FaultInjector(params, 0), [0.0, 0.0, 0.0, 0.5, 0.0])


def _param_names():
    from armbridge.firmware_sim.params import ParamTable
    return ParamTable().names()


_PNAMES = _param_names()
_f32 = st.one_of(st.sampled_from(_FLOAT32_SPECIAL + [1.0, 0.0, -1.0, 1e9]), st.floats(width=32))
_target = st.sampled_from([(0, 0), (1, 1), (1, 0), (0, 1), (2, 1), (1, 158)])


@st.composite
def host_message(draw):
    """What a (hostile) host may send the motor controller."""
    ts, tc = draw(_target)
    kind = draw(st.sampled_from(["cmd", "arm", "param_set", "param_read", "param_list", "setpoint",
                                 "setpoint_ok", "other"]))
    if kind in ("cmd", "arm"):
        cmd = draw(st.integers(0, 65535)) if kind == "cmd" else draw(st.sampled_from(
            [al.MAV_CMD_COMPONENT_ARM_DISARM, al.MAV_CMD_ARM_ESTOP]))
        p = draw(st.lists(_f32 if kind == "cmd" else st.sampled_from([0.0, 1.0, math.nan, 2.0, -0.0]),
                          min_size=7, max_size=7))
        return al.MAVLink_command_long_message(ts, tc, cmd, draw(st.integers(0, 255)), *p)
    if kind == "param_set":
        name = draw(st.one_of(st.sampled_from(_PNAMES).map(str.encode), st.binary(max_size=16)))
        return al.MAVLink_param_set_message(ts, tc, name, draw(_f32), draw(st.integers(0, 255)))
    if kind == "param_read":
        name = draw(st.one_of(st.sampled_from(_PNAMES).map(str.encode), st.binary(max_size=16)))
        return al.MAVLink_param_request_read_message(ts, tc, name, draw(st.integers(-2**15, 2**15 - 1)))
    if kind == "param_list":
        return al.MAVLink_param_request_list_message(ts, tc)
    if kind == "setpoint":
        v = draw(st.lists(st.one_of(_f32, st.floats(-3, 3, width=32)), min_size=6, max_size=6))
        return _setpoint(draw, v, (ts, tc))
    if kind == "setpoint_ok":
        v = draw(st.lists(st.floats(-1.25, 1.25, width=32), min_size=6, max_size=6))
        return _setpoint(draw, v, (ts, tc))
    return draw(any_message())


def _through_wire(msg):
    """Pack as the host would and decode with the simulator's own parser (robust pymavlink)."""
    raw = msg.pack(al.MAVLink(None, 1, 191))
    parser = al.MAVLink(None, 1, 0)
    parser.robust_parsing = True
    out = [m for m in parser.parse_buffer(raw) or [] if m.get_type() != "BAD_DATA"]
    assert len(out) == 1
    return out[0]


@budget(0.6)
@given(msgs=st.lists(host_message(), min_size=1, max_size=25), wire=st.booleans(),
       steps=st.lists(st.integers(0, 3), min_size=25, max_size=25))
def test_firmware_controller_survives_any_command_sequence(msgs, wire, steps):
    """Any sequence of COMMAND_LONG / PARAM_* / ARM_SETPOINT (NaN, inf, huge, random ids, non-UTF-8
    names), straight or through the wire codec, interleaved with control periods: handle() never raises;
    a non-finite or over-VMAX set-point is rejected, counted and leaves the set-point unchanged; every
    parameter stays finite and inside its limits; the plant state stays finite."""
    from armbridge.firmware_sim.controller import ENABLED
    ctl = _controller()
    t_us = 0
    for msg, n_adv in zip(msgs, steps):
        m = _through_wire(msg) if wire else msg
        before_rej, before_sp = ctl.rejected_setpoints, list(ctl.setpoint)
        with watchdog(20):
            replies = ctl.handle(m, t_us)
        assert isinstance(replies, list)
        for rep in replies:  # replies must be packable (they go out on the wire)
            rep.pack(al.MAVLink(None, 1, 1))
        if m.get_type() == "ARM_SETPOINT" and m.target_system in (0, 1) and m.target_component in (0, 1):
            v = list(m.velocity)
            vmax = [ctl.params[f"VMAX_{s}"] for s in ("S1", "S2", "S3", "E", "W", "S4")]
            bad = any(not math.isfinite(x) for x in v) or any(abs(v[i]) > vmax[i] for i in range(5))
            if bad:
                assert ctl.rejected_setpoints == before_rej + 1
                assert ctl.setpoint == before_sp
            else:
                assert ctl.rejected_setpoints == before_rej
        assert all(math.isfinite(x) for x in ctl.setpoint)
        for name in ctl.params.names():
            spec = ctl.params.spec(name)
            val = ctl.params[name]
            assert math.isfinite(val) and spec.min <= val <= spec.max, f"{name} = {val}"
        for _ in range(n_adv):
            t_us += 2000
            ctl.advance(t_us, 0.002, 2)
            ctl.joint_state(t_us, 0.002).pack(al.MAVLink(None, 1, 1))
            ctl.status(t_us).pack(al.MAVLink(None, 1, 1))
            for p in ctl.pending_params():
                p.pack(al.MAVLink(None, 1, 1))
        assert all(math.isfinite(x) for x in ctl.plant.q + ctl.plant.qd), "plant state became non-finite"
        if ctl.state == ENABLED:
            assert all(math.isfinite(x) for x in ctl.v_ref)


@st.composite
def in_range_param_sets(draw):
    """PARAM_SETs of values inside each parameter's declared limits (extremes included)."""
    from armbridge.firmware_sim.params import ParamTable
    table = ParamTable()
    names = draw(st.lists(st.sampled_from([n for n in _PNAMES if n not in ("FLT_DISC_T", "FLT_GARBAGE")]),
                          max_size=12))
    out = []
    for n in names:
        spec = table.spec(n)
        v = draw(st.one_of(st.sampled_from([spec.min, spec.max]),
                           st.floats(spec.min, spec.max)))
        out.append(al.MAVLink_param_set_message(1, 1, n.encode(), v, al.MAV_PARAM_TYPE_REAL32))
    return out


@budget(0.3)
@given(sets=in_range_param_sets(), setpoints=st.lists(st.lists(st.floats(-1, 1), min_size=6, max_size=6),
                                                      min_size=1, max_size=10),
       periods=st.integers(1, 200))
def test_firmware_any_in_range_parameters_keep_the_plant_finite(sets, setpoints, periods):
    """Whatever a ground station sets within the declared limits (gains at their maxima, inverted hard
    stops, tiny torque limits, watchdog extremes, fault switches): enabling and driving the arm with
    valid set-points never raises, and joint positions, velocities and reported frames stay finite."""
    from armbridge.firmware_sim.controller import ENABLED
    ctl = _controller()
    for m in sets:
        ctl.handle(m, 0)
    ctl.handle(al.MAVLink_command_long_message(1, 1, al.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0), 0)
    t_us = 0
    vmax = [ctl.params[f"VMAX_{s}"] for s in ("S1", "S2", "S3", "E", "W", "S4")]
    for k in range(periods):
        frac = setpoints[k % len(setpoints)]
        sp = al.MAVLink_arm_setpoint_message(t_us, t_us, [f * v * 0.99 for f, v in zip(frac, vmax)], k, k, 1, 1)
        ctl.handle(sp, t_us)
        t_us += 2000
        ctl.advance(t_us, 0.002, 2)
        js = ctl.joint_state(t_us, 0.002)
        js.pack(al.MAVLink(None, 1, 1))
        assert all(math.isfinite(x) for x in js.velocity), js.velocity
        assert all(math.isfinite(x) for x in ctl.plant.q + ctl.plant.qd), (ctl.plant.q, ctl.plant.qd)
    if ctl.state == ENABLED:
        assert all(math.isfinite(x) for x in ctl.v_ref)


# --- MCAP reading path ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def small_recording(tmp_path_factory) -> bytes:
    """A small finished recording from the project recorder: raw frames, a JSON topic, metadata, an
    attachment, several chunks."""
    from armbridge import topics
    from armbridge.recorder import RecorderConfig, ThreadRecorder
    d = tmp_path_factory.mktemp("rec")
    rec = ThreadRecorder(RecorderConfig(out_dir=d, prefix="fz", chunk_bytes=600, min_free_bytes=0),
                         {"armbridge": {"version": "0", "config_toml": "x = 1\n"}, "geometry": {"a": "0.04", "l": "0.28"}},
                         {"config.toml": ("application/toml", b"x = 1\n")}).start()
    mav = al.MAVLink(None, 1, 1)
    for i in range(60):
        raw = al.MAVLink_heartbeat_message(0, 8, 0, i, 3, 3).pack(mav)
        rec.write_raw("arm", "rx", raw, 1000 * i)
        if i % 3 == 0:
            rec.write(topics.BRIDGE_TIMING, 1000 * i + 1,
                      {"state_seq": i, "rx_ns": i, "tx_ns": i + 5, "latency_ns": 5, "late": i % 2 == 0})
    rec.close()
    assert rec.error is None
    return rec.paths[0].read_bytes()


@st.composite
def damaged_mcap(draw, original: bytes):
    data = bytearray(original)
    for _ in range(draw(st.integers(1, 4))):
        how = draw(st.sampled_from(["truncate", "flip", "byte", "splice", "delete"]))
        if not data:
            break
        i = draw(st.integers(0, len(data) - 1))
        if how == "truncate":
            del data[i:]
        elif how == "flip":
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif how == "byte":
            data[i] = draw(st.integers(0, 255))
        elif how == "splice":
            data[i:i] = draw(st.binary(min_size=1, max_size=64))
        else:
            del data[i:i + draw(st.integers(1, 64))]
    return bytes(data)


def _check_mcap_readers(data: bytes, d: Path) -> None:
    from mcap.reader import SeekingReader

    from armbridge.recorder.recover import RecoverError, read_messages_tolerant, recover
    src = d / "in.mcap"
    out = d / "out.mcap"
    src.write_bytes(data)
    with watchdog(30):
        try:
            reader = read_messages_tolerant(src)
            n = sum(1 for _ in reader)
            assert reader.messages == n
            assert 0 <= reader.good_offset <= reader.file_size == len(data)
        except RecoverError:
            pass
        try:
            report = recover(src, out, force=True)
        except RecoverError:
            report = None
        if report is not None:
            with open(out, "rb") as fh:  # the reference reader must accept the rebuilt file
                r = SeekingReader(fh, validate_crcs=True)
                summary = r.get_summary()
                assert summary is not None
                assert sum(1 for _ in r.iter_messages()) == report.messages_recovered
                assert summary.statistics.message_count == report.messages_recovered
            assert src.read_bytes() == data, "recover modified its source"
        try:
            from armbridge.offline.recording import RecordingError, load_session
        except ImportError:
            return
        try:
            session = load_session(src)
            for cols in session.topics.values():
                lens = {len(v) for v in cols.values()}
                assert len(lens) <= 1, "columns of one topic differ in length"
            list(session.iter_raw())
        except RecordingError:
            pass


@budget(0.6)
@given(data=st.data())
def test_mcap_readers_survive_damaged_recordings(small_recording, data, tmp_path_factory):
    """A real recording truncated, bit-flipped, overwritten, spliced or cut: read_messages_tolerant,
    recover and load_session succeed or raise RecoverError / RecordingError, never anything else and
    never hang; recover's output is read back by the reference mcap reader with matching counts."""
    damaged = data.draw(damaged_mcap(small_recording))
    _check_mcap_readers(damaged, tmp_path_factory.mktemp("mcap"))


@budget(0.2)
@given(blob=st.binary(max_size=600), keep_magic=st.booleans())
def test_mcap_readers_survive_arbitrary_bytes(blob, keep_magic, tmp_path_factory):
    """Arbitrary bytes (optionally behind a valid MCAP magic) as a recording: the documented errors or a
    result, nothing else."""
    from armbridge.recorder.scan import MAGIC as MCAP_MAGIC
    _check_mcap_readers((MCAP_MAGIC if keep_magic else b"") + blob, tmp_path_factory.mktemp("mcap"))


def _serialize(*records) -> bytes:
    from mcap.data_stream import RecordBuilder
    rb = RecordBuilder()
    for r in records:
        r.write(rb)
    return rb.end()


@pytest.fixture(scope="module")
def inner_records(small_recording) -> bytes:
    """The data records (schemas, channels, messages, metadata, attachments) of the small recording,
    uncompressed and concatenated: what a chunk holds."""
    import io

    from mcap.records import Attachment, Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    keep = (Schema, Channel, Message, Metadata, Attachment)
    recs = [r for r in StreamReader(io.BytesIO(small_recording)).records if isinstance(r, keep)]
    return _serialize(*recs)


def _envelope(inner: bytes, how: str, crc_ok: bool) -> bytes:
    """A complete MCAP file around (mutated) inner records: at top level, or in one uncompressed or
    zstd chunk whose size and CRC match the mutated bytes, so the damage reaches the record parsers."""
    import zlib

    import zstandard
    from mcap.records import Chunk, DataEnd, Footer, Header
    from armbridge.recorder.scan import MAGIC as MCAP_MAGIC
    head = _serialize(Header(profile="", library="fuzz"))
    if how == "top":
        body = inner
    else:
        data = inner if how == "chunk" else zstandard.ZstdCompressor().compress(inner)
        body = _serialize(Chunk(compression="" if how == "chunk" else "zstd", data=data, message_start_time=0,
                                message_end_time=2**40, uncompressed_crc=zlib.crc32(inner) if crc_ok else 0,
                                uncompressed_size=len(inner)))
    tail = _serialize(DataEnd(data_section_crc=0), Footer(summary_start=0, summary_offset_start=0, summary_crc=0))
    return MCAP_MAGIC + head + body + tail + MCAP_MAGIC


@budget(0.6)
@given(data=st.data(), how=st.sampled_from(["top", "chunk", "zstd"]), crc_ok=st.booleans())
def test_mcap_readers_survive_damaged_records_inside_valid_chunks(inner_records, data, how, crc_ok,
                                                                  tmp_path_factory):
    """Damage to the records themselves (lengths, string sizes, ids, maps, message headers), carried in
    an envelope whose chunk size/CRC/compression are valid so it is not caught at the chunk level: the
    same outcome rules as above for read_messages_tolerant, recover and load_session."""
    inner = data.draw(damaged_mcap(inner_records))
    _check_mcap_readers(_envelope(inner, how, crc_ok), tmp_path_factory.mktemp("mcap"))


# --- regressions found by fuzzing -------------------------------------------------------------------

def test_regression_config_huge_integer_for_a_float_key(tmp_path):
    """`[daemon] stale_state_s = 1e400 written as an integer` is a ConfigError naming the file and key."""
    from armbridge.config import ConfigError, load_config
    path = tmp_path / "huge.toml"
    path.write_text("[daemon]\nstale_state_s = 1" + "0" * 400 + "\n", encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(path) in str(info.value) and "stale_state_s" in str(info.value)


@pytest.mark.parametrize("value", [
    pytest.param("[1]", id="integer"),
    pytest.param('[["HEARTBEAT"]]', id="nested-array"),
    pytest.param('["ARM_SETPOINT"]', id="never-unsigned"),
    pytest.param('["NO_SUCH_MESSAGE"]', id="unknown-name"),
])
def test_regression_config_allow_unsigned_must_be_message_names(tmp_path, value):
    """`[signing] allow_unsigned` must be an array of known message names other than ARM_SETPOINT; any
    other element is a ConfigError naming the key, at load time, not a crash when the daemon starts."""
    from armbridge.config import ConfigError, load_config
    path = tmp_path / "sig.toml"
    path.write_text(f'[signing]\nkey_file = "k"\nallow_unsigned = {value}\n', encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(path) in str(info.value) and "allow_unsigned" in str(info.value)
