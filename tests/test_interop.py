"""The log contract and the link held by tools we did not write, run as a user would run them (the test
extra installs them; a test whose tool is missing is skipped and says which):

- rerun's `rerun mcap check` on a daemon recording;
- the official Foxglove JSON Schema (bridge/schemas/, compared with the npm package @foxglove/schemas
  when node and npm are here) validating every foxglove.* message;
- DuckDB on `armbridge export --parquet`;
- pymavlink's `mavlogdump.py --dialect armlink` on a tlog of the daemon's traffic, after
  `armbridge dialect --install`;
- MAVProxy between the simulator and the daemon, as router and at once as ground station: `param show`
  and `param set` on the simulated controller with no target flags.

The recording is the session-wide `armbridge demo` run (tests/conftest.py), shared with
tests/test_daemon_e2e.py.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import struct
import subprocess
import sys
import tarfile
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from armbridge import topics
from tests.e2e import DaemonProcess, read_recording, recordings, wait_for, write_config
from tests.link_helpers import free_udp_port

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
ARMBRIDGE = [sys.executable, "-m", "armbridge.cli"]
#: the npm package whose jsonschema export the vendored file must equal (bridge/schemas/README.md)
FOXGLOVE_SCHEMAS_NPM = "@foxglove/schemas@2.1.0"


def _tool(name: str) -> str:
    path = BIN / name
    if path.exists():
        return str(path)
    found = shutil.which(name)
    if found is None:
        pytest.skip(f"{name} is not installed (pip install -e '.[test]')")
    return found


@pytest.fixture(scope="module")
def recording(demo_run) -> Path:
    return demo_run[1].path


# ---- MCAP: rerun ------------------------------------------------------------------------------------
def test_rerun_mcap_check_passes(recording):
    """`rerun mcap check` (the rerun-sdk's CLI) finds no structural or timeline issue."""
    rerun = _tool("rerun")
    out = subprocess.run([rerun, "mcap", "check", str(recording)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
    assert not re.search(r"\b(error|invalid|corrupt)\b", out.stdout + out.stderr, re.I), out.stdout + out.stderr


# ---- Foxglove: the official schema ------------------------------------------------------------------
def test_every_foxglove_message_validates_against_the_official_schema(demo_run):
    """/tf's schema in the file is the official document byte for byte, and every message validates
    against it (nested `required` lists included)."""
    jsonschema = pytest.importorskip("jsonschema", reason="jsonschema is in the test extra")
    rec = demo_run[1]
    fox = [t for t, name in rec.schemas.items() if name.startswith("foxglove.")]
    assert fox == [topics.TF]
    assert rec.schema_data[topics.TF] == topics.FRAME_TRANSFORMS_SCHEMA_PATH.read_bytes()
    official = json.loads(topics.FRAME_TRANSFORMS_SCHEMA_PATH.read_bytes())
    validator = jsonschema.validators.validator_for(official)(official)
    validator.check_schema(official)
    msgs = rec.topics[topics.TF]
    assert len(msgs) > 50
    for _, m in msgs:
        errs = list(validator.iter_errors(m))
        assert not errs, f"{errs[0].message} at {list(errs[0].absolute_path)}"
    # the nested required lists are what the shortened copy had dropped: they bite
    broken = json.loads(json.dumps(msgs[0][1]))
    del broken["transforms"][0]["rotation"]["w"]
    assert not validator.is_valid(broken)


def _official_validator(path: Path):
    jsonschema = pytest.importorskip("jsonschema", reason="jsonschema is in the test extra")
    official = json.loads(path.read_bytes())
    validator = jsonschema.validators.validator_for(official)(official)
    validator.check_schema(official)
    return validator


def _assert_valid(validator, m):
    errs = list(validator.iter_errors(m))
    assert not errs, f"{errs[0].message} at {list(errs[0].absolute_path)}"


def test_scene_update_validates_against_the_official_schema():
    """/scene's message (armbridge.publish.scene_update of the simulator's default Scene) validates against
    the vendored foxglove.SceneUpdate document, which is what the recorder stores as its schema; a missing
    required list (cylinders) or a cup outside the hand's frame is caught."""
    from armbridge import publish
    from armbridge.firmware_sim.scene import Scene

    assert topics.SCHEMAS[topics.SCENE].data == topics.SCENE_UPDATE_SCHEMA_PATH.read_bytes()
    assert topics.SCHEMAS[topics.SCENE].name == "foxglove.SceneUpdate"
    validator = _official_validator(topics.SCENE_UPDATE_SCHEMA_PATH)
    m = json.loads(topics.encode(publish.scene_update(Scene().to_dict(), 1_800_000_000_123_456_789)))
    _assert_valid(validator, m)
    by_id = {e["id"]: e for e in m["entities"]}
    assert set(by_id) == {"table", "mouth", "targets", "cup"}
    assert by_id["cup"]["frame_id"] == "hand" and by_id["cup"]["frame_locked"] and len(by_id["targets"]["spheres"]) == 2
    assert abs(by_id["table"]["cubes"][0]["pose"]["position"]["z"] + by_id["table"]["cubes"][0]["size"]["z"] / 2
               - Scene().table_top_z) < 1e-12
    broken = json.loads(json.dumps(m))
    del broken["entities"][3]["cylinders"]
    assert not validator.is_valid(broken)


@pytest.mark.slow
def test_feeding_on_the_mujoco_scene_records_the_scene_and_the_cup_tilt(tmp_path):
    """`armbridge evaluate --task feeding --plant mujoco --scene`'s trial: the recording has /scene (one
    foxglove.SceneUpdate, official schema, the mouth at the trial's target), /scene/cup valid against its
    schema with the tilt the trial's figures report (max within 0.5 deg: /scene/cup is at the /tf rate),
    and `armbridge view` sends the scene to Rerun."""
    from armbridge.evaluate.runner import TrialJob, run_trial
    from armbridge.offline.recording import load_session
    from armbridge.offline.view import build
    rr = pytest.importorskip("rerun")

    r = run_trial(TrialJob("feeding", "synergy", 0, 1000), tmp_path, plant="mujoco", scene=True)
    assert r["completed"] and not r["faults"], r
    rec = read_recording(Path(r["recording"][0]))
    assert rec.schema_data[topics.SCENE] == topics.SCENE_UPDATE_SCHEMA_PATH.read_bytes()
    scene_v = _official_validator(topics.SCENE_UPDATE_SCHEMA_PATH)
    (_, scene), = rec.topics[topics.SCENE]
    _assert_valid(scene_v, scene)
    mouth = [e for e in scene["entities"] if e["id"] == "mouth"][0]["spheres"][0]["pose"]["position"]
    spec = json.loads(rec.metadata["evaluation"]["trial"])
    assert [mouth[k] for k in "xyz"] == pytest.approx(spec["targets"][0]["position_m"])
    cup_v = _official_validator_from(topics.SCENE_CUP_SCHEMA)
    tilts = [m["tilt_deg"] for _, m in rec.topics[topics.SCENE_CUP]]
    for _, m in rec.topics[topics.SCENE_CUP]:
        _assert_valid(cup_v, m)
    assert len(tilts) > 20 and abs(max(tilts) - r["max_tilt_deg"]) < 0.5
    session = load_session(r["recording"], topics=(topics.JOINT_STATE,))
    stream = rr.RecordingStream("armbridge-test")
    stream.memory_recording()
    rows = build(session, stream)
    assert rows["scene/table"] == 1 and rows["scene/cup"] == rows["arm/links"] > 20


def _official_validator_from(schema: dict):
    jsonschema = pytest.importorskip("jsonschema", reason="jsonschema is in the test extra")
    return jsonschema.validators.validator_for(schema)(schema)


def _npm_foxglove_schema(cache: Path, name: str = "FrameTransforms") -> dict:
    """A schema (FrameTransforms) as the npm package exports it (node + npm pack, cached), or skip."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if not node or not npm:
        pytest.skip("node/npm not installed: cannot compare with the npm package @foxglove/schemas")
    pkg = cache / "package"
    if not (pkg / "dist" / "jsonschema" / "index.js").exists():
        cache.mkdir(parents=True, exist_ok=True)
        r = subprocess.run([npm, "pack", FOXGLOVE_SCHEMAS_NPM, "--silent"], capture_output=True, text=True,
                           timeout=120, cwd=cache)
        tgz = cache / r.stdout.strip().splitlines()[-1] if r.returncode == 0 and r.stdout.strip() else None
        if tgz is None or not tgz.exists():
            pytest.skip(f"npm pack {FOXGLOVE_SCHEMAS_NPM} failed (no registry?): {r.stderr.strip()[-300:]}")
        with tarfile.open(tgz) as t:
            t.extractall(cache, filter="data")
    r = subprocess.run([node, "-e", "process.stdout.write(JSON.stringify(require(process.argv[1])[process.argv[2]]))",
                        str(pkg / "dist" / "jsonschema" / "index.js"), name], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_vendored_schema_is_the_published_package():
    """bridge/schemas/foxglove.FrameTransforms.json and foxglove.SceneUpdate.json equal what
    @foxglove/schemas exports."""
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "armbridge-tests" / "foxglove-schemas"
    assert _npm_foxglove_schema(cache) == topics.FRAME_TRANSFORMS_SCHEMA
    assert _npm_foxglove_schema(cache, "SceneUpdate") == topics.SCENE_UPDATE_SCHEMA


# ---- Parquet: DuckDB --------------------------------------------------------------------------------
def test_duckdb_queries_the_parquet_export(demo_run, tmp_path):
    """`armbridge export --parquet` then DuckDB: the tick count, the mean latency and the absolute times
    (int64 ns, exact) equal the recording's."""
    duckdb = pytest.importorskip("duckdb", reason="duckdb is in the test extra")
    rec = demo_run[1]
    out = subprocess.run(ARMBRIDGE + ["export", str(rec.path), "--parquet", str(tmp_path / "pq")],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    timing = rec.topics[topics.BRIDGE_TIMING]
    glob = str(tmp_path / "pq" / "bridge.timing" / "*.parquet")
    con = duckdb.connect()
    n, mean_lat, first_rx, typ = con.execute(
        f"SELECT count(*), avg(latency_ns), min(rx_ns), typeof(min(rx_ns)) FROM '{glob}'").fetchone()
    assert n == len(timing)
    assert mean_lat == pytest.approx(sum(d["latency_ns"] for _, d in timing) / len(timing))
    assert typ == "BIGINT" and first_rx == min(topics.time_ns(d["t_rx"]) for _, d in timing)
    js = str(tmp_path / "pq" / "arm.joint_state" / "*.parquet")
    (gamma_e,) = con.execute(f"SELECT position[4] FROM '{js}' ORDER BY log_time_ns LIMIT 1").fetchone()
    assert gamma_e == pytest.approx(rec.topics[topics.JOINT_STATE][0][1]["position"][3])


# ---- MAVLink: pymavlink's tools with the dialect ---------------------------------------------------
def _pymavlink_copy(tmp: Path) -> Path:
    """A symlinked copy of the installed pymavlink (a fresh dialects/v20/ of its own), so installing the
    dialect in a test leaves the environment's pymavlink untouched. Returns the folder to put on
    PYTHONPATH."""
    import pymavlink

    real = Path(pymavlink.__file__).parent
    root = tmp / "site"
    dst = root / "pymavlink"

    def mirror(src: Path, to: Path, keep_out: str | None):
        to.mkdir(parents=True)
        for e in src.iterdir():
            if e.name in ("__pycache__", keep_out, "armlink.py"):
                continue
            (to / e.name).symlink_to(e)

    mirror(real, dst, "dialects")
    mirror(real / "dialects", dst / "dialects", "v20")
    mirror(real / "dialects" / "v20", dst / "dialects" / "v20", None)
    return root


def _tlog(rec_path: Path, out: Path) -> int:
    """The recording's raw frames as a MAVProxy/pymavlink telemetry log (8-byte big-endian µs, then the
    frame): what `mavproxy.py` writes as mav.tlog. Returns how many ARM_JOINT_STATE frames it holds."""
    n_state = 0
    with open(rec_path, "rb") as f, open(out, "wb") as o:
        for _s, ch, m in make_reader(f).iter_messages(log_time_order=True):
            if ch.message_encoding == topics.MAVLINK_ENCODING:
                o.write(struct.pack(">Q", m.log_time // 1000) + m.data)
                n_state += m.data[7:10] == (44000).to_bytes(3, "little")
    return n_state


def test_mavlogdump_decodes_the_daemon_traffic_with_the_dialect(recording, tmp_path):
    """One documented step (`armbridge dialect --install`), then pymavlink's own mavlogdump.py reads a tlog
    of the simulator's and the daemon's frames with --dialect armlink, ARM_* messages decoded by name."""
    mavlogdump = _tool("mavlogdump.py")
    site = _pymavlink_copy(tmp_path)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(ROOT)]), "PYTHONDONTWRITEBYTECODE": "1"}
    before = subprocess.run([sys.executable, mavlogdump, "--dialect", "armlink", "--types", "ARM_JOINT_STATE",
                             str(tmp_path / "none.tlog")], capture_output=True, text=True, timeout=60, env=env)
    assert before.returncode != 0  # not installed: pymavlink cannot find the dialect
    inst = subprocess.run(ARMBRIDGE + ["dialect", "--install"], capture_output=True, text=True, timeout=60,
                          env=env)
    assert inst.returncode == 0 and str(site) in inst.stdout, inst.stdout + inst.stderr
    again = subprocess.run(ARMBRIDGE + ["dialect"], capture_output=True, text=True, timeout=60, env=env)
    assert again.returncode == 0 and "installed, current" in again.stdout
    tlog = tmp_path / "session.tlog"
    n_state = _tlog(recording, tlog)
    assert n_state > 100
    out = subprocess.run([sys.executable, mavlogdump, "--dialect", "armlink", "--types",
                          "ARM_JOINT_STATE,ARM_SETPOINT,HEARTBEAT", str(tlog)],
                         capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.splitlines()
    assert sum(" ARM_JOINT_STATE {" in line for line in lines) == n_state
    assert sum(" ARM_SETPOINT {" in line for line in lines) > 100
    assert any(" HEARTBEAT {" in line and "autopilot : 0" in line for line in lines)  # the controller's
    assert "position :" in next(line for line in lines if "ARM_JOINT_STATE" in line)


# ---- MAVProxy: router and ground station -----------------------------------------------------------


class _Console:
    """mavproxy.py with its console on pipes: lines read on a thread, commands written."""

    def __init__(self, cmd: list[str], cwd: Path):
        self.t0 = time.monotonic()
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, bufsize=1, cwd=cwd)
        self.lines: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())

    def send(self, command: str) -> int:
        mark = len(self.lines)
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        return mark

    def wait_for(self, pattern: str, timeout: float, since: int = 0) -> str | None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in self.lines[since:]:
                if re.search(pattern, line):
                    return line
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        return None

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def text(self) -> str:
        return "\n".join(self.lines)


def _param_values(rec_path: Path, name: str) -> list[float]:
    """PARAM_VALUE `name` frames from the controller (1, 1) among the daemon's recorded rx frames."""
    from armbridge.drivers import armlink

    mav, out = armlink.MAVLink(None, 0, 0), []
    with open(rec_path, "rb") as f:
        for _s, ch, m in make_reader(f).iter_messages(topics=[topics.raw_topic("arm", "rx")], log_time_order=True):
            for msg in mav.parse_buffer(m.data) or []:
                if msg.get_type() == "PARAM_VALUE" and msg.param_id == name and \
                        (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 1):
                    out.append(msg.param_value)
    return out


@pytest.mark.slow  # run by .ci/run's second step (pytest -m slow), not the default run
def test_mavproxy_routes_the_daemon_and_sets_a_simulator_parameter(tmp_path):
    """mavproxy.py --master=<simulator PTY> --out=<daemon>, no --target flags: it takes the controller
    (1, 1) as its vehicle, `param show` / `param set` work on it (the simulator's own answer carries the
    new value: seen on the wire the daemon recorded), and the daemon on its output connects through it
    (DISARMED: both peers heard, joint state ticking)."""
    pytest.importorskip("MAVProxy", reason="MAVProxy is in the test extra")
    mavproxy = _tool("mavproxy.py")
    from armbridge.demo import SimulatorProcess

    daemon_port = free_udp_port()
    cfg = write_config(tmp_path)
    with SimulatorProcess(scenario="demo", rate_hz=250, baud=921600, seed=1,
                          extra=["--param", "WD_TIMEOUT_MS=400"]) as sim:
        # param_ftp off: the simulator has no MAVLink FTP, and MAVProxy would wait ~12 s for it first
        gcs = _Console([sys.executable, mavproxy, f"--master={sim.device},921600",
                        f"--out=udp:127.0.0.1:{daemon_port}",
                        f"--state-basedir={tmp_path}", "--cmd=set param_ftp 0"], cwd=tmp_path)
        daemon = None
        try:
            assert gcs.wait_for(r"online system 1\b", 20), gcs.text()
            daemon = DaemonProcess(f"udp://127.0.0.1:{daemon_port}?listen=1", tmp_path / "logs", cfg,
                                   ["--duration", "60"]).start()
            assert gcs.wait_for(r"Received \d+ parameters", 20), gcs.text()
            # the set below must reach a running daemon through the router (start-up is slow on a loaded box)
            assert wait_for(lambda: "DISCONNECTED -> DISARMED" in daemon.log, 60), daemon.log[-3000:]
            mark = gcs.send("param show KP_S1")
            assert gcs.wait_for(r"^(.*> )?KP_S1\s+120(\.0)?\b", 5, mark), gcs.text()[-2000:]
            mark = gcs.send("param set KP_S1 130")
            time.sleep(0.5)
            mark = gcs.send("param show KP_S1")
            assert gcs.wait_for(r"KP_S1\s+130(\.0)?\b", 5, mark), gcs.text()[-2000:]
            # the daemon runs until the set is answered (a fixed duration ended before it on a loaded box)
            time.sleep(1.0)
            daemon.signal(2)
            assert daemon.wait(timeout=60) == 0, daemon.log[-3000:]
        finally:
            gcs.stop()
            if daemon is not None:
                daemon.kill()
    files = recordings(tmp_path / "logs")
    assert files, daemon.log[-3000:]
    rec = read_recording(files[0])
    states = [d["state"] for d in rec.states()]
    assert "DISARMED" in states, (states, daemon.log[-3000:])
    assert len(rec.topics.get(topics.JOINT_STATE, [])) > 250  # > 1 s of joint state through the router
    values = _param_values(files[0], "KP_S1")
    assert values and values[-1] == pytest.approx(130.0), (values, daemon.log[-3000:])  # the controller's answer
    assert (tmp_path / "mav.tlog").stat().st_size > 10_000  # MAVProxy's own log of the session
