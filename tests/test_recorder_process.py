"""What only the process sink does: a real child process that outlives signals and its parent, reports
its own death, runs at its CPU priority and imports this tree. Real pipes, real MCAP files read back with
the reference `mcap` readers; what both sinks must do is tests/test_recorder_contract.py."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import SeekingReader

from armbridge import topics
from armbridge.recorder import ProcessRecorder, RecorderConfig, RecorderError
from armbridge.recorder.recover import TolerantReader, recover
from recorder_helpers import ATTACHMENTS, METADATA, alive, log_times, timing, wait_for
from tests.e2e import tmpfs

REPO = Path(__file__).resolve().parents[1]


def make(tmp_path: Path, **kw) -> ProcessRecorder:
    on_error = kw.pop("on_error", None)
    out = kw.pop("out_dir", tmp_path / "logs")
    cfg = RecorderConfig(out_dir=out, prefix=kw.pop("prefix", "session"), min_free_bytes=kw.pop("min_free_bytes", 0),
                         **kw)
    return ProcessRecorder(cfg, metadata=METADATA, attachments=ATTACHMENTS, on_error=on_error)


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
    assert log_times(rec.paths[0]) == list(range(100))


PARENT = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from armbridge.recorder import ProcessRecorder, RecorderConfig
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
    assert log_times(path) == list(range(5000))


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
    assert log_times(tmp_path / "fixed.mcap") == list(range(2000))


@pytest.fixture
def tiny_tmpfs(tmp_path):
    with tmpfs(tmp_path / "tiny", "size=1m") as mnt:
        yield mnt


def test_daemon_faults_when_the_disk_fills(tmp_path, tiny_tmpfs):
    """The daemon recording through the process recorder onto a full disk brings the arm to a safe stop:
    a FAULT whose reason names the recording failure, and a readable recording."""
    from armbridge.config import from_mapping
    from armbridge.daemon import Daemon
    from armbridge.demo import SimulatorProcess

    cfg = from_mapping({"daemon": {"stale_state_s": 1.0, "stale_transducer_s": 1.0},
                        "synergy": {"mapping": {"max_age_s": 1.0}}, "recording": {"min_free_bytes": 0}})
    with SimulatorProcess(scenario="reach", rate_hz=1000, baud=2000000, seed=1) as sim:
        d = Daemon(cfg, [sim.device], out_dir=tiny_tmpfs, prefix="d")

        def stop_after_the_failure():
            if wait_for(lambda: d.recorder.error, 60):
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
    assert rec.error is None and log_times(rec.paths[0]) == [1]
