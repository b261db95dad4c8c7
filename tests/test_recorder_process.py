"""The process-backed recorder: a real child process, real pipes, real MCAP files read back with the
reference `mcap` readers."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import NonSeekingReader, SeekingReader

from bridge import topics
from bridge.recorder import DiskFullError, RecorderConfig, RecorderError
from bridge.recorder_process import ProcessRecorder
from bridge.recover import TolerantReader, recover

from test_recorder import ATTACHMENTS, METADATA, read_attachments, read_messages, read_metadata, sample_messages
from tests.e2e import tmpfs

REPO = Path(__file__).resolve().parents[1]


def make(tmp_path: Path, **kw) -> ProcessRecorder:
    on_error = kw.pop("on_error", None)
    out = kw.pop("out_dir", tmp_path / "logs")
    cfg = RecorderConfig(out_dir=out, prefix=kw.pop("prefix", "session"), min_free_bytes=kw.pop("min_free_bytes", 0),
                         **kw)
    return ProcessRecorder(cfg, metadata=METADATA, attachments=ATTACHMENTS, on_error=on_error)


def wait_for(cond, timeout: float = 30.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def timing(i: int) -> dict:
    return {"state_seq": i, "rx_ns": i, "tx_ns": i + 1, "latency_ns": 1, "late": False}


# ---- content and order -----------------------------------------------------------------------------
@pytest.mark.parametrize("reader_cls", [SeekingReader, NonSeekingReader])
def test_every_message_arrives_in_order_with_exact_content(tmp_path, reader_cls):
    """Typed topics and raw frames written from the caller all reach the file written by the child
    process, in the order written, with exact bytes / equal JSON, schemas, metadata and attachments; the
    stats agree (enqueued == written, nothing dropped) and the child has exited after close()."""
    rec = make(tmp_path).start()
    assert rec.pid != os.getpid() and alive(rec.pid)
    msgs = sample_messages()
    expect = []
    t = 1_700_000_000_000_000_000
    for i in range(3000):
        raw = bytes([0xFD, i % 251]) + i.to_bytes(4, "little")
        rec.write_raw("arm", "rx" if i % 2 else "tx", raw, t + 10 * i)
        expect.append(((topics.MAVLINK_RX_PREFIX if i % 2 else topics.MAVLINK_TX_PREFIX) + "arm", t + 10 * i, raw))
        topic = list(msgs)[i % len(msgs)]
        rec.write(topic, t + 10 * i + 1, msgs[topic], publish_time_ns=t + 10 * i + 2)
        expect.append((topic, t + 10 * i + 1, topics.encode(msgs[topic])))
        if i % 7 == 0:
            rec.flush()
    rec.close()
    assert not alive(rec.pid)
    st = rec.stats
    assert (st.enqueued, st.written, st.dropped, st.rejected, st.error) == (6000, 6000, 0, 0, None)
    assert st.current_file is None and st.files == rec.paths == [tmp_path / "logs" / "session.mcap"]
    got = read_messages(rec.paths[0], reader_cls)
    assert [(c.topic, m.log_time, m.data) for _, c, m in got] == expect
    assert all(m.publish_time == m.log_time + 1 for _, c, m in got if not c.topic.startswith("/mavlink"))
    for _, c, m in got:
        if c.topic in topics.SCHEMAS:
            assert c.message_encoding == "json" and json.loads(m.data) == json.loads(topics.encode(msgs[c.topic]))
    assert read_metadata(rec.paths[0], reader_cls)["armbridge"] == METADATA["armbridge"]
    assert read_attachments(rec.paths[0], reader_cls) == {k: (v[0], v[1]) for k, v in ATTACHMENTS.items()}


def test_caller_errors_raise_or_are_counted_rejections(tmp_path, caplog):
    """An unknown topic or direction raises in the caller; an unencodable message or a timestamp outside
    [0, 2**64) ns is a counted, logged rejection and the recording goes on."""
    rec = make(tmp_path).start()
    with pytest.raises(ValueError, match="unknown topic"):
        rec.write("/nope", 1, {})
    with pytest.raises(ValueError, match="direction"):
        rec.write_raw("arm", "up", b"x", 1)
    with pytest.raises(TypeError):
        rec.write_raw("arm", "rx", "text", 1)
    assert rec.write(topics.BRIDGE_TIMING, 1, {"bad": object()}) is False
    assert rec.write(topics.BRIDGE_TIMING, -5, timing(1)) is False
    assert rec.write_raw("arm", "rx", b"\xfd", 2**64) is False
    assert rec.write(topics.BRIDGE_TIMING, 7, timing(7)) is True
    rec.close()
    st = rec.stats
    assert (st.rejected, st.dropped, st.written) == (3, 3, 1)
    assert "cannot record" in caplog.text
    assert [m.log_time for _, _, m in read_messages(rec.paths[0])] == [7]


def test_rotate_splits_in_write_order_with_metadata_in_each_part(tmp_path):
    """rotate() finishes the part at exactly the point in the write order where it was called; both
    parts are complete indexed files with the metadata and attachments."""
    rec = make(tmp_path).start()
    for i in range(100):
        rec.write(topics.BRIDGE_TIMING, i, timing(i))
    rec.rotate()
    for i in range(100, 150):
        rec.write(topics.BRIDGE_TIMING, i, timing(i))
    rec.close()
    assert len(rec.paths) == 2
    assert [m.log_time for _, _, m in read_messages(rec.paths[0])] == list(range(100))
    assert [m.log_time for _, _, m in read_messages(rec.paths[1])] == list(range(100, 150))
    for p in rec.paths:
        assert "geometry" in read_metadata(p) and "config.toml" in read_attachments(p)


def test_close_is_idempotent_and_later_writes_are_dropped(tmp_path):
    """close() can be called twice; writes before start() and after close() return False and count."""
    rec = make(tmp_path)
    assert rec.write(topics.BRIDGE_TIMING, 1, timing(1)) is False
    rec.start()
    rec.write(topics.BRIDGE_TIMING, 2, timing(2))
    rec.close()
    rec.close()
    assert rec.write(topics.BRIDGE_TIMING, 3, timing(3)) is False
    assert rec.write_raw("arm", "rx", b"x", 4) is False
    assert (rec.stats.written, rec.stats.dropped) == (1, 3)


def test_start_errors_raise_in_the_caller_and_leave_no_process(tmp_path):
    """An existing file or too little free space is a RecorderError / DiskFullError from start(), and
    the child process is gone afterwards."""
    (tmp_path / "logs").mkdir()
    (tmp_path / "logs" / "session.mcap").write_bytes(b"keep me")
    rec = make(tmp_path)
    with pytest.raises(RecorderError, match="exists"):
        rec.start()
    assert (tmp_path / "logs" / "session.mcap").read_bytes() == b"keep me"
    assert rec._proc.poll() is not None
    rec2 = make(tmp_path, prefix="other", min_free_bytes=2**62)
    with pytest.raises(DiskFullError, match="min_free_bytes"):
        rec2.start()
    assert rec2._proc.poll() is not None


# ---- back-pressure -----------------------------------------------------------------------------------
def test_full_pipe_means_counted_drops_never_a_blocked_caller(tmp_path, caplog):
    """With the child stopped (SIGSTOP) the pipe fills: write() keeps returning at once, False once the
    backlog reaches queue_size; the backlog and every drop are logged, drops counted, queue_high_water
    shows the backlog,
    and after SIGCONT exactly the accepted messages are in the file, in order."""
    rec = make(tmp_path, queue_size=10_000).start()
    os.kill(rec.pid, signal.SIGSTOP)
    try:
        payload = os.urandom(300)
        results = []
        slowest = 0.0
        for i in range(40_000):  # ~13 MB: far more than the pipe and the backlog limit
            t0 = time.perf_counter()
            results.append(rec.write_raw("arm", "rx", payload, i))
            rec.flush()
            slowest = max(slowest, time.perf_counter() - t0)
        assert slowest < 0.5, f"a write blocked for {slowest:.3f} s"  # generous: a non-blocking call
    finally:
        os.kill(rec.pid, signal.SIGCONT)
    accepted = [i for i, ok in enumerate(results) if ok]
    assert 9000 < len(accepted) < 10_300 and results[-1] is False
    assert rec.stats.dropped == results.count(False)
    assert 9000 < rec.stats.queue_high_water < 10_300
    rec.close()
    assert "recorder dropped" in caplog.text and "messages behind" in caplog.text
    st = rec.stats
    assert st.written == len(accepted) and st.dropped == 40_000 - len(accepted)
    assert [m.log_time for _, _, m in read_messages(rec.paths[0])] == accepted


# ---- failures ----------------------------------------------------------------------------------------
def test_signals_to_the_child_do_not_cut_the_recording(tmp_path):
    """SIGINT, SIGTERM and SIGHUP (a Ctrl-C or a systemd stop aimed at the process group) are ignored by
    the recorder process: only the parent's close() ends the file, which holds every message."""
    rec = make(tmp_path).start()
    for i in range(50):
        rec.write(topics.BRIDGE_TIMING, i, timing(i))
    rec.flush()
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        os.kill(rec.pid, sig)
    time.sleep(0.3)
    assert alive(rec.pid) and rec.error is None
    for i in range(50, 100):
        rec.write(topics.BRIDGE_TIMING, i, timing(i))
    rec.close()
    assert [m.log_time for _, _, m in read_messages(rec.paths[0])] == list(range(100))


