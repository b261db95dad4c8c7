"""`armbridge recover` and the tolerant reader, on real truncated, corrupt and SIGKILLed recordings."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from mcap.reader import NonSeekingReader, SeekingReader

from armbridge import topics
from armbridge.recorder import RecorderConfig, ThreadRecorder
from armbridge.recorder.recover import RecoverError, TolerantReader, cli, read_messages_tolerant, recover

READERS = [SeekingReader, NonSeekingReader]
REPO = Path(__file__).resolve().parents[1]
METADATA = {"armbridge": {"version": "0.1.0", "config_toml": "x = 1\n"}, "geometry": {"a": "0.04", "l": "0.28"}}
ATTACHMENTS = {"config.toml": ("application/toml", b"x = 1\n")}


def record(path_dir: Path, n: int = 600, chunk_bytes: int = 3000) -> tuple[Path, list[tuple[str, int, bytes]]]:
    """A finished recording with many small chunks; returns it and the (topic, log_time, data) written."""
    rec = ThreadRecorder(RecorderConfig(out_dir=path_dir, prefix="rec", chunk_bytes=chunk_bytes, min_free_bytes=0),
                         METADATA, ATTACHMENTS).start()
    expected = []
    for i in range(n):
        raw = b"\xfd" + i.to_bytes(4, "little") + os.urandom(i % 20)
        rec.write_raw("arm", "rx", raw, 10 * i)
        expected.append(("/mavlink/rx/arm", 10 * i, raw))
        if i % 3 == 0:
            msg = {"state_seq": i, "rx_ns": i, "tx_ns": i + 5, "latency_ns": 5, "late": False}
            rec.write(topics.BRIDGE_TIMING, 10 * i + 1, msg)
            expected.append((topics.BRIDGE_TIMING, 10 * i + 1, topics.encode(msg)))
    rec.close()
    assert rec.error is None
    return rec.paths[0], expected


def messages(path: Path, reader_cls=SeekingReader) -> list[tuple[str, int, bytes]]:
    with open(path, "rb") as fh:
        return [(c.topic, m.log_time, bytes(m.data))
                for _, c, m in reader_cls(fh, validate_crcs=True).iter_messages(log_time_order=False)]


def assert_valid_indexed(path: Path, n_messages: int) -> None:
    with open(path, "rb") as fh:
        reader = SeekingReader(fh, validate_crcs=True)
        s = reader.get_summary()
        assert s is not None and s.statistics.message_count == n_messages
        assert (len(s.chunk_indexes) > 0) == (n_messages > 0)
        assert sum(1 for _ in reader.iter_messages()) == n_messages


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return record(tmp_path_factory.mktemp("rec"))


@pytest.mark.parametrize("reader_cls", READERS)
def test_recover_of_an_intact_file_keeps_everything(tmp_path, recording, reader_cls):
    """An intact recording recovers to an equivalent file: same messages, metadata and attachments,
    nothing discarded, reported as complete."""
    path, expected = recording
    out = tmp_path / "out.mcap"
    report = recover(path, out)
    assert report.complete and report.error is None and report.bytes_discarded == 0
    assert report.messages_recovered == len(expected)
    assert messages(out, reader_cls) == expected
    with open(out, "rb") as fh:
        assert {m.name for m in reader_cls(fh).iter_metadata()} == {"armbridge", "geometry", "recording"}
    with open(out, "rb") as fh:
        assert [(a.name, a.data) for a in reader_cls(fh).iter_attachments()] == [("config.toml", b"x = 1\n")]
    assert_valid_indexed(out, len(expected))


def test_recover_at_many_random_truncation_offsets(tmp_path, recording):
    """A recording cut at any byte offset (every offset in the first 100 bytes, 150 random ones after)
    never makes recover crash: a cut that leaves nothing readable beyond the header (or not even the
    magic) is a RecoverError and writes nothing; any other cut gives a valid, indexed MCAP holding
    exactly a prefix of the recorded messages, reported as lost (exit status 3) when the cut falls
    before the end of the data-end record and as whole (0) when only summary bytes were cut, and the
    report adds up (kept + discarded = size)."""
    path, expected = recording
    data = path.read_bytes()
    rng = random.Random(20261213)
    offsets = sorted(set(range(100)) | set(rng.sample(range(100, len(data)), 150)))
    cut, out = tmp_path / "cut.mcap", tmp_path / "out.mcap"
    first_metadata_end = 8 + 9 + int.from_bytes(data[9:17], "little")  # header record end
    first_metadata_end += 9 + int.from_bytes(data[first_metadata_end + 1:first_metadata_end + 9], "little")
    summary_start = int.from_bytes(data[-8 - 20:-8 - 12], "little")  # the footer's; DataEnd ends there
    previous = 0
    for off in offsets:
        cut.write_bytes(data[:off])
        if off < first_metadata_end:
            with pytest.raises(RecoverError, match="not an MCAP file|nothing readable"):
                recover(cut, out, force=True)
            assert not out.exists()
            continue
        report = recover(cut, out, force=True)
        got = messages(out)
        assert got == expected[: len(got)], off
        assert report.messages_recovered == len(got) >= previous, off  # more bytes never recover less
        previous = len(got)
        assert report.bytes_kept + report.bytes_discarded == off
        assert not report.complete and report.bytes_kept <= off
        assert report.lost == (off < summary_start) and report.exit_status == (3 if off < summary_start else 0)
        assert_valid_indexed(out, len(got))
        out.unlink()
    assert previous > len(expected) * 0.9  # near the end nearly everything comes back


def test_recover_of_corrupted_bytes_never_crashes(tmp_path, recording):
    """Random byte corruption inside a recording (after the header) yields a clear stop reason and a
    valid output file with the messages before the damage, never an exception."""
    path, expected = recording
    data = bytearray(path.read_bytes())
    rng = random.Random(7)
    out = tmp_path / "out.mcap"
    for _ in range(40):
        bad = bytearray(data)
        pos = rng.randrange(200, len(data) - 200)
        for k in range(rng.choice([1, 4, 16])):
            bad[pos + k] ^= rng.randrange(1, 256)
        cut = tmp_path / "bad.mcap"
        cut.write_bytes(bytes(bad))
        report = recover(cut, out, force=True)
        got = messages(out)
        assert report.messages_recovered == len(got)
        assert_valid_indexed(out, len(got))
        assert all(g in expected for g in got[:10])


def test_tolerant_reader_reports_where_it_stopped(recording, tmp_path):
    """read_messages_tolerant yields the readable messages of a torn file with their schemas and
    channels, and says why it stopped (torn record at an offset) and how many bytes it gave up."""
    path, expected = recording
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    reader = read_messages_tolerant(cut)
    got = [(c.topic, m.log_time, bytes(m.data)) for _, c, m in reader]
    assert got and got == expected[: len(got)]
    assert reader.error and "torn" in reader.error and not reader.complete
    assert reader.bytes_discarded == len(data) // 2 - reader.good_offset > 0
    full = TolerantReader(path)
    assert sum(1 for _ in full) == len(expected) and full.complete and full.error is None


def test_recover_refuses_non_mcap_missing_file_and_existing_output(tmp_path, recording):
    """recover raises RecoverError with a specific message for a missing file, a file that is not
    MCAP, and an output that exists (unless forced); the source is never modified."""
    with pytest.raises(RecoverError, match="no such file"):
        recover(tmp_path / "nope.mcap", tmp_path / "o.mcap")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"PK\x03\x04 definitely a zip")
    with pytest.raises(RecoverError, match="not an MCAP file"):
        recover(junk, tmp_path / "o.mcap")
    junk.write_bytes(b"")
    with pytest.raises(RecoverError, match="not an MCAP file .empty"):
        recover(junk, tmp_path / "o.mcap")
    assert not (tmp_path / "o.mcap").exists()
    path, _ = recording
    before = path.read_bytes()
    (tmp_path / "exists.mcap").write_bytes(b"keep")
    with pytest.raises(RecoverError, match="exists"):
        recover(path, tmp_path / "exists.mcap")
    assert (tmp_path / "exists.mcap").read_bytes() == b"keep"
    assert path.read_bytes() == before
    assert not list(tmp_path.glob(".*tmp*"))


def test_cli_default_output_in_place_and_errors(tmp_path, recording, capsys):
    """The recover subcommand writes FILE.recovered.mcap by default and prints the report; a file cut
    short exits 3 (recovered, something lost). --in-place puts the result in FILE's place and keeps
    the original bytes beside it as FILE-stem.original.mcap. A missing file exits 1 with a message."""
    path, expected = recording
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    assert cli([str(cut)], prog="armbridge recover") == 3
    out = capsys.readouterr().out
    assert "recovered" in out and "discarded" in out and "torn" in out and "CUT SHORT" in out
    recovered = tmp_path / "cut.recovered.mcap"
    n = len(messages(recovered))
    assert 0 < n < len(expected)
    assert cli([str(cut), "--in-place"], prog="armbridge recover") == 3
    assert "original kept as" in capsys.readouterr().out
    assert messages(cut) == messages(recovered)
    assert (tmp_path / "cut.original.mcap").read_bytes() == data[: len(data) // 2]
    assert_valid_indexed(cut, n)
    assert cli([str(path), "-o", str(tmp_path / "whole.mcap")], prog="armbridge recover") == 0
    assert "whole (nothing lost)" in capsys.readouterr().out
    assert cli([str(tmp_path / "missing.mcap")], prog="armbridge recover") == 1
    assert "no such file" in capsys.readouterr().err


def test_armbridge_recover_as_a_user_runs_it(tmp_path, recording):
    """The installed `armbridge recover FILE -o OUT` command recovers a truncated file and exits 3 (cut
    short: recovered, the end lost), with the summary on stdout."""
    path, _ = recording
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:5000])
    exe = Path(sys.executable).with_name("armbridge")
    if not exe.exists():
        pytest.skip("armbridge entry point not installed in this venv")
    res = subprocess.run([str(exe), "recover", str(cut), "-o", str(tmp_path / "o.mcap")], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 3, res.stderr
    assert "recovered" in res.stdout and "CUT SHORT" in res.stdout
    assert_valid_indexed(tmp_path / "o.mcap", len(messages(tmp_path / "o.mcap")))


CHILD = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from armbridge.recorder import RecorderConfig, ThreadRecorder
    out_dir, side = Path(sys.argv[1]), open(sys.argv[2], "w")
    rec = ThreadRecorder(RecorderConfig(out_dir=out_dir, prefix="crash", min_free_bytes=0),
                         {"armbridge": {"version": "test"}}).start()
    print("ready", flush=True)
    i = 0
    next_t = time.monotonic()
    while True:
        t = time.time_ns()
        rec.write_raw("arm", "rx", b"\\xfd" + i.to_bytes(4, "little"), t)
        rec.write("/bridge/timing", t, {"state_seq": i, "rx_ns": t, "tx_ns": t, "latency_ns": 0, "late": False})
        side.write(f"{i} {t}\\n")
        side.flush()
        i += 1
        next_t += 0.001
        time.sleep(max(0.0, next_t - time.monotonic()))
""")


