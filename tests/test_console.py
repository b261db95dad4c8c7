"""`armbridge console` without a browser (docs/console.md): the real console process against a stand-in
daemon on a UDP socket. Only its own page may command (token, Host, Origin); a command goes out as a
ground station's COMMAND_LONG and the daemon's ACK and STATUSTEXT come back as the verdict; a STOP goes
out at once even while an ARM awaits its verdict; no path reaches outside the logs folder."""

from __future__ import annotations

import functools
import http.client
import json
import os
import re
import socket
import subprocess
import threading
import time
from urllib.parse import parse_qs, urlsplit

import pytest

from console_helpers import free_port, read_console_url
from e2e import ARMBRIDGE, wait_for

from armbridge.drivers import armlink
from armbridge.drivers.names import GROUND_STATION, HOST


class FakeDaemon:
    """The daemon's side of the operator link: records every COMMAND_LONG, answers as told."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.mav = armlink.MAVLink(None, srcSystem=HOST[0], srcComponent=HOST[1])
        self.mav.robust_parsing = True
        self.commands: list[tuple[float, tuple[int, int], float]] = []   # (time, sender, param1)
        self.answer_arm = True
        self._stop = threading.Event()
        self._peer = None
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _send(self, msg) -> None:
        if self._peer:
            self.sock.sendto(msg.pack(self.mav), self._peer)

    def _run(self) -> None:
        next_hb = 0.0
        while not self._stop.is_set():
            if time.monotonic() >= next_hb and self._peer:
                next_hb = time.monotonic() + 1.0
                self._send(armlink.MAVLink_heartbeat_message(armlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                                             armlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
            try:
                data, self._peer = self.sock.recvfrom(4096)
            except socket.timeout:
                continue
            for m in self.mav.parse_buffer(data) or []:
                if m.get_type() != "COMMAND_LONG":
                    continue
                sender = (m.get_srcSystem(), m.get_srcComponent())
                self.commands.append((time.monotonic(), sender, m.param1))
                if m.param1 == 1.0 and not self.answer_arm:
                    continue
                self._send(armlink.MAVLink_command_ack_message(m.command, armlink.MAV_RESULT_ACCEPTED if m.param1 != 1.0
                                                               else armlink.MAV_RESULT_TEMPORARILY_REJECTED, 0, 0, *sender))
                if m.param1 == 1.0:
                    self._send(armlink.MAVLink_statustext_message(armlink.MAV_SEVERITY_WARNING,
                                                                  b"DISARMED: arm request refused: not neutral"))

    def close(self) -> None:
        self._stop.set()
        self._t.join(2)
        self.sock.close()


def _start_console(tmp_path, daemon, nofile: int | None = None) -> tuple[subprocess.Popen, str]:
    """The console process against `daemon`, with at most `nofile` descriptors if given."""
    import resource

    logs = tmp_path / "logs"
    logs.mkdir(exist_ok=True)
    limit = None if nofile is None else (lambda: resource.setrlimit(resource.RLIMIT_NOFILE, (nofile, nofile)))
    proc = subprocess.Popen(ARMBRIDGE + ["console", "--operator", f"udp://127.0.0.1:{daemon.port}",
                                         "--live", f"ws://127.0.0.1:{free_port()}", "--listen", "127.0.0.1:0",
                                         "--logs", str(logs)],
                            stdout=subprocess.PIPE, stderr=open(tmp_path / "console.log", "w"), text=True,
                            preexec_fn=limit)
    try:
        return proc, read_console_url(proc)
    except BaseException:
        proc.kill()
        raise


@pytest.fixture
def console(tmp_path):
    daemon = FakeDaemon()
    (tmp_path / "logs").mkdir()
    (tmp_path / "logs" / "a.mcap").write_bytes(b"\x89MCAP0\r\n")
    (tmp_path / "secret.mcap").write_bytes(b"not yours")
    proc = None
    try:
        proc, url = _start_console(tmp_path, daemon)
        yield url, daemon, tmp_path / "console.log"
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(10)
        daemon.close()


def _request(url: str, method: str, path: str, headers: dict | None = None, key: bool = True):
    """One request to the console; with its access key (the printed URL's, as the page's cookie) unless
    key=False."""
    u = urlsplit(url)
    c = http.client.HTTPConnection(u.hostname, u.port, timeout=10)
    headers = dict(headers or {})
    if key:
        headers.setdefault("Cookie", f"armbridge-console={parse_qs(u.query)['key'][0]}")
    c.request(method, path, headers=headers)
    r = c.getresponse()
    body = r.read()
    c.close()
    return r.status, dict(r.getheaders()), body


def _state(url: str) -> dict:
    return json.loads(_request(url, "GET", "/api/state")[2])


def _token(url: str) -> str:
    status, headers, page = _request(url, "GET", "/")
    assert status == 200 and "frame-ancestors 'none'" in headers["Content-Security-Policy"]
    return re.search(rb'name="console-token" content="([^"]+)"', page).group(1).decode()


def test_only_the_consoles_own_page_can_command(console):
    url, daemon, log = console
    token = _token(url)
    host = urlsplit(url).netloc
    for headers in ({}, {"X-Console-Token": "guess"}, {"X-Console-Token": token, "Host": "evil.example:80"},
                    {"X-Console-Token": token, "Origin": "http://evil.example"}):
        status, _, body = _request(url, "POST", "/api/arm", headers)
        assert status == 403, (headers, body)
    time.sleep(0.3)
    assert daemon.commands == []  # nothing reached the daemon
    assert log.read_text().count("command refused: not from the console's own page") == 4
    # the page's own request: a ground station's COMMAND_LONG, the daemon's verdict and reason back
    status, _, body = _request(url, "POST", "/api/arm", {"X-Console-Token": token, "Origin": f"http://{host}"})
    reply = json.loads(body)
    assert status == 200 and reply["result"] == "TEMPORARILY_REJECTED", reply
    assert reply["texts"] == ["DISARMED: arm request refused: not neutral"]
    assert [(s, p) for _, s, p in daemon.commands] == [(tuple(GROUND_STATION), 1.0)]


def test_without_the_printed_urls_access_key_nothing_is_served_and_nothing_commands(console):
    """Any local user can connect to a loopback port, and the console signs with the rig's key for whoever
    it serves: without the access key of the URL it printed, the page (with its token), the state and the
    recordings are refused (401), and so is every command, with a guessed, a stolen or a non-ASCII token.
    With the key, the URL sets the cookie and sends the browser to the page without it. (Base: anyone who
    fetched the page read its token and armed a signed rig through it.)"""
    url, daemon, log = console
    token = _token(url)
    for path in ("/", "/api/state", "/api/events", "/api/recordings", "/api/recordings/a.mcap/report"):
        status, _, body = _request(url, "GET", path, key=False)
        assert status == 401 and token.encode() not in body, (path, status, body[:200])
    for headers in ({"X-Console-Token": token}, {"X-Console-Token": "guess"}, {"X-Console-Token": "caf\u00e9"},
                    {"X-Console-Token": token, "Cookie": "armbridge-console=guess"}):
        status, _, body = _request(url, "POST", "/api/arm", headers, key=False)
        assert status == 401, (headers, status, body)
    assert _request(url, "GET", "/?key=guess", key=False)[0] == 401
    time.sleep(0.3)
    assert daemon.commands == []
    assert log.read_text().count("request refused: no access key") == 10
    u = urlsplit(url)
    status, headers, _ = _request(url, "GET", f"/?{u.query}", key=False)
    assert status == 303 and headers["Location"] == "/", headers
    assert headers["Set-Cookie"].startswith(f"armbridge-console={parse_qs(u.query)['key'][0]};")
    assert "HttpOnly" in headers["Set-Cookie"] and "SameSite=Strict" in headers["Set-Cookie"]
    assert _request(url, "GET", "/static/console.js", key=False)[0] == 200   # no secret in the code


def test_stop_goes_out_at_once_while_an_arm_awaits_its_verdict(console):
    url, daemon, _ = console
    token = _token(url)
    daemon.answer_arm = False   # the arm's ACK never comes
    arm = threading.Thread(target=_request, args=(url, "POST", "/api/arm", {"X-Console-Token": token}))
    arm.start()
    assert wait_for(lambda: len(daemon.commands) == 1, 5)
    t0 = time.monotonic()
    status, _, body = _request(url, "POST", "/api/stop", {"X-Console-Token": token})
    assert status == 200 and json.loads(body)["result"] == "ACCEPTED"
    sent = daemon.commands[1]
    assert sent[2] == 0.0 and sent[0] - t0 < 0.5   # not held behind the arm's 2 s wait
    arm.join(10)


def test_state_without_a_daemon_and_paths_outside_the_logs_folder(console):
    url, _, _ = console
    status, _, body = _request(url, "GET", "/api/state")
    s = json.loads(body)
    assert s["state"] == "DISCONNECTED" and "no live feed" in s["reason"] and not s["connected"]
    status, _, body = _request(url, "GET", "/api/recordings")
    assert [r["name"] for r in json.loads(body)] == ["a.mcap"]
    for path in ("/api/recordings/..%2Fsecret.mcap/report", "/api/recordings/secret.mcap/report",
                 "/static/..%2Fserver.py", "/static/server.py", "/api/recordings/a.mcap/plots/..%2F..%2Fx.png"):
        assert _request(url, "GET", path)[0] == 404, path
    assert _request(url, "GET", "/static/console.js")[0] == 200



def test_calibration_steps_only_from_the_own_page_and_nothing_to_write_before_a_result(console):
    url, daemon, log = console
    token = _token(url)
    for headers in ({}, {"X-Console-Token": "guess"}, {"X-Console-Token": token, "Origin": "http://evil.example"}):
        assert _request(url, "POST", "/api/calibration/start", headers)[0] == 403, headers
    assert json.loads(_request(url, "GET", "/api/state")[2])["calibration"]["phase"] == "idle"
    status, _, body = _request(url, "POST", "/api/calibration/write", {"X-Console-Token": token})
    assert status == 409 and "nothing to write" in json.loads(body)["error"]
    assert _request(url, "GET", "/api/calibration/config.toml")[0] == 404
    status, _, body = _request(url, "POST", "/api/calibration/start", {"X-Console-Token": token})
    c = json.loads(body)
    assert status == 200 and c["phase"] == "waiting" and [s["key"] for s in c["steps"]] == ["neutral", "ch0", "ch1", "ch2"]
    assert daemon.commands == []   # calibrating commands nothing


def test_without_the_live_feed_the_state_comes_from_the_daemons_heartbeat_on_the_operator_link(tmp_path):
    """A daemon run without --foxglove: the console still shows its safety state (ARM_HOST_STATE in the
    daemon's HEARTBEAT) and the reason of its last transition (STATUSTEXT), arms and stops it; the
    daemon's HEARTBEAT says armed (MAV_MODE_FLAG_SAFETY_ARMED, MAV_STATE_ACTIVE) exactly while ACTIVE."""
    from console_helpers import Rig

    from armbridge.daemon.operator import host_state

    rig = Rig(tmp_path)
    try:
        rig.start_daemon(live=False)
        url = rig.start_console()
        token = _token(url)
        state = functools.partial(_state, url)

        assert wait_for(lambda: state()["state"] == "DISARMED", 15), state()
        s = state()
        assert s["connected"] and s["state_source"] == "heartbeat" and not s["live"]["up"], s
        status, _, body = _request(url, "POST", "/api/arm", {"X-Console-Token": token})
        assert status == 200 and json.loads(body)["result"] == "ACCEPTED", body
        assert wait_for(lambda: state()["state"] == "ACTIVE", 5), state()
        assert "armed" in state()["reason"], state()
        status, _, body = _request(url, "POST", "/api/stop", {"X-Console-Token": token})
        assert status == 200 and json.loads(body)["result"] == "ACCEPTED", body
        assert wait_for(lambda: state()["state"] == "DISARMED", 5), state()
        assert "disarmed" in state()["reason"], state()
        rig.stop_daemon()
        # the daemon gone: DISCONNECTED once its heartbeat times out, whatever the last one said
        assert wait_for(lambda: state()["state"] == "DISCONNECTED", 10), state()
        assert not state()["connected"]
    finally:
        rig.close()
    # the wire, from the recording: every HEARTBEAT the daemon sent on the operator link reports a state,
    # armed exactly in ACTIVE
    from mcap.reader import make_reader

    mav = armlink.MAVLink(None)
    seen = []
    (path,) = (rig.logs).glob("*.mcap")
    with open(path, "rb") as fh:
        for _, ch, msg in make_reader(fh).iter_messages(topics=["/mavlink/tx/operator"]):
            m = mav.decode(bytearray(msg.data))
            if m.get_type() == "HEARTBEAT":
                st = host_state(m)
                assert st is not None, m
                assert bool(m.base_mode & armlink.MAV_MODE_FLAG_SAFETY_ARMED) == (st == "ACTIVE")
                assert m.system_status == {"DISARMED": armlink.MAV_STATE_STANDBY, "ACTIVE": armlink.MAV_STATE_ACTIVE,
                                           "FAULT": armlink.MAV_STATE_CRITICAL,
                                           "DISCONNECTED": armlink.MAV_STATE_UNINIT}[st]
                seen.append(st)
    assert "DISARMED" in seen, seen


@pytest.mark.slow  # run by .ci/run's second step (pytest -m slow): the default run's 10-minute budget
def test_a_live_feed_that_contradicts_the_daemons_operator_link_changes_neither_the_state_nor_the_guard(tmp_path):
    """Any local process can serve the console's --live address (a daemon run without --foxglove leaves
    it free). One that says DISARMED while the daemon, on its own operator link, says ACTIVE: the page
    shows ACTIVE, calibration is refused (the arm would follow the excursions), and after 2 s the alarm
    line says the feed is not this daemon's. (Base: the page showed the fake DISARMED, and a calibration
    started on the really ACTIVE rig.)"""
    import foxglove
    from console_helpers import Rig

    from armbridge import topics

    rig = Rig(tmp_path)
    ctx = foxglove.Context()
    chan = foxglove.Channel(topics.BRIDGE_STATE, schema=foxglove.Schema(
        name=topics.SCHEMAS[topics.BRIDGE_STATE].name, encoding="jsonschema",
        data=topics.SCHEMAS[topics.BRIDGE_STATE].data), message_encoding="json", context=ctx)
    fake = foxglove.start_server(name="armbridge", host="127.0.0.1", port=rig.live_port, capabilities=[], context=ctx)
    stop = threading.Event()

    def feed():
        while not stop.wait(0.05):
            chan.log(json.dumps({"state": "DISARMED", "previous": "ACTIVE", "event": "transition",
                                 "reason": "disarmed by the operator"}).encode())
    threading.Thread(target=feed, daemon=True).start()
    try:
        rig.start_daemon(live=False)
        url = rig.start_console()
        token = _token(url)
        state = functools.partial(_state, url)

        assert wait_for(lambda: state()["live"]["up"] and state()["operator"]["up"], 15), state()
        status, _, body = _request(url, "POST", "/api/arm", {"X-Console-Token": token})
        assert status == 200 and json.loads(body)["result"] == "ACCEPTED", body
        assert wait_for(lambda: state()["state"] == "ACTIVE", 5), state()
        status, _, body = _request(url, "POST", "/api/calibration/start", {"X-Console-Token": token})
        assert status == 409 and "ACTIVE" in json.loads(body)["error"], body
        assert wait_for(lambda: "is the feed another process's" in state()["alarm"], 5), state()
        assert state()["state"] == "ACTIVE" and state()["calibration"]["phase"] == "idle"
        _request(url, "POST", "/api/stop", {"X-Console-Token": token})
        assert wait_for(lambda: "-> DISARMED" in rig.daemon.log.split("-> ACTIVE", 1)[-1], 5)
    finally:
        stop.set()
        rig.close()
        fake.stop()


def test_the_console_leaves_no_cache_folder_behind(tmp_path):
    """The reports' plots go to a cache folder of the console's own: removed when it stops (SIGTERM), so
    a rig PC that starts the console every day does not collect them in /tmp."""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = dict(os.environ, TMPDIR=str(tmp))
    proc = subprocess.Popen(ARMBRIDGE + ["console", "--operator", f"udp://127.0.0.1:{free_port(socket.SOCK_DGRAM)}",
                                         "--live", f"ws://127.0.0.1:{free_port()}", "--listen", "127.0.0.1:0"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
    try:
        read_console_url(proc)
        assert [p.name for p in tmp.iterdir() if p.name.startswith("armbridge-console-")], list(tmp.iterdir())
    finally:
        proc.terminate()
        assert proc.wait(10) == 0
    assert [p.name for p in tmp.iterdir() if p.name.startswith("armbridge-console-")] == []


def _fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def test_a_flood_of_connections_without_the_key_cannot_take_the_stop_away(tmp_path):
    """Any local process can connect to the console's port. Four threads open connections as fast as they
    can and hold them, a third of them with half a request (a slowloris), against a console with 64
    descriptors; meanwhile the operator's open event stream keeps its updates, and a STOP and a state
    request on new connections are answered at once; the console closed the strangers' oldest connections
    to make room and said so. (Base: a thread and a descriptor per idle connection until none was left,
    and an accept queue of 5 that dropped the operator's connect: the STOP got no answer.)"""
    import resource

    nofile, most = 64, 400
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < most + 64:
        if hard != resource.RLIM_INFINITY and hard < most + 64:
            pytest.skip(f"this test holds {most} sockets; the descriptor limit is {hard}")
        resource.setrlimit(resource.RLIMIT_NOFILE, (most + 64, hard))
    daemon = FakeDaemon()
    proc, url = _start_console(tmp_path, daemon, nofile=nofile)
    u = urlsplit(url)
    strangers: list[socket.socket] = []
    stop = threading.Event()

    def flood() -> None:
        while not stop.is_set() and len(strangers) < most:
            try:
                s = socket.create_connection((u.hostname, u.port), timeout=2)
            except OSError:
                continue
            strangers.append(s)
            if len(strangers) % 3 == 0:
                try:
                    s.send(b"GET /api/state HTTP/1.1\r\nHost: " + u.netloc.encode() + b"\r\n")
                except OSError:
                    pass

    threads = [threading.Thread(target=flood, daemon=True) for _ in range(4)]
    try:
        token = _token(url)
        events = http.client.HTTPConnection(u.hostname, u.port, timeout=10)
        events.request("GET", "/api/events", headers={"Cookie": f"armbridge-console={parse_qs(u.query)['key'][0]}"})
        stream = events.getresponse()
        assert stream.status == 200 and stream.fp.readline().startswith(b"data: ")
        for t in threads:
            t.start()
        # the flood goes on while the operator acts, and has filled the console by then
        wait_for(lambda: "closed the oldest one without the access key" in (tmp_path / "console.log").read_text()
                 or _fds(proc.pid) >= nofile - 2, 10)
        t0 = time.monotonic()
        status, _, body = _request(url, "POST", "/api/stop", {"X-Console-Token": token})
        took = time.monotonic() - t0
        assert status == 200 and json.loads(body)["result"] == "ACCEPTED", (status, body)
        assert took < 2.0, took
        assert [p for _, _, p in daemon.commands] == [0.0]
        assert _request(url, "GET", "/api/state")[0] == 200
        for _ in range(3):   # the operator's own stream was not closed for a stranger's connection
            line = stream.fp.readline()
            while line in (b"\n", b"\r\n"):
                line = stream.fp.readline()
            assert line.startswith(b"data: "), line
        assert _fds(proc.pid) < nofile - 8, "the console let strangers hold nearly all its descriptors"
        assert "console full" in (tmp_path / "console.log").read_text()
        events.close()
    finally:
        stop.set()
        for t in threads:
            t.join(5) if t.is_alive() else None
        for s in strangers:
            s.close()
        proc.terminate()
        proc.wait(10)
        daemon.close()


def test_when_every_connection_is_the_operators_a_new_one_is_refused_and_the_console_goes_on(tmp_path):
    """The server in-process, room for 2: two connections that showed the access key are kept, a third
    (a stranger's) is closed at once and counted; once one of the two ends, a new one is served."""
    from armbridge.console.server import ACCESS_COOKIE, ConsoleServer

    server = ConsoleServer(("127.0.0.1", 0), console=None, cache_dir=tmp_path, max_connections=2)
    t = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    t.start()
    host, port = server.server_address[:2]
    cookie = {"Cookie": f"{ACCESS_COOKIE}={server.access_key}", "Host": f"{host}:{port}"}

    def fetch(c: http.client.HTTPConnection) -> int:
        c.request("GET", "/static/console.js", headers=cookie)
        r = c.getresponse()
        r.read()
        return r.status

    try:
        operators = [http.client.HTTPConnection(host, port, timeout=5) for _ in range(2)]
        assert [fetch(c) for c in operators] == [200, 200]   # kept alive, each has shown the key
        stranger = socket.create_connection((host, port), timeout=5)
        assert stranger.recv(1) == b""   # closed by the console, not left waiting
        assert server.turned_away == 1 and server.evicted == 0
        assert [fetch(c) for c in operators] == [200, 200]   # the operator's were not touched
        operators[0].close()
        assert wait_for(lambda: len(server._conns) == 1, 5)
        late = http.client.HTTPConnection(host, port, timeout=5)
        assert fetch(late) == 200
        late.close()
        operators[1].close()
    finally:
        server.shutdown()
        server.server_close()
