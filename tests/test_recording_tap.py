"""Every frame a link counts is recorded, from one place (the link's tap, drivers.link.Link.add_tap).

A real daemon (`armbridge run`, a process) against the simulator on a PTY, with an operator link that
`armbridge disarm` talks to; the recording is read back with the reference `mcap` reader. For each link,
/link/stats frames_out must equal the frames recorded on /mavlink/tx/<link> and frames_in those on
/mavlink/rx/<link>, the host's own HEARTBEATs included; only frames recorded after the last stats
record may be extra (they were counted after it was written).
"""

from __future__ import annotations

import json
import socket
import subprocess
import time

from mcap.reader import make_reader

from drivers import armlink
from tests.e2e import ARMBRIDGE, DaemonProcess, SimulatorProcess, recordings, wait_for, write_config

HOST = (1, 191)
SETPOINT = armlink.MAVLINK_MSG_ID_ARM_SETPOINT


def _msgid(frame: bytes) -> int:
    return frame[7] | frame[8] << 8 | frame[9] << 16  # MAVLink 2 header (every frame here is v2)


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _read(path):
    """(last /link/stats record per link, its log time) and every raw frame as (topic, log time, bytes)."""
    stats, frames = {}, []
    with open(path, "rb") as fh:
        for _schema, channel, message in make_reader(fh).iter_messages(log_time_order=True):
            if channel.topic == "/link/stats":
                d = json.loads(message.data)
                stats[d["link"]] = (d, message.log_time)
            elif channel.topic.startswith("/mavlink/"):
                frames.append((channel.topic, message.log_time, bytes(message.data)))
    return stats, frames


def _heartbeats_from(frames, src) -> int:
    mav = armlink.MAVLink(None, 0, 0)
    n = 0
    for _topic, _t, data in frames:
        for m in mav.parse_buffer(data) or []:
            n += m.get_msgId() == armlink.MAVLINK_MSG_ID_HEARTBEAT and \
                (m.get_srcSystem(), m.get_srcComponent()) == src
    return n


def test_link_stats_count_exactly_the_recorded_frames_heartbeats_included(tmp_path):
    port = _free_udp_port()
    out = tmp_path / "logs"
    cfg = write_config(tmp_path)
    with SimulatorProcess(scenario="tremor", rate_hz=250, baud=921600, seed=1,
                          extra=["--param", "WD_TIMEOUT_MS=400"]) as sim:
        d = DaemonProcess(sim.device, out, cfg,
                          ["--operator", f"udp://127.0.0.1:{port}?listen=1", "--duration", "5"]).start()
        assert wait_for(lambda: "DISCONNECTED -> DISARMED" in d.log, 30), d.log[-2000:]
        time.sleep(1.5)  # a few of the host's 1 Hz HEARTBEATs on every link
        r = subprocess.run(ARMBRIDGE + ["disarm", "--to", f"udp://127.0.0.1:{port}"], capture_output=True,
                           text=True, timeout=30)
        assert r.returncode == 0, r.stdout + r.stderr
        assert d.wait(30) == 0, d.log[-2000:]
    files = recordings(out)
    assert len(files) == 1
    stats, frames = _read(files[0])
    assert {"arm", "operator"} <= set(stats), sorted(stats)
    for link, (st, t_stats) in stats.items():
        rx = [f for f in frames if f[0] == f"/mavlink/rx/{link}"]
        tx = [f for f in frames if f[0] == f"/mavlink/tx/{link}"]
        # frames are read at the top of a loop turn, before the stats time is taken: exact
        assert st["frames_in"] == sum(1 for f in rx if f[1] <= t_stats) > 0, (link, st["frames_in"], len(rx))
        # a frame sent later in the stats record's own loop turn (a parameter request, a command, the
        # HEARTBEAT that send() adds when due) is counted in it with a later time; set-points never are
        # (they go out from the tick, before). Nothing else may differ.
        before = sum(1 for f in tx if f[1] <= t_stats)
        late = sum(1 for f in tx if t_stats < f[1] <= t_stats + 50_000_000 and _msgid(f[2]) != SETPOINT)
        assert before <= st["frames_out"] <= before + late, (link, st["frames_out"], before, late)
        assert st["frames_out"] > 0, link
        assert _heartbeats_from(tx, HOST) >= 2, f"{link}: the host's HEARTBEATs are not in its tx topic"
