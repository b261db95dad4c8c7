"""`armbridge sim` as a real process: the device line, a host talking to it, clean exit on signals."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from armbridge.drivers import armlink as al
from armbridge.firmware_sim.testhost import ScriptedHost

ARMBRIDGE = [sys.executable, "-m", "armbridge.cli"]
ROOT = Path(__file__).resolve().parents[1]


def _start(*args):
    p = subprocess.Popen([*ARMBRIDGE, "sim", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, cwd=ROOT)
    line = p.stdout.readline()
    if not line.startswith("device: "):
        p.kill()
        raise AssertionError(f"no device line: {line!r} / {p.stderr.read()}")
    return p, line[len("device: "):].strip()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_pty_lockstep_process(sig, tmp_path):
    """`armbridge sim --pty --link-path P --lockstep` prints one `device: P` line, streams once the host
    speaks, acks an enable, follows set-points, and exits 0 on SIGTERM/SIGINT removing the symlink."""
    link = str(tmp_path / "arm")
    p, dev = _start("--pty", "--link-path", link, "--lockstep", "--seed", "5", "--scenario", "reach")
    try:
        assert dev == link and os.path.islink(link)
        with ScriptedHost(dev) as host:
            host.heartbeat()
            host.enable(True)
            msgs = []
            s = host.run(200, answer=lambda s: [0, 0, 0, 0.2, 0, 0], on_msg=msgs.append, timeout=20)
            assert len(s) == 200
            assert [m.result for m in msgs if m.get_type() == "COMMAND_ACK"] == [al.MAV_RESULT_ACCEPTED]
            assert s[-1].position[3] > s[0].position[3]
            assert any(m.get_type() == "ARM_TRANSDUCER" and m.get_srcComponent() == 158 for m in msgs)
    finally:
        p.send_signal(sig)
        out, err = p.communicate(timeout=10)
    assert p.returncode == 0, err
    assert out == ""  # exactly one line in all, the device line read above
    assert not os.path.lexists(link)


def test_udp_process():
    """`armbridge sim --udp 0` announces udp://127.0.0.1:PORT and streams to the host that spoke, every
    state in order. (Unpaced: on a loaded machine a stalled simulator catches up in a burst, and a paced
    line would rightly drop what overflows its 50 ms queue; that is test_sim_link's subject, not this.)"""
    p, dev = _start("--udp", "0", "--baud", "0")
    try:
        assert dev.startswith("udp://127.0.0.1:")
        with ScriptedHost(dev) as host:
            host.heartbeat()
            s = host.run(50, timeout=10)
            seqs = [m.seq for m in s]
            assert len(s) == 50 and seqs == list(range(seqs[0], seqs[0] + 50)), seqs
    finally:
        p.terminate()
        p.communicate(timeout=10)
    assert p.returncode == 0


def test_tcp_process():
    """`armbridge sim --tcp 0` accepts a client and streams to it."""
    p, dev = _start("--tcp", "0", "--lockstep")
    try:
        assert dev.startswith("tcp://127.0.0.1:")
        with ScriptedHost(dev) as host:
            host.heartbeat()
            s = host.run(50, timeout=10)
            assert len(s) == 50
    finally:
        p.terminate()
        p.communicate(timeout=10)
    assert p.returncode == 0


@pytest.mark.parametrize("args,needle", [
    (["--scenario", "nope"], "unknown scenario"),
    (["--param", "NOPE=1"], "unknown parameter"),
    (["--param", "FLT_DROP=3"], "outside"),
    (["--scenario", "/nonexistent/x.csv"], "cannot read scenario file"),
    (["--pose", "1,2"], "expected 5 angles"),
])
def test_bad_options_exit_2_with_a_clear_message(args, needle):
    """Bad options end with exit status 2 and a specific message on stderr, no traceback."""
    r = subprocess.run([*ARMBRIDGE, "sim", *args], capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert r.returncode == 2
    assert needle in r.stderr and "Traceback" not in r.stderr
    assert r.stdout == ""
