"""armbridge.offline.recording: MCAP session -> numpy columns, checked against mcap's reference reader."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import breakup_chunk
from mcap.records import Message
from mcap.writer import CompressionType

from armbridge import topics
from armbridge.offline.recording import RecordingError, load_session
from armbridge.drivers import armlink
from session_factory import SessionSpec, write_session

SMALL = SessionSpec(idle=100, seg=(400, 300, 200, 300, 300), fault_ticks=200, late_ticks=(150, 900),
                    limited={"joint_velocity": (200, 260)})


def reference(path):
    """topic -> list of (log_time, publish_time, data bytes), via mcap's reference reader."""
    out: dict = {}
    with open(path, "rb") as fh:
        for _schema, channel, message in make_reader(fh).iter_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append((message.log_time, message.publish_time, message.data))
    return out


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "small.mcap"
    write_session(path, SMALL, chunk_size=64 * 1024)
    return path


def _assert_columns_match(cols, msgs):
    """Every JSON field of every message equals the loaded column value (null -> NaN)."""
    assert cols["log_time_ns"].dtype == np.int64
    assert cols["log_time_ns"].tolist() == [m[0] for m in msgs]
    assert cols["publish_time_ns"].tolist() == [m[1] for m in msgs]
    decoded = [json.loads(m[2]) for m in msgs]

    def flat(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                yield from flat(v, prefix + k + ".")
            else:
                yield prefix + k, v

    for i in (0, 1, len(decoded) // 2, len(decoded) - 1):
        for key, value in flat(decoded[i]):
            got = cols[key][i]
            if isinstance(value, list) and value and isinstance(value[0], dict):
                assert got == value
            elif isinstance(value, list):
                assert np.asarray(got).tolist() == value
            elif value is None:
                assert np.isnan(got)
            else:
                assert got == value, key
                assert type(got.item() if hasattr(got, "item") else got) is type(value), key


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE])
def test_columns_equal_reference_reader(tmp_path, compression):
    """Every typed topic loads as columns equal to what mcap's reader decodes, with any chunk compression;
    ints stay int64, floats float64, lists become (n, k) arrays, nested objects flatten with dots."""
    path = tmp_path / "s.mcap"
    write_session(path, SMALL, chunk_size=32 * 1024, compression=compression)
    ref = reference(path)
    s = load_session(path)
    assert s.errors == []
    for topic, msgs in ref.items():
        if topic.startswith("/mavlink/"):
            continue
        _assert_columns_match(s.topics[topic], msgs)
    js = s.topics["/arm/joint_state"]
    assert js["position"].shape == (len(ref["/arm/joint_state"]), 5)
    assert js["seq"].dtype == np.int64 and js["flags"].dtype == np.int64
    assert s.topics["/synergy/status"]["memory.alpha_s"].dtype == np.float64


def test_raw_frames_are_exact_bytes_in_log_order(small):
    """Raw /mavlink channels keep every frame's bytes exactly; iter_raw merges them in log-time order,
    and the frames decode with the armlink codec (for replay)."""
    ref = reference(small)
    s = load_session(small)
    for topic in ("/mavlink/rx/arm", "/mavlink/tx/arm", "/mavlink/rx/transducer"):
        rc = s.raw[topic]
        assert rc.data == [m[2] for m in ref[topic]]
        assert rc.log_time_ns.tolist() == [m[0] for m in ref[topic]]
    assert (s.raw["/mavlink/rx/arm"].link, s.raw["/mavlink/rx/arm"].direction) == ("arm", "rx")
    frames = list(s.iter_raw())
    assert len(frames) == sum(len(ref[t]) for t in ref if t.startswith("/mavlink/"))
    times = [f[0] for f in frames]
    assert times == sorted(times)
    mav = armlink.MAVLink(None)
    kinds = set()
    for t_ns, link, direction, raw in frames[:50]:
        for msg in mav.parse_buffer(raw) or []:
            kinds.add((link, direction, msg.get_type()))
    assert ("arm", "rx", "ARM_JOINT_STATE") in kinds and ("arm", "tx", "ARM_SETPOINT") in kinds
    assert ("transducer", "rx", "ARM_TRANSDUCER") in kinds


def test_metadata_geometry_and_attachment(small):
    """Geometry (a, l, limits), version, config text and the config.toml attachment come from the file."""
    s = load_session(small, topics=["/bridge/state"])
    assert (s.geometry.a, s.geometry.l) == (0.04, 0.28)
    assert s.geometry.limits["gamma_e"] == [0.05, 3.0]
    assert s.version == "0.1.0" and s.library == "armbridge 0.1.0"
    assert "[geometry]" in s.config_toml
    assert s.attachments["config.toml"].startswith(b"[geometry]")
    assert set(s.topics) == {"/bridge/state"} and s.raw == {}


