"""armbridge view --save: a Rerun .rrd that the Rerun SDK loads, with the entities and values of the session."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from session_factory import A_M, L_M, SessionSpec, write_session

rr = pytest.importorskip("rerun")
ARMBRIDGE = str(Path(sys.executable).with_name("armbridge"))
SPEC = SessionSpec(idle=100, seg=(400, 300, 200, 300, 300), fault_ticks=200, late_ticks=(150,),
                   limited={"joint_velocity": (200, 260)})


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    d = tmp_path_factory.mktemp("view")
    mcap_path, rrd = d / "s.mcap", d / "s.rrd"
    write_session(mcap_path, SPEC)
    out = subprocess.run([ARMBRIDGE, "view", str(mcap_path), "--save", str(rrd)], capture_output=True,
                         text=True, timeout=180)
    assert out.returncode == 0, out.stderr
    return mcap_path, rrd, rr.chunk.RrdReader(rrd).stream().collect()


def test_rrd_has_arm_trail_arrows_and_time_series(saved):
    """The .rrd loads with the SDK and holds the 3D arm, wrist trail, arrows and the signal/joint/latency
    time series as the documented entity paths."""
    paths = set(saved[2].schema().entity_paths())
    expected = {"/arm/links", "/arm/wrist", "/arm/wrist_path", "/arm/velocity", "/arm/hand", "/signals/u1",
                "/signals/v_w", "/signals/phi", "/signals/theta", "/joints/gamma_e", "/setpoint/S1",
                "/timing/latency_us", "/synergy/scale", "/bridge/state"}
    assert expected <= paths, expected - paths


def _column(rrd, entity, component):
    """(times ns, values) of one component of one entity, over all chunks of the .rrd."""
    import pyarrow as pa
    times, values = [], []
    for c in rr.chunk.RrdReader(rrd).stream().to_chunks():
        if c.entity_path != entity:
            continue
        rb = c.to_record_batch()
        name = [n for n in rb.schema.names if n.endswith(component)][0]
        times += rb.column("time").cast(pa.int64()).to_pylist()
        values += rb.column(name).to_pylist()
    return times, values


def test_rrd_values_equal_the_recording(saved):
    """Latency per tick and the arm's wrist point equal the recording's values (FK of measured q)."""
    mcap_path, rrd, _ = saved
    timing, states = [], []
    with open(mcap_path, "rb") as fh:
        for _s, ch, m in make_reader(fh).iter_messages(topics=["/bridge/timing", "/arm/joint_state"]):
            (timing if ch.topic == "/bridge/timing" else states).append((m.log_time, json.loads(m.data)))
    times, lat = _column(rrd, "/timing/latency_us", "Scalars:scalars")
    got = {t: v[0] for t, v in zip(times, lat) if v is not None}
    assert len(got) == len(timing)
    for t, m in timing[:: len(timing) // 20]:
        assert got[t] == pytest.approx(m["latency_ns"] / 1e3)
    times, links = _column(rrd, "/arm/links", "LineStrips3D:strips")
    rows = [(t, v) for t, v in zip(times, links) if v is not None]
    assert 0 < len(rows) <= len(states) / 10  # decimated to ~50 Hz from 1 kHz
    by_t = {t: m for t, m in states}
    for t, strips in rows[:: max(1, len(rows) // 10)]:
        gs, bs, _al, ge, _gw = by_t[t]["position"]
        R = 2 * A_M + 2 * L_M * np.cos(ge / 2)
        rho = A_M + np.cos(bs) * R
        wrist = [np.cos(gs) * rho, np.sin(gs) * rho, -np.sin(bs) * R]
        pts = np.array(strips[0])
        assert pts.shape == (7, 3)
        np.testing.assert_allclose(pts[5], wrist, atol=1e-6)  # float32 in Rerun
        np.testing.assert_allclose(pts[0], [0, 0, 0], atol=1e-9)


def test_view_missing_file_exit_2(tmp_path):
    """A missing recording is a clear error with exit status 2."""
    out = subprocess.run([ARMBRIDGE, "view", str(tmp_path / "none.mcap"), "--save", str(tmp_path / "x.rrd")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "no such file" in out.stderr


@pytest.mark.parametrize("case", ["no viewer on PATH", "viewer but no display"])
def test_view_without_a_viewer_says_what_to_do_in_one_line(saved, tmp_path, case):
    """`armbridge view FILE` on a headless machine: one clear line naming --save and --serve, exit
    non-zero, promptly: no traceback, no gRPC timeout."""
    import os
    import shutil
    import time

    mcap_path = saved[0]
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    bindir = str(Path(sys.executable).parent)
    if case == "no viewer on PATH":
        env["PATH"] = "/usr/bin:/bin"
        if shutil.which("rerun", path=env["PATH"]):
            pytest.skip("a rerun executable is installed system-wide")
    else:
        if not Path(bindir, "rerun").exists():
            pytest.skip("rerun-sdk installed without its `rerun` executable")
        env["PATH"] = bindir + os.pathsep + env.get("PATH", "")
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-m", "armbridge.cli", "view", str(mcap_path)], capture_output=True,
                         text=True, timeout=60, env=env, cwd=tmp_path)
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 1, out.stderr
    assert len(lines) == 1 and "--save" in lines[0] and "--serve" in lines[0], out.stderr
    assert "Traceback" not in out.stderr and time.monotonic() - t0 < 20


def test_the_3d_is_decimated_on_device_time_from_either_form_of_recording():
    """The device time of both forms of joint-state columns (the time object, an older file's int ns);
    none when a state lacks it or it goes back (a reboot: the view then falls back to the host's clock)."""
    from armbridge.offline.view import _device_time_ns
    new = {"t_device.sec": np.array([1, 1, 2]), "t_device.nsec": np.array([0, 500_000_000, 0])}
    assert _device_time_ns(new).tolist() == [1_000_000_000, 1_500_000_000, 2_000_000_000]
    assert _device_time_ns({"t_device_ns": np.array([5, 6, 7])}).tolist() == [5, 6, 7]
    assert _device_time_ns({"t_device_ns": np.array([5, 7, 6])}) is None
    assert _device_time_ns({"t_device.sec": np.array([1.0, np.nan]), "t_device.nsec": np.array([0.0, np.nan])}) is None
    assert _device_time_ns({"position": np.zeros((2, 5))}) is None
