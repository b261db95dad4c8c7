"""armbridge calibrate: a real process on a real PTY, against a scripted transducer board (real armlink
frames, a non-default neutral and full scale) and against the real `armbridge sim --scenario calibration`."""

from __future__ import annotations

import os
import select
import subprocess
import sys
import threading
import time
import tty
from pathlib import Path

import numpy as np
import pytest

from armbridge.calibrate import CalibrationError, calibrate_checked, updated_config_text
from armbridge.config import load_config
from armbridge.demo import SimulatorProcess
from armbridge.synergy import ChannelCalibration
from armbridge.drivers import armlink
from armbridge.firmware_sim.scenarios import calibration_scenario, get_scenario

ARMBRIDGE = [sys.executable, "-m", "armbridge.cli", "calibrate"]
REPO = Path(__file__).resolve().parents[1]
# short phases for the scripted board (the scenario leads calibrate's phases by 0.15 s of margin)
QUIET_S, EXC_S = 0.6, 1.0
NEUTRAL, FULL, SIGMA = 30000.0, 12000.0, 20.0


class ScriptedBoard(threading.Thread):
    """A transducer board (1, 158) on the master side of a PTY: raw = neutral + u·full + N(0, sigma),
    u from calibration_scenario; its clock starts when the host is first heard, as the simulator's."""

    def __init__(self, *, scale=(FULL, FULL, FULL, FULL), stuck=(), rate_hz=500.0, driver=None):
        super().__init__(daemon=True)
        self.master, slave = os.openpty()
        tty.setraw(self.master)
        tty.setraw(slave)
        self.path = os.ttyname(slave)
        self._slave = slave
        self.scale, self.stuck, self.period = scale, set(stuck), 1.0 / rate_hz
        self.scenario = calibration_scenario(QUIET_S + 0.15, EXC_S)
        self.driver = driver or (lambda t: list(self.scenario.at(t)[:3]) + [0.0])  # t (s) -> 4 u's
        self.stop = threading.Event()
        self.sent = 0

    def write(self, b):
        os.write(self.master, b)

    def run(self):
        mav = armlink.MAVLink(self, 1, 158)
        rng = np.random.default_rng(7)
        while not self.stop.is_set() and not select.select([self.master], [], [], 0.05)[0]:
            pass
        t0 = time.monotonic()
        while not self.stop.is_set():
            if select.select([self.master], [], [], 0)[0]:
                try:
                    os.read(self.master, 4096)  # the host's heartbeats
                except OSError:
                    return
            t = time.monotonic() - t0
            u = self.driver(t)
            raw = [int(np.clip(round(NEUTRAL + (0.0 if i in self.stuck else u[i]) * self.scale[i]
                                                     + rng.normal(0, SIGMA)), 0, 65535)) for i in range(4)]
            try:
                mav.send(armlink.MAVLink_arm_transducer_message(int(t * 1e6), raw, self.sent, 0, 0))
            except OSError:
                return
            self.sent += 1
            time.sleep(self.period)

    def close(self):
        self.stop.set()
        self.join(5)
        os.close(self.master)
        os.close(self._slave)