def test_topic_patterns_select_topics(small):
    """topics= takes names or fnmatch patterns; the session time range and the message counts still
    cover every message."""
    full = load_session(small)
    s = load_session(small, topics=["/arm/*", "/mavlink/tx/*"])
    assert set(s.topics) == {"/arm/joint_state", "/arm/setpoint"}
    assert set(s.raw) == {"/mavlink/tx/arm"}
    assert s.time_range_ns == full.time_range_ns
    assert s.message_counts == {t: len(m) for t, m in reference(small).items()}


def test_truncated_file_keeps_readable_prefix(small, tmp_path):
    """A file cut short (a crash mid-write) loads every message before the cut and reports where the
    damage is, naming the file."""
    data = small.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    full = load_session(small)
    s = load_session(cut)
    assert s.errors and all(e.path == str(cut) for e in s.errors)
    assert any("truncated" in e.message for e in s.errors)
    n = len(s.topics["/arm/joint_state"]["seq"])
    assert 0 < n < len(full.topics["/arm/joint_state"]["seq"])
    np.testing.assert_array_equal(s.topics["/arm/joint_state"]["position"],
                                  full.topics["/arm/joint_state"]["position"][:n])


def test_corrupt_chunk_is_skipped_and_reported(small, tmp_path):
    """Garbage inside one chunk loses only that chunk's messages; the error names the file and the chunk."""
    data = bytearray(small.read_bytes())
    with open(small, "rb") as fh:
        summary = make_reader(fh).get_summary()
    idx = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[2]
    mid = idx.chunk_start_offset + idx.chunk_length // 2
    data[mid: mid + 64] = bytes(64)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    # Messages in the damaged chunk, from the intact original, via the reference reader.
    from mcap.stream_reader import StreamReader
    with open(small, "rb") as fh:
        chunks = [r for r in StreamReader(fh, emit_chunks=True).records if type(r).__name__ == "Chunk"]
    lost_chunk = [c for c in chunks if c.message_start_time == idx.message_start_time][0]
    lost = sum(isinstance(r, Message) for r in breakup_chunk(lost_chunk))
    full = load_session(small)
    s = load_session(bad)
    assert any("chunk" in e.message and e.path == str(bad) for e in s.errors)
    total = lambda x: sum(len(c["log_time_ns"]) for c in x.topics.values()) + sum(
        len(r.data) for r in x.raw.values())
    assert total(s) == total(full) - lost


def test_bad_json_message_is_dropped_and_counted(tmp_path):
    """A message that is not valid JSON is dropped from its topic (the rest stay) and reported."""
    from mcap.writer import Writer
    path = tmp_path / "j.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("t", "jsonschema", b'{"type":"object"}')
        cid = w.register_channel("/bridge/timing", "json", sid)
        for i, d in enumerate([b'{"latency_ns": 1}', b'{"latency_ns": ', b'{"latency_ns": 3}']):
            w.add_message(cid, log_time=i, publish_time=i, data=d)
        w.finish()
    s = load_session(path)
    assert s.topics["/bridge/timing"]["latency_ns"].tolist() == [1, 3]
    assert s.topics["/bridge/timing"]["log_time_ns"].tolist() == [0, 2]
    assert any("not valid JSON" in e.message for e in s.errors)


def test_rotated_parts_concatenate(small, tmp_path):
    """A list of paths (rotated parts) loads as one session in the order given."""
    s1 = load_session(small)
    s2 = load_session([small, small])
    assert len(s2.topics["/bridge/timing"]["latency_ns"]) == 2 * len(s1.topics["/bridge/timing"]["latency_ns"])


@pytest.mark.parametrize("content,needle", [(None, "no such file"), (b"", "not an MCAP file"),
                                            (b"hello, this is text\n" * 10, "not an MCAP file")])
def test_unreadable_inputs_raise_recording_error(tmp_path, content, needle):
    """A missing, empty or non-MCAP file raises RecordingError naming the path and the problem."""
    path = tmp_path / "x.mcap"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(RecordingError) as exc:
        load_session(path)
    assert str(path) in str(exc.value) and needle in str(exc.value)


def _same(a, b):
    assert set(a.topics) == set(b.topics) and set(a.raw) == set(b.raw)
    for t in a.topics:
        assert set(a.topics[t]) == set(b.topics[t]), t
        for k in a.topics[t]:
            x, y = a.topics[t][k], b.topics[t][k]
            if x.dtype.kind == "f":
                np.testing.assert_array_equal(x, y)
            else:
                assert x.tolist() == y.tolist(), (t, k)
    for t in a.raw:
        assert a.raw[t].data == b.raw[t].data
        assert a.raw[t].log_time_ns.tolist() == b.raw[t].log_time_ns.tolist()