PARENT = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from bridge.recorder import RecorderConfig
    from bridge.recorder_process import ProcessRecorder
    rec = ProcessRecorder(RecorderConfig(out_dir=Path(sys.argv[1]), prefix="killed", min_free_bytes=0),
                          {"m": {"k": "v"}}).start()
    for i in range(5000):
        rec.write_raw("arm", "rx", i.to_bytes(4, "little"), i)
        if i % 100 == 0:
            rec.flush()
    rec.flush()
    print(rec.pid, flush=True)
    time.sleep(60)
""")


def test_parent_sigkilled_leaves_a_finished_valid_file(tmp_path):
    """When the parent is SIGKILLed the child sees end of file, writes everything it received, finishes
    the file (summary and index: the seeking reader needs no recovery) and exits: no orphan."""
    p = subprocess.Popen([sys.executable, "-c", PARENT, str(tmp_path)], cwd=REPO, stdout=subprocess.PIPE,
                         text=True)
    try:
        child = int(p.stdout.readline())
        p.send_signal(signal.SIGKILL)
        p.wait(30)
    finally:
        if p.poll() is None:
            p.kill()
    assert wait_for(lambda: not alive(child), 30), "the recorder process outlived its parent"
    path = tmp_path / "killed.mcap"
    with open(path, "rb") as fh:
        summary = SeekingReader(fh).get_summary()
    assert summary is not None and summary.statistics.message_count == 5000
    assert [m.log_time for _, _, m in read_messages(path)] == list(range(5000))


def test_child_killed_reports_an_error_and_keeps_what_was_written(tmp_path):
    """kill -9 of the recorder process: the parent sets `error`, calls on_error once, drops later writes
    without blocking, and the file keeps every message written before the kill (recoverable)."""
    errors = []
    rec = make(tmp_path, on_error=errors.append, chunk_seconds=0.1).start()
    for i in range(2000):
        rec.write(topics.BRIDGE_TIMING, i, timing(i))
    rec.flush()
    assert wait_for(lambda: rec.stats.written == 2000)
    os.kill(rec.pid, signal.SIGKILL)
    assert wait_for(lambda: errors)
    assert len(errors) == 1 and isinstance(rec.error, RecorderError) and "died" in str(rec.error)
    assert "signal 9" in rec.stats.error
    assert rec.write(topics.BRIDGE_TIMING, 5000, timing(5000)) is False
    rec.close(timeout=10)
    assert len(errors) == 1
    report = recover(rec.paths[0], tmp_path / "fixed.mcap")
    assert report.messages_recovered == 2000
    assert [m.log_time for _, _, m in read_messages(tmp_path / "fixed.mcap")] == list(range(2000))


@pytest.fixture
def tiny_tmpfs(tmp_path):
    with tmpfs(tmp_path / "tiny", "size=1m") as mnt:
        yield mnt


def test_disk_full_in_the_child_calls_on_error_in_the_parent(tmp_path, tiny_tmpfs):
    """A real 1 MiB tmpfs fills up under the child: the parent gets DiskFullError through on_error (once)
    and `error`, later writes are dropped, and the file is readable up to the last complete chunk."""
    errors = []
    rec = make(tmp_path, out_dir=tiny_tmpfs, prefix="full", chunk_bytes=64_000, on_error=errors.append).start()
    i = refused = 0
    while rec.error is None and i < 100_000:
        refused += not rec.write_raw("arm", "rx", os.urandom(200), i)  # the error may land mid-loop
        i += 1
        if i % 500 == 0:
            rec.flush()
            time.sleep(0.005)
    assert wait_for(lambda: rec.error is not None)
    rec.close()
    assert isinstance(rec.error, DiskFullError) and len(errors) == 1 and errors[0] is rec.error
    assert rec.write_raw("arm", "rx", b"x", 0) is False
    written = rec.stats.written
    assert written > 1000 and rec.stats.dropped == rec.stats.enqueued - written + refused + 1
    assert [m.log_time for _, _, m in TolerantReader(rec.paths[0])] == list(range(written))


def test_daemon_faults_when_the_disk_fills(tmp_path, tiny_tmpfs):
    """The daemon recording through the process recorder onto a full disk brings the arm to a safe stop:
    a FAULT whose reason names the recording failure, and a readable recording."""
    from bridge.config import from_mapping
    from bridge.daemon import Daemon
    from bridge.demo import SimulatorProcess

    cfg = from_mapping({"daemon": {"stale_state_s": 1.0, "stale_transducer_s": 1.0},
                        "synergy": {"mapping": {"max_age_s": 1.0}}, "recording": {"min_free_bytes": 0}})
    with SimulatorProcess(scenario="reach", rate_hz=1000, baud=2000000, seed=1) as sim:
        d = Daemon(cfg, [sim.device], out_dir=tiny_tmpfs, prefix="d")

        def stop_after_the_failure():
            if wait_for(lambda: d._recorder_failed, 60):
                time.sleep(1.0)
            d.stop()

        threading.Thread(target=stop_after_the_failure, daemon=True).start()
        s = d.run(duration_s=90)
    assert any("recording failed" in f for f in s.faults), s.faults
    assert s.recorder_error and "DiskFullError" in s.recorder_error
    assert len(list(TolerantReader(tiny_tmpfs / "d.mcap"))) > 1000


@pytest.mark.parametrize("priority, policy", [("idle", os.SCHED_IDLE), ("batch", os.SCHED_BATCH)])
def test_the_recorder_process_runs_at_the_configured_cpu_priority(tmp_path, priority, policy):
    """process_priority "idle" puts the child under SCHED_IDLE (the control loop always wins the CPU),
    "batch" under SCHED_BATCH at nice 10; the control process keeps its own policy."""
    rec = make(tmp_path, process_priority=priority).start()
    try:
        assert os.sched_getscheduler(rec.pid) == policy
        assert os.sched_getscheduler(0) == os.SCHED_OTHER
        if priority == "batch":
            assert os.getpriority(os.PRIO_PROCESS, rec.pid) == os.getpriority(os.PRIO_PROCESS, 0) + 10
    finally:
        rec.close()
    with pytest.raises(ValueError, match="process_priority"):
        RecorderConfig(process_priority="realtime")


def test_the_child_runs_this_code_whatever_the_working_directory_holds(tmp_path, monkeypatch):
    """Started from a folder holding another `bridge` package (another checkout), the recorder process
    still imports this one and records."""
    decoy = tmp_path / "elsewhere"
    (decoy / "bridge").mkdir(parents=True)
    (decoy / "bridge" / "__init__.py").write_text("raise ImportError('the wrong checkout')\n")
    monkeypatch.chdir(decoy)
    rec = make(tmp_path).start()
    rec.write(topics.BRIDGE_TIMING, 1, timing(1))
    rec.close()
    assert rec.error is None and [m.log_time for _, _, m in read_messages(rec.paths[0])] == [1]
