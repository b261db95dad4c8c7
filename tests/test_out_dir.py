"""A recording folder that cannot hold recordings is refused before anything starts: one clear line and
exit status 2 from `armbridge run` and `armbridge demo` (real processes), a specific OutDirError from
`check_out_dir` and from both recorders' own start (the folder may vanish after the CLI checked it)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

import armbridge
from armbridge.recorder import ProcessRecorder, RecorderConfig, RecorderError, ThreadRecorder, writer
from tests.e2e import tmpfs

REPO = Path(armbridge.__file__).resolve().parents[1]  # the tree under test, even from a copy of this file


@pytest.fixture
def read_only_mount(tmp_path):
    """A real read-only filesystem (a tmpfs mounted ro); skipped where mounting is not allowed."""
    with tmpfs(tmp_path / "ro", "ro,size=1m") as mnt:
        yield mnt


def _not_writable(tmp_path: Path) -> Path:
    """A directory this process cannot create files in: mode 0555 (root ignores modes: sysfs then)."""
    if os.geteuid() != 0:
        d = tmp_path / "ro555"
        d.mkdir(mode=0o555)
        return d
    if not Path("/sys/kernel").is_dir():
        pytest.skip("root, and no /sys/kernel to stand for a folder it cannot write")
    return Path("/sys/kernel")


def _cases(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    afile = tmp_path / "afile"
    afile.write_text("not a folder")
    return {
        "under-a-file": (afile / "logs", "not a directory (" + str(afile) + " is a file)"),
        "a-file": (afile, "not a directory (it is a file)"),
        "under-proc": (Path("/proc/armbridge-logs"), "cannot create"),
        "proc": (Path("/proc"), "not writable"),
    }


def _run(cmd: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", "armbridge.cli", *cmd], capture_output=True, text=True,
                          timeout=120, env=env, cwd=cwd)


def _assert_refused(res: subprocess.CompletedProcess, prog: str, path: Path, reason: str) -> None:
    lines = res.stderr.strip().splitlines()
    assert "Traceback" not in res.stderr, res.stderr
    assert res.returncode == 2, res.stderr
    # `run` names the key the folder came from (--out or [recording] dir), as every config error does
    heads = [f"armbridge {prog}: recording folder ", f"armbridge {prog}: --out: recording folder "]
    assert len(lines) == 1 and any(lines[0].startswith(f"{h}{path}: {reason}") for h in heads), lines


@pytest.mark.parametrize("case", ["under-a-file", pytest.param("a-file", marks=pytest.mark.slow),
                                  pytest.param("under-proc", marks=pytest.mark.slow), "proc",
                                  pytest.param("not-writable", marks=pytest.mark.slow)])
def test_run_refuses_a_bad_recording_folder_in_one_line(tmp_path, case):
    """`armbridge run --out X` with X under a regular file, a file, under /proc, /proc, or a folder it
    cannot write: exit 2, one line naming the folder and the reason, no traceback, no link opened
    (its log line would be a second line)."""
    cases = _cases(tmp_path)
    cases["not-writable"] = (_not_writable(tmp_path), "not writable")
    path, reason = cases[case]
    res = _run(["run", "--link", "udp://127.0.0.1:9", "--duration", "1", "--out", str(path)], tmp_path)
    _assert_refused(res, "run", path, reason)
    # --check-config makes the very same check (one validation: armbridge.config.validate_for_run)
    res = _run(["run", "--link", "udp://127.0.0.1:9", "--check-config", "--out", str(path)], tmp_path)
    _assert_refused(res, "run", path, reason)


def test_run_refuses_a_read_only_filesystem(tmp_path, read_only_mount):
    """A folder on a read-only filesystem, existing or to be created: "read-only filesystem"."""
    for path in (read_only_mount, read_only_mount / "logs"):
        res = _run(["run", "--link", "udp://127.0.0.1:9", "--duration", "1", "--out", str(path)], tmp_path)
        _assert_refused(res, "run", path, "read-only filesystem")


def test_run_with_no_record_does_not_check_the_folder(tmp_path):
    """--no-record records nothing, so a bad --out is no reason to refuse (the run goes ahead)."""
    afile = tmp_path / "afile"
    afile.write_text("x")
    res = _run(["run", "--link", "udp://127.0.0.1:9", "--duration", "0.3", "--no-record", "--out", str(afile),
                "--log-level", "error"], tmp_path)
    assert res.returncode == 0, res.stderr
    assert "recording folder" not in res.stderr


@pytest.mark.parametrize("case", ["under-a-file", "a-file", "proc"])
def test_demo_refuses_a_bad_recording_folder_before_starting_the_simulator(tmp_path, case):
    """`armbridge demo --out X` with a bad X: exit 2, one line with the reason, no traceback, and the
    simulator is never started."""
    path, reason = _cases(tmp_path)[case]
    res = _run(["demo", "--duration", "1", "--out", str(path)], tmp_path)
    _assert_refused(res, "demo", path, reason)
    assert "starting the simulator" not in res.stdout


def test_demo_refuses_a_read_only_filesystem(tmp_path, read_only_mount):
    res = _run(["demo", "--duration", "1", "--out", str(read_only_mount / "logs")], tmp_path)
    _assert_refused(res, "demo", read_only_mount / "logs", "read-only filesystem")


def test_check_out_dir_creates_missing_folders_and_names_each_reason(tmp_path, monkeypatch):
    """check_out_dir creates nested missing folders and returns the path; each refusal is an OutDirError
    (a RecorderError) with its reason; no probe file is left behind."""
    from armbridge.recorder import OutDirError, check_out_dir
    made = check_out_dir(tmp_path / "a" / "b" / "logs")
    assert made == tmp_path / "a" / "b" / "logs" and made.is_dir() and list(made.iterdir()) == []
    (tmp_path / "f").write_text("x")
    with pytest.raises(OutDirError) as info:
        check_out_dir(tmp_path / "f" / "deeper" / "logs")
    assert info.value.reason == "not a directory" and f"{tmp_path / 'f'} is a file" in str(info.value)
    assert isinstance(info.value, RecorderError)
    with pytest.raises(OutDirError, match="too little free space"):
        check_out_dir(tmp_path, min_free_bytes=1 << 62)

    real = os.statvfs

    def read_only(path):  # a filesystem mounted read-only, as statvfs reports it
        st = real(path)
        return os.statvfs_result((st.f_bsize, st.f_frsize, st.f_blocks, st.f_bfree, st.f_bavail, st.f_files,
                                  st.f_ffree, st.f_favail, st.f_flag | os.ST_RDONLY, st.f_namemax))
    monkeypatch.setattr(writer, "statvfs", read_only)
    with pytest.raises(OutDirError) as info:
        check_out_dir(tmp_path)
    assert info.value.reason == "read-only filesystem"


@pytest.mark.parametrize("kind", ["thread", "process"])
def test_recorder_start_still_refuses_a_folder_that_went_bad(tmp_path, kind):
    """The CLI checked the folder, then it was replaced by a file: the recorder's own start raises
    OutDirError (a RecorderError, which the daemon turns into a FAULT), and records nothing."""
    from armbridge.recorder import OutDirError, check_out_dir
    out = tmp_path / "logs"
    check_out_dir(out)
    out.rmdir()
    out.write_text("now a file")
    cls = ThreadRecorder if kind == "thread" else ProcessRecorder
    rec = cls(RecorderConfig(out_dir=out, prefix="x", min_free_bytes=0), {"armbridge": {"version": "t"}})
    with pytest.raises(OutDirError, match="not a directory"):
        rec.start()
    rec.close()
    assert out.read_text() == "now a file"


def test_an_empty_recording_folder_in_the_config_is_refused_in_one_line(tmp_path):
    """`[recording] dir = ""` would record into whatever directory the daemon was started from: exit 2,
    one line naming the file, the table and what to write instead. (Base: `--check-config` said OK.)"""
    cfg = tmp_path / "rig.toml"
    cfg.write_text('[links]\narm = "udp://127.0.0.1:9"\n[recording]\ndir = ""\n')
    res = _run(["run", "--config", str(cfg), "--check-config"], tmp_path)
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
    assert res.stderr.strip().splitlines() == [
        f'armbridge run: {cfg}: [recording]: dir is empty: name the recordings folder (e.g. "logs", '
        f'"/var/lib/armbridge/logs")']
    assert not any(tmp_path.glob("*.mcap"))