def test_sigkill_mid_recording_loses_at_most_the_last_second(tmp_path):
    """A real process recording at ~1 kHz is SIGKILLed after ~3 s; `recover` makes a valid, indexed
    file that holds every message the process logged more than 1 s before the kill (the child's side
    file lists what it wrote and when)."""
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    side = tmp_path / "written.txt"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path / "logs"), str(side)],
                            stdout=subprocess.PIPE, env=env, cwd=REPO)
    try:
        assert proc.stdout.readline().strip() == b"ready"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # ~3 s at 1 kHz, however slow the machine is
            time.sleep(0.1)
            if side.stat().st_size and side.read_bytes().count(b"\n") >= 3000:
                break
        t_kill = time.time_ns()
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    lines = [ln.split() for ln in side.read_text().splitlines() if ln.count(" ") == 1]
    written = {int(i): int(t) for i, t in lines}
    must_have = {i for i, t in written.items() if t < t_kill - 1_000_000_000}
    assert len(must_have) > 1000
    src = tmp_path / "logs" / "crash.mcap"
    report = recover(src, tmp_path / "recovered.mcap")
    assert not report.complete
    got = messages(tmp_path / "recovered.mcap")
    raw_seqs = {int.from_bytes(d[1:5], "little") for topic, _, d in got if topic == "/mavlink/rx/arm"}
    timing_seqs = {json.loads(d)["state_seq"] for topic, _, d in got if topic == topics.BRIDGE_TIMING}
    assert must_have <= raw_seqs, f"missing {sorted(must_have - raw_seqs)[:10]}"
    assert must_have <= timing_seqs
    assert raw_seqs <= set(written)  # nothing invented
    assert_valid_indexed(tmp_path / "recovered.mcap", report.messages_recovered)
    with open(tmp_path / "recovered.mcap", "rb") as fh:
        assert [m.name for m in SeekingReader(fh).iter_metadata()][0] == "armbridge"