def run_calibrate(link: str, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    """`armbridge calibrate` as a child process (stdin not a TTY: the phases run on a timer)."""
    return subprocess.run(ARMBRIDGE + ["--link", link, "--quiet-s", str(QUIET_S), "--excursion-s", str(EXC_S),
                                       *args], stdin=subprocess.DEVNULL, capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


def calibrate_in_process(capsys, link: str, *args: str) -> subprocess.CompletedProcess:
    """The same command through armbridge.calibrate.cli in this process (saves the interpreter start-up;
    pytest's stdin is not a TTY, so the phases run on a timer)."""
    from armbridge.calibrate import cli
    rc = cli(["--link", link, "--quiet-s", str(QUIET_S), "--excursion-s", str(EXC_S), *args])
    out = capsys.readouterr()
    return subprocess.CompletedProcess([], rc, out.out, out.err)


@pytest.fixture
def board_factory():
    boards = []

    def make(**kw):
        b = ScriptedBoard(**kw)
        b.start()
        boards.append(b)
        return b

    yield make
    for b in boards:
        b.close()


def test_recovers_a_non_default_neutral_and_full_scale_and_writes_a_loadable_config(board_factory, tmp_path):
    """Against a board with raw = 30000 + u·12000 (noise sigma 20 counts), calibrate (no TTY: phases on
    a timer) finds neutral within 5 counts, full scale within 1 %, deadband = 4 sigma within 20 %, for
    u1..u3's channels 0..2; --out writes a config that load_config accepts with those values, the rest of
    the source file (comments, other keys, channel 3) unchanged."""
    board = board_factory()
    src = REPO / "bridge/configs/sim.toml"
    out = tmp_path / "cal.toml"
    r = run_calibrate(board.path, "--config", str(src), "--out", str(out))
    print(r.stdout)
    assert r.returncode == 0, r.stderr
    assert "Hold still: neutral" in r.stdout and "Move the u2 source (channel 1)" in r.stdout
    cfg = load_config(out)
    for ch in (0, 1, 2):
        c = cfg.synergy.mapping.channels()[ch]
        assert abs(c.neutral - NEUTRAL) < 5, (ch, c)
        assert abs(c.full_scale - FULL) < 0.01 * FULL, (ch, c)
        assert 0.8 * 4 * SIGMA < c.deadband < 1.2 * 4 * SIGMA, (ch, c)
        assert c.cutoff_hz == 8.0  # kept from the source file
    assert cfg.synergy.mapping.ch3 == ChannelCalibration()  # unmapped: untouched
    text = out.read_text()
    assert "# written by `armbridge calibrate`" in text and "# m, each shoulder phalanx" in text
    assert load_config(src).synergy.mapping.ch0.neutral == 32768.0  # --out leaves the source alone


def test_write_edits_in_place_and_keeps_a_backup(board_factory, tmp_path, capsys):
    """--write replaces the file's values in place, keeps the old file as FILE.bak byte for byte, and
    keeps the file's comments."""
    board = board_factory(scale=(8000.0, 12000.0, 12000.0, 0.0))
    cfg_path = tmp_path / "rig.toml"
    original = "# my rig\n[synergy.mapping]\nchannel_u1 = 0  # shoulder\n\n[synergy.mapping.ch0]\nneutral = 1.0  # old\n"
    cfg_path.write_text(original)
    r = calibrate_in_process(capsys, board.path, "--config", str(cfg_path), "--write", "--yes")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "rig.toml.bak").read_text() == original
    text = cfg_path.read_text()
    assert text.startswith("# my rig\n") and "# shoulder" in text and "# old" in text
    ch0 = load_config(cfg_path).synergy.mapping.ch0
    assert abs(ch0.neutral - NEUTRAL) < 5 and abs(ch0.full_scale - 8000.0) < 80


def test_a_channel_that_does_not_move_is_rejected_and_nothing_is_written(board_factory, tmp_path, capsys):
    """A mapped channel stuck at neutral: exit 1, the reason names the channel and 'not moving', the
    others are still shown, and no file is written."""
    board = board_factory(stuck=(1,))
    out = tmp_path / "x.toml"
    r = calibrate_in_process(capsys, board.path, "--out", str(out))
    assert r.returncode == 1
    assert "channel 1: not moving" in r.stderr and "nothing written" in r.stderr
    assert "REJECTED" in r.stdout and " ok" in r.stdout
    assert not out.exists()


def test_a_channel_railed_at_the_adc_limits_is_rejected(board_factory, tmp_path, capsys):
    """A channel whose excursion hits the rails (gain too high / broken wire): exit 1, 'saturated at the
    rails'."""
    board = board_factory(scale=(FULL, FULL, 60000.0, FULL))
    r = calibrate_in_process(capsys, board.path, "--out", str(tmp_path / "x.toml"))
    assert r.returncode == 1
    assert "channel 2: saturated at the rails" in r.stderr
    assert not (tmp_path / "x.toml").exists()


def test_no_samples_is_a_clear_error(tmp_path, capsys):
    """A link on which no transducer board speaks: exit 1 with 'no samples' after --wait-s."""
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    try:
        t0 = time.monotonic()
        r = calibrate_in_process(capsys, os.ttyname(slave), "--wait-s", "0.5", "--out", str(tmp_path / "x.toml"))
        assert r.returncode == 1 and "no samples" in r.stderr
        assert time.monotonic() - t0 < 30
    finally:
        os.close(master)
        os.close(slave)


def test_checks_name_each_bad_case():
    """calibrate_checked: no samples, too few, not moving, neutral outside the excursion, railed."""
    rng = np.random.default_rng(1)
    base = ChannelCalibration()
    quiet = 30000 + rng.normal(0, 10, 500)
    with pytest.raises(CalibrationError, match="no samples"):
        calibrate_checked(0, [], [], base)
    with pytest.raises(CalibrationError, match="only 3 samples"):
        calibrate_checked(0, quiet[:3], quiet, base)
    with pytest.raises(CalibrationError, match="not moving"):
        calibrate_checked(0, quiet, 30000 + rng.normal(0, 10, 500), base)
    with pytest.raises(CalibrationError, match="outside the excursion"):
        calibrate_checked(0, quiet, np.linspace(36000, 45000, 500), base)
    with pytest.raises(CalibrationError, match="saturated at the rails"):
        calibrate_checked(0, quiet, np.r_[np.linspace(20000, 40000, 400), np.full(100, 65535.0)], base)
    cal = calibrate_checked(0, quiet, np.linspace(20000, 40000, 500), base.__class__(gain=-2.0))
    assert abs(cal.neutral - 30000) < 3 and abs(cal.full_scale - 10000) < 150 and cal.gain == -2.0


def test_updated_config_creates_missing_tables():
    """An empty file gets [synergy.mapping.chN] tables that load back with the values."""
    import tomllib
    text = updated_config_text("", {2: ChannelCalibration(neutral=1000.0, deadband=5.0, full_scale=900.0)})
    assert tomllib.loads(text)["synergy"]["mapping"]["ch2"] == {"neutral": 1000.0, "deadband": 5.0,
                                                                 "full_scale": 900.0}


@pytest.mark.slow  # run by .ci/run's second step (pytest -m slow), not the default run
def test_against_the_simulator_calibration_scenario(tmp_path):
    """`armbridge sim --scenario calibration` + `armbridge calibrate --yes --out` with the default phase
    timings: neutral 32768 within 10 counts and full scale 16384 within 2 % on channels 0..2."""
    assert get_scenario("calibration").duration_s >= 3.5 + 3 * 4.0
    out = tmp_path / "sim-cal.toml"
    sim = SimulatorProcess(scenario="calibration", rate_hz=250.0, baud=921600, seed=3)
    try:
        r = subprocess.run(ARMBRIDGE + ["--link", sim.device, "--yes", "--out", str(out)],
                           stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=90, cwd=REPO)
    finally:
        sim.stop()
    print(r.stdout)
    assert r.returncode == 0, r.stderr
    m = load_config(out).synergy.mapping
    for ch in (0, 1, 2):
        c = m.channels()[ch]
        assert abs(c.neutral - 32768) < 10, (ch, c)
        assert abs(c.full_scale - 16384) < 0.02 * 16384, (ch, c)


@pytest.mark.slow  # run by .ci/run's second step (pytest -m slow): the default run's 10-minute budget
def test_interactive_waits_for_enter_and_discards_what_came_before(board_factory, tmp_path):
    """stdin a TTY: each phase starts only after Enter, and samples queued while the prompt waited are
    discarded. The board shows u = 0.5 on every channel until the first Enter (an operator who has not
    settled), then rest, then a sine on each channel only after that channel's Enter: neutral and full
    scale still come out right (a leak of the pre-prompt samples would shift neutral by ~6000 counts)."""
    phase = {"k": -1, "t0": 0.0}

    def driver(t):
        u = [0.5] * 4 if phase["k"] == -1 else [0.0] * 4
        if phase["k"] >= 0 and phase["k"] < 3:
            u[phase["k"]] = float(np.sin(2 * np.pi * (time.monotonic() - phase["t0"]) / 0.5))
        return u

    board = board_factory(driver=driver)
    out = tmp_path / "i.toml"
    master, slave = os.openpty()
    proc = subprocess.Popen(ARMBRIDGE + ["--link", board.path, "--quiet-s", str(QUIET_S), "--excursion-s",
                                         str(EXC_S), "--out", str(out)], stdin=slave, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, cwd=REPO)
    os.close(slave)
    seen = b""
    try:
        for k in range(-1, 3):  # -1: the neutral hold's prompt, 0..2: the channels'
            deadline = time.monotonic() + 60
            while seen.count(b"Press Enter") < k + 2:
                assert time.monotonic() < deadline, seen
                if select.select([proc.stdout], [], [], 0.2)[0]:
                    chunk = os.read(proc.stdout.fileno(), 4096)
                    assert chunk, seen
                    seen += chunk
            time.sleep(0.4)  # the operator reads the prompt; the board keeps streaming
            phase["t0"] = time.monotonic()
            phase["k"] = -2 if k == -1 else k  # -2: at rest for the hold; k: sweep channel k
            os.write(master, b"\n")
        rc = proc.wait(60)
        seen += proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
        os.close(master)
    assert rc == 0, proc.stderr.read().decode()
    m = load_config(out).synergy.mapping
    for ch in (0, 1, 2):
        c = m.channels()[ch]
        assert abs(c.neutral - NEUTRAL) < 5, (ch, c)
        assert abs(c.full_scale - FULL) < 0.01 * FULL, (ch, c)


def test_writing_through_a_symlinked_config_keeps_the_link_and_the_mode_and_never_follows_a_planted_backup(tmp_path):
    """The config a symlink (as /etc/armbridge/rig.toml often is): its target is rewritten with its own
    mode (0640) and the link stays a link; a symlink planted at rig.toml.bak is refused, not followed
    (the copy would have overwritten the file it points to). (Base: the link was replaced by a regular
    file of mode 0644, the target kept the old mapping, and the planted .bak's target was overwritten.)"""
    import os
    import stat

    from armbridge.calibrate import write_config

    real = tmp_path / "configs" / "rig-real.toml"
    real.parent.mkdir()
    real.write_text("old = 1\n")
    os.chmod(real, 0o640)
    link = tmp_path / "rig.toml"
    link.symlink_to(real)
    write_config(link, "new = 2\n", backup=True)
    assert link.is_symlink() and real.read_text() == "new = 2\n"
    assert stat.S_IMODE(real.stat().st_mode) == 0o640
    bak = real.with_name("rig-real.toml.bak")
    assert bak.read_text() == "old = 1\n" and stat.S_IMODE(bak.stat().st_mode) == 0o640
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    bak.unlink()
    bak.symlink_to(victim)
    with pytest.raises(OSError, match="not a regular file"):
        write_config(link, "newer = 3\n", backup=True)
    assert victim.read_text() == "keep me" and real.read_text() == "new = 2\n"
