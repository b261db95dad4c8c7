"""Helpers for end-to-end tests: the simulator and the daemon as real processes over a real PTY, and
recordings read back with the reference `mcap` reader."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from armbridge.demo import SimulatorProcess

ARMBRIDGE = [sys.executable, "-m", "armbridge.cli"]

#: Thresholds relaxed for a loaded CI machine: staleness is tested on purpose, not by accident.
RELAXED_CONFIG = """
[daemon]
stale_state_s = 0.5
stale_transducer_s = 0.5
heartbeat_timeout_s = 3.0
arm_neutral_hold_s = 0.3
enable_timeout_s = 2.0
[synergy.mapping]
max_age_s = 0.5
"""


def encoder_tables(config: str = "rig.toml") -> str:
    """The [encoders.<slot>] tables of a shipped config (bridge/configs/), as TOML text for a test config."""
    import tomllib
    enc = tomllib.loads((Path(__file__).resolve().parents[1] / "bridge/configs" / config).read_text())["encoders"]
    return "\n".join(f"[encoders.{slot}]\n" + "".join(f"{k} = {v!r}\n" for k, v in t.items())
                     for slot, t in enc.items())


def write_config(tmp: Path, extra: str = "", base: str = RELAXED_CONFIG) -> Path:
    p = tmp / "test.toml"
    p.write_text(base + "\n" + extra)
    return p


@contextlib.contextmanager
def tmpfs(path: Path, options: str):
    """A real tmpfs mounted at `path` with mount `options` ("size=2m", "ro,size=1m"), unmounted after;
    the test is skipped where mounting is not allowed (needs root or CAP_SYS_ADMIN)."""
    path.mkdir(parents=True, exist_ok=True)
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True, text=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root / CAP_SYS_ADMIN): {res.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


@dataclass
class DaemonProcess:
    """`armbridge run` as a child process."""

    link: str
    out: Path
    config: Path | None = None
    extra: list = field(default_factory=list)
    proc: subprocess.Popen | None = None
    stderr_path: Path | None = None

    def start(self) -> "DaemonProcess":
        cmd = ARMBRIDGE + ["run", "--link", self.link, "--out", str(self.out), "--log-level", "info"]
        if self.config:
            cmd += ["--config", str(self.config)]
        cmd += self.extra
        self.out.mkdir(parents=True, exist_ok=True)
        self.stderr_path = self.out.parent / f"{self.out.name}-daemon.log"
        self._err = open(self.stderr_path, "w")
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self._err, text=True)
        return self

    def wait(self, timeout: float = 60) -> int:
        try:
            return self.proc.wait(timeout)
        finally:
            self._err.close()

    def signal(self, sig) -> None:
        self.proc.send_signal(sig)

    @property
    def log(self) -> str:
        return self.stderr_path.read_text() if self.stderr_path and self.stderr_path.exists() else ""

    def kill(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def wait_for(predicate, timeout: float, period: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period)
    return predicate()


def recordings(folder: Path) -> list[Path]:
    return sorted(p for p in folder.glob("*.mcap"))


@dataclass
class Rec:
    """A recording's typed topics as lists of (log_time_ns, dict), in log-time order."""

    path: Path
    topics: dict
    raw_counts: dict
    metadata: dict
    schemas: dict
    attachments: dict = field(default_factory=dict)   # name -> (media type, bytes)
    schema_data: dict = field(default_factory=dict)   # topic -> the schema document's bytes

    def times(self, topic: str) -> np.ndarray:
        return np.array([t for t, _ in self.topics.get(topic, [])], dtype=np.int64)

    def field(self, topic: str, name: str) -> np.ndarray:
        return np.array([d[name] for _, d in self.topics.get(topic, [])])

    def states(self) -> list:
        return [d for _, d in self.topics.get("/bridge/state", [])]

    def faults(self) -> list[str]:
        """The reason of each FAULT the recording holds, in order."""
        return [d["reason"] for d in self.states() if d["event"] == "fault"]


def read_recording(path: Path, seeking: bool = True) -> Rec:
    """Read every message with the reference reader (seeking: uses the summary/index)."""
    topics: dict = {}
    raw: dict = {}
    schemas: dict = {}
    schema_data: dict = {}
    with open(path, "rb") as f:
        reader = make_reader(f) if seeking else make_reader(f, validate_crcs=True)
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            if channel.message_encoding == "json":
                topics.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
                if schema is not None:
                    schemas[channel.topic] = schema.name
                    schema_data[channel.topic] = schema.data
            else:
                raw[channel.topic] = raw.get(channel.topic, 0) + 1
        f.seek(0)
        metadata = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
        f.seek(0)
        attachments = {a.name: (a.media_type, a.data) for a in make_reader(f).iter_attachments()}
    return Rec(path, topics, raw, metadata, schemas, attachments, schema_data)


def run_demo(tmp: Path, extra=()) -> tuple[str, Rec]:
    """One `armbridge demo` run (the README's first command) into `tmp`: (its stdout, the recording)."""
    r = subprocess.run(ARMBRIDGE + ["demo", "--out", str(tmp), "--rate", "250", *extra], capture_output=True,
                       text=True, timeout=180)
    assert r.returncode == 0, f"demo failed:\n{r.stdout}\n{r.stderr[-3000:]}"
    files = recordings(tmp)
    assert len(files) == 1
    return r.stdout, read_recording(files[0])


def run_session(tmp: Path, *, scenario: str = "demo", duration: float | None = None, config_extra: str = "",
                sim_extra: list | None = None, daemon_extra: list | None = None, seed: int = 1,
                rate: float = 250.0, config_base: str = RELAXED_CONFIG) -> tuple[Rec, DaemonProcess, int]:
    """Simulator + daemon as processes for `duration` s (default: the scenario's); returns the recording."""
    from armbridge.firmware_sim.scenarios import get_scenario

    if duration is None:
        duration = get_scenario(scenario).duration_s + 0.5
    out = tmp / "logs"
    cfg = write_config(tmp, config_extra, base=config_base)
    # the firmware's set-point watchdog relaxed like the daemon's staleness: a loaded CI machine can
    # stall a process for tens of ms; the watchdog itself is tested in tests/test_sim_*.py
    extra = ["--param", "WD_TIMEOUT_MS=400"] + (sim_extra or [])
    with SimulatorProcess(scenario=scenario, rate_hz=rate, baud=921600, seed=seed, extra=extra) as sim:
        d = DaemonProcess(sim.device, out, cfg, ["--duration", str(duration)] + (daemon_extra or [])).start()
        rc = d.wait(timeout=duration + 60)
    recs = recordings(out)
    assert recs, f"no recording; daemon log:\n{d.log[-3000:]}"
    return read_recording(recs[0]), d, rc


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between rows of a and b, degrees."""
    na = np.linalg.norm(a, axis=-1)
    nb = np.linalg.norm(b, axis=-1)
    c = np.sum(a * b, axis=-1) / (na * nb)
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def kill_group(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except OSError:
        pass
