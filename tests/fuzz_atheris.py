"""Coverage-guided fuzzing of armbridge's parsers with atheris (libFuzzer for Python).

    .venv/bin/python tests/fuzz_atheris.py TARGET [libFuzzer options]
    .venv/bin/python tests/fuzz_atheris.py link -atheris_runs=100000
    .venv/bin/python tests/fuzz_atheris.py mcap -max_total_time=600 corpus_dir/

Targets (the same properties as tests/test_fuzz.py, see docs/fuzzing.md):
    link      the link's receive path (Link._feed: the verified codec + counters) on arbitrary bytes fed in
              two pieces; asserts nothing raises and every byte is accounted for
    signed    the same with signing on: no ARM_SETPOINT is ever accepted without a valid signature
    config    armbridge.config.load_config on arbitrary file contents: a Config or a ConfigError naming the file
    sim       the firmware simulator's controller: bytes decoded by the simulator's parser, every decoded
              message handed to MotorController.handle(); params stay finite and in range
    mcap      recover / read_messages_tolerant / load_session on arbitrary bytes behind the MCAP magic

Seed corpus (valid frames, a real recording, the example config) for a faster start:

    .venv/bin/python tests/fuzz_atheris.py corpus fuzz-corpus        # writes fuzz-corpus/TARGET/*
    .venv/bin/python tests/fuzz_atheris.py link fuzz-corpus/link -atheris_runs=100000

A crash prints the input and writes it as crash-<sha1> (libFuzzer's behaviour); reproduce with
`python tests/fuzz_atheris.py TARGET crash-<sha1>`. Not collected by pytest (no test_ prefix).
"""

from __future__ import annotations

import atexit
import hashlib
import math
import shutil
import sys
import tempfile
from pathlib import Path

import atheris

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

with atheris.instrument_imports():
    from armbridge.drivers import armlink as al
    from armbridge.drivers import signing as _signing  # noqa: F401 - instrumented for coverage
    from armbridge.drivers.link import open_link
    from armbridge.drivers.signing import SigningConfig
    from armbridge import config as _config
    from armbridge.recorder import recover as _recover
    from armbridge.recorder.scan import MAGIC as _MAGIC
    from armbridge.firmware_sim import controller as _controller, params as _params
    from armbridge.firmware_sim.faults import FaultInjector
    try:
        from armbridge.offline import recording as _recording
    except ImportError:  # pragma: no cover - not yet in the tree
        _recording = None

import logging

logging.disable(logging.CRITICAL)  # rejection warnings at libFuzzer speed would drown the output

_TMP = Path(tempfile.mkdtemp(prefix="armbridge-atheris-"))
atexit.register(shutil.rmtree, _TMP, True)
_KEY = bytes(range(32))


def _new_link(signing=None):
    # _feed is the receive path recv() runs after each read; no transport is needed for it.
    return open_link("loop://atheris", heartbeat=False, signing=signing)


def fuzz_link(data: bytes) -> None:
    fdp = atheris.FuzzedDataProvider(data)
    cut = fdp.ConsumeIntInRange(0, len(data))
    raw = fdp.ConsumeBytes(len(data))
    link = _new_link()
    got = []
    for piece in (raw[:cut], raw[cut:]):
        link._feed(piece, 0)
        got += list(link._rx)
        link._rx.clear()
    s = link.stats
    assert s.bytes_in == len(raw)
    assert s.frames_in == len(got)
    assert sum(len(r.raw) for r in got) + s.bytes_discarded + link.mav.buf_len() == s.bytes_in, s


def fuzz_signed(data: bytes) -> None:
    link = _new_link(SigningConfig(key=_KEY, sign_outgoing=False))
    link._feed(data, 0)
    for r in link._rx:
        raw = bytes(r.raw)
        if r.msg.get_msgId() != al.MAVLINK_MSG_ID_HEARTBEAT:
            assert raw[2] & al.MAVLINK_IFLAG_SIGNED and \
                hashlib.sha256(_KEY + raw[:-6]).digest()[:6] == raw[-6:], "accepted without a valid signature"


def fuzz_config(data: bytes) -> None:
    path = _TMP / "fuzz.toml"
    path.write_bytes(data)
    try:
        cfg = _config.load_config(path)
    except _config.ConfigError as err:
        assert str(path) in str(err), err
        return
    assert isinstance(cfg, _config.Config)


def fuzz_sim(data: bytes) -> None:
    params = _params.ParamTable()
    ctl = _controller.MotorController(params, FaultInjector(params, 0), [0.0, 0.0, 0.0, 0.5, 0.0])
    # Enable first so set-points reach the regulators.
    ctl.handle(al.MAVLink_command_long_message(1, 1, al.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0), 0)
    parser = al.MAVLink(None, 1, 0)
    parser.robust_parsing = True
    # The fuzzer rarely finds a valid CRC by itself: also read the input as "host messages" of fuzzed
    # type and field bytes, packed by the codec, so handle() sees decodable frames of every type.
    fdp = atheris.FuzzedDataProvider(data)
    frames = bytearray()
    mav = al.MAVLink(None, 1, 191)
    types = [al.MAVLink_command_long_message, al.MAVLink_param_set_message, al.MAVLink_arm_setpoint_message,
             al.MAVLink_param_request_read_message, al.MAVLink_param_request_list_message]
    while fdp.remaining_bytes() > 4:
        cls = types[fdp.ConsumeIntInRange(0, len(types) - 1)]
        payload = fdp.ConsumeBytes(cls.unpacker.size)
        frames += _pack_raw(mav, cls, payload + bytes(cls.unpacker.size - len(payload)))
    t = 0
    for m in (parser.parse_buffer(bytes(frames)) or []):
        if m.get_type() == "BAD_DATA":
            continue
        ctl.handle(m, t)
        t += 2000
        ctl.advance(t, 0.002, 2)
        ctl.joint_state(t, 0.002)
    for name in params.names():
        v, spec = params[name], params.spec(name)
        assert math.isfinite(v) and spec.min <= v <= spec.max, (name, v)
    assert all(math.isfinite(x) for x in ctl.setpoint)
    assert all(math.isfinite(x) for x in ctl.plant.q + ctl.plant.qd)