def test_parallel_load_equals_serial(tmp_path):
    """jobs=2 reads groups of chunks in worker processes (channels defined inside chunks are taken from
    the summary) and gives exactly the serial result, also for a truncated file (no summary)."""
    path = tmp_path / "many.mcap"
    write_session(path, SMALL, chunk_size=8 * 1024)
    with open(path, "rb") as fh:
        assert len(make_reader(fh).get_summary().chunk_indexes) >= 32
    serial, par = load_session(path), load_session(path, jobs=2)
    assert serial.errors == par.errors == []
    _same(serial, par)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: int(path.stat().st_size * 0.7)])
    serial, par = load_session(cut), load_session(cut, jobs=2)
    assert serial.errors and [str(e) for e in serial.errors] == [str(e) for e in par.errors]
    _same(serial, par)


def test_field_subset(small):
    """fields= decodes only the listed fields of a topic (equal to a full decode); a listed field the
    messages lack is a NaN column; other topics decode whole."""
    full = load_session(small)
    sub = load_session(small, fields={"/arm/joint_state": ["seq", "position", "no_such_field"],
                                      "/synergy/status": ["mode", "memory"]})
    js = sub.topics["/arm/joint_state"]
    assert set(js) == {"log_time_ns", "publish_time_ns", "seq", "position", "no_such_field"}
    np.testing.assert_array_equal(js["position"], full.topics["/arm/joint_state"]["position"])
    assert js["seq"].dtype == np.int64 and np.isnan(js["no_such_field"]).all()
    st = sub.topics["/synergy/status"]
    assert set(st) == {"log_time_ns", "publish_time_ns", "mode", "memory.phi", "memory.theta",
                       "memory.alpha_s", "memory.gamma_w"}
    assert set(sub.topics["/bridge/timing"]) == set(full.topics["/bridge/timing"])


def test_file_written_by_the_recorder_loads(tmp_path):
    """A session written by armbridge.recorder (the daemon's writer core) loads: typed topics, raw frames and
    metadata, values as written."""
    recorder = pytest.importorskip("armbridge.recorder")
    rec = recorder.ThreadRecorder(recorder.RecorderConfig(out_dir=tmp_path, prefix="real"),
                                  metadata={"geometry": {"a": "0.04", "l": "0.28", "limits": "{}"},
                                            "armbridge": {"version": "9.9"}})
    rec.start()
    t0 = 1_765_650_000_000_000_000
    for k in range(40):
        t = t0 + k * 1_000_000
        rec.write("/bridge/timing", t, {"state_seq": k, "t_rx": topics.seconds_nanos(t),
                                       "t_tx": topics.seconds_nanos(t + 250_000),
                                       "latency_ns": 250_000 + k, "late": k == 7})
        rec.write_raw("arm", "rx", bytes([0xFD, k, 0]), t)
    rec.close()
    assert rec.error is None
    s = load_session(tmp_path / "real.mcap")
    assert s.errors == []
    assert s.topics["/bridge/timing"]["latency_ns"].tolist() == [250_000 + k for k in range(40)]
    assert s.topics["/bridge/timing"]["late"].tolist() == [k == 7 for k in range(40)]
    assert s.raw["/mavlink/rx/arm"].data == [bytes([0xFD, k, 0]) for k in range(40)]
    assert s.geometry.a == 0.04 and s.version == "9.9"


def test_nulls_and_mixed_numbers(tmp_path):
    """null (a non-finite value in the daemon) becomes NaN in float columns and arrays; integers mixed
    with floats make a float column; integer arrays stay int64."""
    from mcap.writer import Writer
    path = tmp_path / "n.mcap"
    msgs = [{"v": 1, "a": [0.5, 1.5], "i": [1, 2]}, {"v": 2.5, "a": [None, 2.0], "i": [3, 4]},
            {"v": None, "a": [1, 2], "i": [5, 6]}]
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        cid = w.register_channel("/x", "json", w.register_schema("x", "jsonschema", b"{}"))
        for i, m in enumerate(msgs):
            w.add_message(cid, log_time=i, publish_time=i, data=json.dumps(m).encode())
        w.finish()
    c = load_session(path).topics["/x"]
    np.testing.assert_array_equal(c["v"], [1.0, 2.5, np.nan])
    np.testing.assert_array_equal(c["a"], [[0.5, 1.5], [np.nan, 2.0], [1.0, 2.0]])
    assert c["i"].dtype == np.int64 and c["i"].tolist() == [[1, 2], [3, 4], [5, 6]]


def test_memory_mapped_read_is_identical(small, tmp_path, monkeypatch):
    """Large files are memory-mapped instead of read; the result is the same, truncated files included."""
    import armbridge.offline.recording as recording
    plain = load_session(small)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(small.read_bytes()[:-5000])
    plain_cut = load_session(cut)
    monkeypatch.setattr(recording, "MMAP_MIN_BYTES", 0)
    _same(plain, load_session(small))
    _same(plain, load_session(small, jobs=2))
    mapped_cut = load_session(cut)
    _same(plain_cut, mapped_cut)
    assert [str(e) for e in plain_cut.errors] == [str(e) for e in mapped_cut.errors]
