"""A rig for the console's tests: the simulator, `armbridge run --operator --foxglove` and `armbridge
console`, each a real process on this machine's loopback, restartable (the console must survive a daemon
restart)."""

from __future__ import annotations

import json
import re
import select
import socket
import subprocess
import time
from pathlib import Path

from e2e import ARMBRIDGE, DaemonProcess, wait_for, write_config

from armbridge.demo import SimulatorProcess

#: the patient at rest for an hour, no button: only the console arms this rig
NEUTRAL_SCENARIO = {"samples": [{"t_s": 0, "u1": 0, "u2": 0, "u3": 0, "buttons": 0, "selector": 0},
                                {"t_s": 3600, "u1": 0, "u2": 0, "u3": 0, "buttons": 0, "selector": 0}]}


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Rig:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.logs = tmp / "logs"
        self.scenario = tmp / "neutral.json"
        self.scenario.write_text(json.dumps(NEUTRAL_SCENARIO))
        self.config = write_config(tmp)
        self.operator_port = free_port(socket.SOCK_DGRAM)
        self.live_port = free_port()
        self.sim: SimulatorProcess | None = None
        self.daemon: DaemonProcess | None = None
        self.console: subprocess.Popen | None = None
        self.url = ""

    def start_daemon(self, scenario: str | None = None, live: bool = True) -> None:
        """The simulator (the patient at rest, or `scenario`) and the daemon, serving the live feed unless
        `live` is False (then the console has the operator link alone)."""
        self.sim = SimulatorProcess(scenario=scenario or str(self.scenario), rate_hz=250.0, baud=921600, seed=1,
                                    extra=["--param", "WD_TIMEOUT_MS=400"])
        self.daemon = DaemonProcess(self.sim.device, self.logs, self.config, [
            "--operator", f"udp://127.0.0.1:{self.operator_port}?listen=1",
            *(["--foxglove", f"127.0.0.1:{self.live_port}"] if live else [])]).start()
        ready = "Foxglove live on" if live else "DISCONNECTED -> DISARMED"
        assert wait_for(lambda: ready in self.daemon.log or self.daemon.proc.poll() is not None, 30)
        assert self.daemon.proc.poll() is None, self.daemon.log[-3000:]

    def stop_sim(self) -> None:
        if self.sim is not None:
            self.sim.stop()
            self.sim = None

    def stop_daemon(self) -> None:
        if self.daemon is not None:
            self.daemon.signal(15)
            self.daemon.wait(30)
            self.daemon = None
        self.stop_sim()

    def start_console(self, *extra: str) -> str:
        self.console = subprocess.Popen(
            ARMBRIDGE + ["console", "--operator", f"udp://127.0.0.1:{self.operator_port}", "--live",
                         f"ws://127.0.0.1:{self.live_port}", "--listen", "127.0.0.1:0", "--logs", str(self.logs),
                         "--config", str(self.config), *extra],
            stdout=subprocess.PIPE, stderr=open(self.tmp / "console.log", "w"), text=True)
        self.url = read_console_url(self.console)
        return self.url

    def close(self) -> None:
        if self.console is not None and self.console.poll() is None:
            self.console.terminate()
            self.console.wait(10)
        try:
            self.stop_daemon()
        finally:
            if self.daemon is not None:
                self.daemon.kill()


def base_url(url: str) -> str:
    """http://HOST:PORT of the console's printed URL (without the access key)."""
    return url.split("/?", 1)[0]


def read_console_url(proc: subprocess.Popen, timeout_s: float = 30.0) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        r, _, _ = select.select([proc.stdout], [], [], 0.2)
        if r:
            line = proc.stdout.readline()
            m = re.match(r"console: (http://\S+/\?key=\S+)", line)
            if m:
                return m.group(1)   # the URL to open, with the access key
            if not line:
                break
        if proc.poll() is not None:
            break
    raise RuntimeError(f"the console did not announce its URL (exit {proc.poll()})")