def _pack_raw(mav, cls, payload: bytes) -> bytes:
    """A MAVLink 2 frame of `cls` carrying `payload` as is (any field bits, NaN included)."""
    import struct
    while len(payload) > 1 and payload[-1] == 0:  # MAVLink 2 truncates trailing zeros
        payload = payload[:-1]
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent,
                      cls.id & 0xFFFF, cls.id >> 16)
    mav.seq = (mav.seq + 1) % 256
    crc = al.x25crc(hdr[1:] + payload)
    crc.accumulate(bytes([cls.crc_extra]))
    return hdr + payload + struct.pack("<H", crc.crc)


def fuzz_mcap(data: bytes) -> None:
    src, out = _TMP / "in.mcap", _TMP / "out.mcap"
    src.write_bytes(_MAGIC + data)
    try:
        reader = _recover.read_messages_tolerant(src)
        for _ in reader:
            pass
    except _recover.RecoverError:
        pass
    try:
        _recover.recover(src, out, force=True)
        from mcap.reader import SeekingReader
        with open(out, "rb") as fh:
            r = SeekingReader(fh, validate_crcs=True)
            assert r.get_summary() is not None
            for _ in r.iter_messages():
                pass
    except _recover.RecoverError:
        pass
    if _recording is not None:
        try:
            _recording.load_session(src)
        except _recording.RecordingError:
            pass


TARGETS = {"link": fuzz_link, "signed": fuzz_signed, "config": fuzz_config, "sim": fuzz_sim, "mcap": fuzz_mcap}


def write_corpus(root: Path) -> None:
    """A few valid inputs per target, so the fuzzer starts from the interesting structure."""
    from armbridge.recorder import RecorderConfig, ThreadRecorder
    mav = al.MAVLink(None, 1, 1)
    frames = [al.MAVLink_heartbeat_message(0, 8, 0, 0, 3, 3),
              al.MAVLink_arm_setpoint_message(1, 2, [0.1] * 6, 3, 4, 1, 1),
              al.MAVLink_arm_joint_state_message(1, 2, [1] * 6, [0.5] * 6, 3, 4, [0] * 6),
              al.MAVLink_command_long_message(1, 1, al.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0),
              al.MAVLink_param_set_message(1, 1, b"VMAX_S1", 1.0, al.MAV_PARAM_TYPE_REAL32)]
    for target in ("link", "signed", "sim"):
        (root / target).mkdir(parents=True, exist_ok=True)
    for i, f in enumerate(frames):
        (root / "link" / f"frame{i}").write_bytes(f.pack(mav))
    signer = al.MAVLink(None, 1, 1)
    signer.signing.secret_key, signer.signing.sign_outgoing = _KEY, True
    signer.signing.timestamp = 1 << 40
    for i, f in enumerate(frames):
        (root / "signed" / f"frame{i}").write_bytes(f.pack(signer))
    for i in range(5):
        (root / "sim" / f"seed{i}").write_bytes(bytes([i]) + bytes(range(i, 60 + i)))
    (root / "config").mkdir(parents=True, exist_ok=True)
    (root / "config" / "example.toml").write_bytes(
        b'[links]\narm = "loop://x"\n[daemon]\nstale_state_s = 0.05\nsources = ["button"]\n'
        b'[encoders.S1]\nsign = -1\n[signing]\nallow_unsigned = ["HEARTBEAT"]\n')
    (root / "mcap").mkdir(parents=True, exist_ok=True)
    rec = ThreadRecorder(RecorderConfig(out_dir=_TMP / "rec", prefix="seed", chunk_bytes=400, min_free_bytes=0),
                         {"geometry": {"a": "0.04"}}).start()
    for i in range(20):
        rec.write_raw("arm", "rx", frames[i % len(frames)].pack(mav), 1000 * i)
    rec.close()
    (root / "mcap" / "recording").write_bytes(rec.paths[0].read_bytes()[len(_MAGIC):])


def main() -> None:
    if len(sys.argv) == 3 and sys.argv[1] == "corpus":
        write_corpus(Path(sys.argv[2]))
        print(f"wrote seed inputs under {sys.argv[2]}/{{{','.join(TARGETS)}}}")
        return
    if len(sys.argv) < 2 or sys.argv[1] not in TARGETS:
        print(f"usage: {sys.argv[0]} {{{','.join(TARGETS)}}} [libFuzzer options]", file=sys.stderr)
        sys.exit(2)
    target = TARGETS[sys.argv[1]]
    atheris.Setup([sys.argv[0]] + sys.argv[2:], target)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
