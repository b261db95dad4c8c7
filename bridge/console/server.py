"""`armbridge console`: the operator's console, a local web page served by its own process.

    armbridge console [--operator URL] [--live ws://HOST:PORT] [--listen 127.0.0.1:PORT] [--config rig.toml]

Two connections to the daemon, each with exactly the authority the daemon gives it:
- the operator link (MAVLink, like any ground station: sysid 255, compid 190, signed with the rig's key
  when `--config` or `--key-file` has one): ARM, DISARM and STOP are COMMAND_LONG there, the verdict is the
  daemon's COMMAND_ACK and STATUSTEXT; its HEARTBEAT is the link's health;
- the daemon's view-only Foxglove feed (`armbridge run --foxglove`, armbridge.live.client): the safety state
  and its reason (/bridge/state), signals, movement type, joints, set-points, link counters.
Either one can go away (the daemon restarts); both are retried every 0.5 s and the page says
"disconnected" meanwhile.

Only whoever has the URL the console prints may use it: the URL carries a per-process access key
(`/?key=...`, as Jupyter's does), which the page trades for a cookie; without it every request but the
static files is refused (401). Any local user can connect to a loopback port, and the console signs with
the rig's key for whoever it serves. The page may command only through its own API, guarded against other
pages too: a POST must carry the per-process token written into the page (another origin cannot read
it), a Host header naming this console (DNS rebinding), and no foreign Origin. docs/console.md.

Exit 0 stopped (Ctrl-C, SIGTERM), 2 it could not start (bad arguments, an invalid config or key file, the
listen address in use).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import resource
import secrets
import shutil
import socket
import sys
import threading
import time
from http import HTTPStatus
from http.cookies import CookieError, SimpleCookie
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path
from urllib.parse import parse_qs, unquote, urlsplit

from armbridge import topics
from armbridge.drivers.link import RateLimitedLog
from armbridge.drivers.names import GROUND_STATION

log = logging.getLogger("armbridge.console")

DEFAULT_LISTEN = "127.0.0.1:8766"
DEFAULT_LIVE = "ws://127.0.0.1:8765"
RETRY_S = 0.5
OPERATOR_TIMEOUT_S = 3.0   # no daemon HEARTBEAT for this long: the operator link is down
ACK_TIMEOUT_S = 2.0
SAFETY_STATES = ("DISCONNECTED", "DISARMED", "ACTIVE", "FAULT")
MISMATCH_GRACE_S = 2.0   # the feed and the link may disagree this long around a transition
ACCESS_COOKIE = "armbridge-console"   # holds the access key once the printed URL was opened
EVENT_PERIOD_S = 0.1       # the page's updates, 10 Hz
MAX_CONNECTIONS = 256      # threads and descriptors the page's clients may hold (a page uses ~7)
REQUEST_TIMEOUT_S = 10.0   # a connection silent this long (or not reading its event stream) is closed
STATIC_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                ".css": "text/css; charset=utf-8", ".png": "image/png", ".svg": "image/svg+xml"}
JOINT_NAMES = ("gamma_s", "beta_s", "alpha_s", "gamma_e", "gamma_w")
HAND_DRAWN_M = 0.08        # length of the hand drawn beyond the wrist, m (a pointer, not the hand's size)


class _Worker:
    """One connection kept by its own thread (`_run`), retried until `stop()`."""

    def __init__(self, name: str) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self):
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(3)

    def _run(self) -> None:
        raise NotImplementedError


# ---- the operator link ------------------------------------------------------------------------------
class OperatorClient(_Worker):
    """The console's MAVLink link to the daemon, owned by one thread: heartbeats (so a `?listen=1` daemon
    knows where to answer), the daemon's HEARTBEAT and STATUSTEXT, and the commands the page asks for."""

    def __init__(self, url: str, signing=None, sender: tuple[int, int] = GROUND_STATION) -> None:
        self.url, self.signing, self.sender = url, signing, tuple(sender)
        self.last_heartbeat = 0.0          # time.monotonic() of the daemon's last HEARTBEAT
        self.heartbeat_wall = 0.0          # ... its time.time(), to compare with the texts'
        self.heartbeat = None              # ... and the message (its safety state: ARM_HOST_STATE)
        self.texts: list[tuple[float, str]] = []   # (time.time(), text), the last 20
        self.error = ""
        self._commands: list = []          # (arm: bool, reply dict, Event), taken by the thread
        self._lock = threading.Lock()
        super().__init__("console-operator")

    @property
    def up(self) -> bool:
        return time.monotonic() - self.last_heartbeat < OPERATOR_TIMEOUT_S

    def state(self) -> tuple[str, str] | None:
        """(state, reason) from the operator link alone: the state the daemon's last HEARTBEAT reports,
        the reason its last transition STATUSTEXT into that state gave (50 characters); None while the
        link is down or the daemon reports no state."""
        from armbridge.daemon.operator import host_state

        hb = self.heartbeat
        state = host_state(hb) if hb is not None and self.up else None
        if state is None:
            return None
        # a transition's STATUSTEXT ("ACTIVE: armed by command") comes at once, the HEARTBEAT once a second
        for t, text in reversed(self.texts):
            named = text.split(": ", 1)[0]
            if named in SAFETY_STATES:
                if t > self.heartbeat_wall:
                    state = named
                break
        reason = next((t.split(": ", 1)[1] for _, t in reversed(self.texts) if t.startswith(state + ": ")),
                      "(the reason comes with the next transition)")
        return state, reason

    def command(self, arm: bool, timeout_s: float = ACK_TIMEOUT_S + 1.0) -> dict:
        """Send an arm (True) or disarm request; the daemon's verdict: {"result": name | None, "texts": [...]}."""
        reply: dict = {"result": None, "texts": []}
        done = threading.Event()
        with self._lock:
            self._commands.append((arm, reply, done))
        done.wait(timeout_s)
        return reply

    def _run(self) -> None:
        from armbridge.drivers.link import open_link

        while not self._stop.is_set():
            try:
                with open_link(self.url, source_system=self.sender[0], source_component=self.sender[1],
                               signing=self.signing, heartbeat=True, name="console") as link:
                    self.error = ""
                    self._serve(link)
            except Exception as err:  # a bad URL, a socket error: said on the page, tried again
                self.error = f"{type(err).__name__}: {err}"
                self._fail_pending(self.error)
                self._stop.wait(RETRY_S)

    def _serve(self, link) -> None:
        from armbridge.daemon.operator import RESULTS, arm_command, daemon_reply
        from armbridge.drivers import armlink

        pending = None   # [reply, done, arm, ack deadline, settle deadline | None]
        while not self._stop.is_set():
            with self._lock:
                # stop wins: a disarm goes out at once, even while an arm request awaits its verdict
                i = next((k for k, c in enumerate(self._commands) if pending is None or not c[0]), None)
                cmd = self._commands.pop(i) if i is not None else None
            if cmd is not None:
                arm, reply, done = cmd
                link.send(arm_command(arm))
                if pending is not None:  # an arm superseded by this disarm: its verdict no longer matters
                    pending[0]["error"] = "superseded by a disarm"
                    pending[1].set()
                pending = [reply, done, arm, time.monotonic() + ACK_TIMEOUT_S, None]
            reply_msg = daemon_reply(link.recv(timeout=0.02), self.signing, self.sender)
            now = time.monotonic()
            if reply_msg is not None:
                kind, value = reply_msg
                if kind == "heartbeat":
                    self.last_heartbeat, self.heartbeat, self.heartbeat_wall = now, value, time.time()
                elif kind == "text":
                    self.texts = (self.texts + [(time.time(), value)])[-20:]
                    if pending is not None:
                        pending[0]["texts"].append(value)
                elif kind == "ack" and pending is not None and pending[4] is None and \
                        (pending[2] or value == armlink.MAV_RESULT_ACCEPTED):
                    # (a disarm is always ACCEPTED: another verdict is a superseded arm's, late)
                    pending[0]["result"] = RESULTS.get(value, str(value)).removeprefix("MAV_RESULT_")
                    pending[4] = now + 0.3  # the verdict's STATUSTEXT follows the ACK
            if pending is not None and now >= (pending[4] or pending[3]):
                if pending[0]["result"] is None:
                    pending[0]["error"] = f"no COMMAND_ACK from the daemon at {self.url} within {ACK_TIMEOUT_S:g} s"
                pending[1].set()
                pending = None

    def _fail_pending(self, why: str) -> None:
        with self._lock:
            cmds, self._commands = self._commands, []
        for _arm, reply, done in cmds:
            reply["error"] = why
            done.set()


# ---- the live feed ------------------------------------------------------------------------------------
class LiveClient(_Worker):
    """The latest message of each topic the page shows from the daemon's Foxglove feed, reconnecting when
    it goes away."""

    #: what the page shows; /tf and /bridge/timing (a third of the feed's messages) are left to Foxglove:
    #: this process shares the rig PC's CPUs with the control loop
    TOPICS = frozenset({topics.BRIDGE_STATE, topics.LINK_STATS, topics.PATIENT_SIGNALS, topics.SYNERGY_STATUS,
                        topics.JOINT_STATE, topics.SETPOINT})

    def __init__(self, url: str) -> None:
        self.url = url
        self.latest: dict[str, dict] = {}
        self.links: dict[str, dict] = {}   # /link/stats per link
        self.alarm: dict | None = None     # the last /bridge/state alarm since the last transition
        self.up = False
        self.error = "not connected yet"
        self.session = ""
        self.on_signals = None             # called with each /patient/signals message (the calibration)
        super().__init__("console-live")

    def _run(self) -> None:
        from armbridge.live.client import FoxgloveClient

        while not self._stop.is_set():
            try:
                with FoxgloveClient(self.url, topics=self.TOPICS) as c:
                    self.up, self.error = True, ""
                    while not self._stop.is_set():
                        m = c.recv(0.2)
                        self.session = c.server_info.get("sessionId", "")
                        if m is None:
                            continue
                        topic, _t, msg = m
                        if topic == topics.LINK_STATS:
                            self.links[msg.get("link", "?")] = msg
                        elif topic == topics.BRIDGE_STATE and msg.get("event") == "alarm":
                            self.alarm = msg   # beside the state, never in place of its reason
                        elif topic == topics.BRIDGE_STATE and msg.get("event") == "arm_refused":
                            pass  # the refusal reaches the page as the ARM's verdict; the state's reason stands
                        elif topic == topics.BRIDGE_STATE:
                            self.latest[topic], self.alarm = msg, None
                        else:
                            self.latest[topic] = msg
                            if topic == topics.PATIENT_SIGNALS and self.on_signals is not None:
                                self.on_signals(msg)
            except Exception as err:  # refused, closed, reset: the daemon is (re)starting or gone
                self.error = f"{type(err).__name__}: {err}" if str(err) else type(err).__name__
            self.up = False
            self.latest, self.links, self.alarm = {}, {}, None   # nothing stale is shown as current
            self._stop.wait(RETRY_S)


# ---- what the page shows -----------------------------------------------------------------------------
def _finite(x):
    return x if isinstance(x, (int, float)) and math.isfinite(x) else None


class Console:
    """The console's state and actions, independent of HTTP (tests drive it directly too)."""

    def __init__(self, config, operator: OperatorClient, live: LiveClient, logs_dir: Path,
                 config_path: Path | None = None) -> None:
        from armbridge.console.calibration import CalibrationFlow

        self.config, self.operator, self.live, self.logs_dir = config, operator, live, Path(logs_dir)
        self.calibration = CalibrationFlow(config.synergy.mapping, config_path)
        live.on_signals = lambda msg: self.calibration.add(msg.get("raw"))
        lims = config.synergy.geometry.limits.by_slot()
        self.limits = [[lim.pos_min, lim.pos_max] for lim in lims[:5]]
        self.neutral_tolerance = config.daemon.neutral_tolerance
        self.geometry = config.synergy.geometry
        self.last_command: dict = {}
        self.refused = 0   # POSTs not from the console's own page
        self._mismatch_since: float | None = None   # the live feed's state differs from the operator link's
        self.guard_state = "DISCONNECTED"
        self._reports: dict = {}
        self._report_lock = threading.Lock()

    def snapshot(self) -> dict:
        live, op = self.live, self.operator
        latest = dict(live.latest)
        state = latest.get(topics.BRIDGE_STATE)
        connected = live.up and state is not None
        live_state = state["state"] if connected else None
        # The operator link is the daemon's own word (signed when signing is on): its HEARTBEAT and its
        # transition STATUSTEXT. The live feed is whatever answers at --live, which any local process can
        # serve: it gives the reason and the figures while it agrees, never the state against the link.
        from_link = op.state()
        mismatch = ""
        if from_link is not None:
            (shown, reason), source = from_link, "heartbeat"
            if live_state == shown:
                reason, source = state.get("reason", "") or reason, "live"
                self._mismatch_since = None
            elif live_state is not None:
                now = time.monotonic()
                self._mismatch_since = self._mismatch_since or now
                if now - self._mismatch_since > MISMATCH_GRACE_S:
                    mismatch = (f"the live feed at {live.url} says {live_state}, the daemon's operator link says "
                                f"{shown}: is the feed another process's? its figures are not this daemon's")
        elif connected:
            shown, reason, source = live_state, state.get("reason", ""), "live"
        else:
            shown, source = "DISCONNECTED", ""
            reason = (f"no live feed from {live.url} ({live.error}) and no HEARTBEAT from the daemon at {op.url}"
                      if not live.up else "waiting for the daemon's state")
        out = {
            "connected": connected or from_link is not None, "time": time.time(),
            "state": shown, "reason": reason, "state_source": source,
            "event": state.get("event", "") if connected else "",
            "alarm": mismatch or ((live.alarm or {}).get("reason", "") if connected else ""),
            "live": {"up": live.up, "url": live.url, "error": live.error},
            "operator": {"up": op.up, "url": op.url, "error": op.error, "signed": op.signing is not None,
                         "sender": list(op.sender)},
            "texts": [[t, s] for t, s in op.texts[-8:]],
            "links": [{"link": k, **{f: v.get(f) for f in ("up", "frames_in", "frames_out", "crc_errors",
                                                             "seq_gaps", "signature_rejects", "reconnects")}}
                      for k, v in sorted(live.links.items())],
            "neutral_tolerance": self.neutral_tolerance, "limits": self.limits, "joint_names": JOINT_NAMES,
            "last_command": self.last_command,
        }
        # calibrating with the arm live would move it: ACTIVE if either source says so
        self.guard_state = "ACTIVE" if "ACTIVE" in (shown, live_state) else shown
        self.calibration.observe(self.guard_state)
        out["calibration"] = self.calibration.snapshot()
        sig = latest.get(topics.PATIENT_SIGNALS)
        if sig:
            out["signals"] = {"u": [_finite(x) for x in sig.get("u", [])], "v_w": _finite(sig.get("v_w")),
                              "phi": _finite(sig.get("phi")), "theta": _finite(sig.get("theta")),
                              "selector": sig.get("selector"), "valid": sig.get("valid"), "reason": sig.get("reason")}
        st = latest.get(topics.SYNERGY_STATUS)
        if st:
            out["synergy"] = {"mode": st.get("mode"), "limit": st.get("limit"), "scale": _finite(st.get("scale")),
                              "reason": st.get("reason")}
        js = latest.get(topics.JOINT_STATE)
        if js:
            q = [_finite(x) for x in js.get("position", [])]
            out["joints"] = q
            if len(q) == 5 and all(x is not None for x in q):
                out["arm_points"] = self._points(q)
        sp = latest.get(topics.SETPOINT)
        if sp:
            out["setpoint"] = {"velocity": [_finite(x) for x in sp.get("velocity", [])], "zero": sp.get("zero")}
        return out

    def _points(self, q) -> list:
        from armbridge.synergy.geometry import frames

        pos, rot = frames(q, self.geometry)
        hand = pos[6] + HAND_DRAWN_M * rot[6][:, 0]   # the hand points along its frame's x axis
        return [[0.0, 0.0, 0.0]] + [[round(float(v), 4) for v in p] for p in (*pos[:6], hand)]

    def calibrate(self, what: str, body: dict) -> dict:
        """A calibration step from the page: start {auto}, next, cancel, write {digest}. CalibrationRefused
        says why not."""
        cal = self.calibration
        if what == "start":
            self.snapshot()
            cal.start(bool(body.get("auto")), self.guard_state)
        elif what == "next":
            cal.next()
        elif what == "cancel":
            cal.cancel()
        elif what == "write":
            path = cal.write(str(body.get("digest", "")))
            log.warning("calibration written to %s (previous version kept as %s.bak)", path, Path(path).name)
        else:
            raise ValueError(what)
        return cal.snapshot()

    def command(self, what: str) -> dict:
        """"arm", "disarm" or "stop" over the operator link; the daemon's verdict. STOP is a disarm sent at
        once whatever the page believes (the daemon obeys a disarm from any sender, in any state)."""
        if what not in ("arm", "disarm", "stop"):
            raise ValueError(what)
        reply = self.operator.command(what == "arm")
        self.last_command = {"what": what, "time": time.time(), **reply}
        log.info("%s: %s", what, reply)
        return self.last_command

    # -- recordings --------------------------------------------------------------------------------
    def recordings(self) -> list[dict]:
        if not self.logs_dir.is_dir():
            return []
        out = []
        for p in sorted(self.logs_dir.glob("*.mcap"), key=lambda p: p.stat().st_mtime, reverse=True):
            st = p.stat()
            out.append({"name": p.name, "bytes": st.st_size, "mtime": st.st_mtime})
        return out

    def _recording(self, name: str) -> Path:
        # only a name the listing shows: no path reaches outside the logs folder
        if name not in {r["name"] for r in self.recordings()}:
            raise FileNotFoundError(name)
        return self.logs_dir / name

    def report(self, name: str, cache_dir: Path) -> dict:
        """`armbridge analyze`'s figures (text and JSON) and plots of one recording, cached by mtime."""
        from armbridge.offline import analysis

        path = self._recording(name)
        key = (name, path.stat().st_mtime, path.stat().st_size)
        with self._report_lock:
            if key in self._reports:
                return self._reports[key]
            session = analysis.load_for_analysis(path, plots=True)
            result = analysis.analyze(session)
            out_dir = cache_dir / Path(name).stem
            out_dir.mkdir(parents=True, exist_ok=True)
            plots = analysis.make_plots(session, result, out_dir, Path(name).stem)
            rep = {"name": name, "text": analysis.format_text(result), "figures": result,
                   "plots": {k: f"/api/recordings/{name}/plots/{Path(v).name}" for k, v in plots.items()}}
            self._reports[key] = rep
            return rep


# ---- HTTP ------------------------------------------------------------------------------------------------
def _static(name: str) -> bytes:
    return resources.files("armbridge.console").joinpath("static", name).read_bytes()


def connection_cap() -> int:
    """MAX_CONNECTIONS, or half this process's descriptor limit if that is lower: the rest is the
    console's own (the operator link, the live feed, the recordings it reads)."""
    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    return MAX_CONNECTIONS if soft == resource.RLIM_INFINITY else max(8, min(MAX_CONNECTIONS, soft // 2))


class ConsoleServer(ThreadingHTTPServer):
    """The console's HTTP server: a thread per connection, at most `max_connections` of them.

    Any local process can connect to a loopback port, with or without the access key. Idle or half-sent
    connections (a slowloris) would otherwise each hold a thread and a descriptor until the console could
    accept no more, and the operator's STOP could not reach it. So a connection that has not yet shown the
    access key is evictable: when the console is full, the oldest such one is closed to make room, and the
    operator's own connections (the page's event stream among them) are never closed for a stranger's."""

    daemon_threads = True
    # the kernel's accept queue: a burst of strangers' connects must not overflow it, or the operator's
    # SYN is dropped and retried a second later (measured: 1.0 s with 128, 0.3 s worst with 1024)
    request_queue_size = 1024

    def __init__(self, addr: tuple[str, int], console: Console, cache_dir: Path,
                 max_connections: int | None = None) -> None:
        super().__init__(addr, Handler)
        self.console, self.cache_dir = console, cache_dir
        self.token = secrets.token_urlsafe(32)
        self.access_key = secrets.token_urlsafe(24)   # in the printed URL only: who started it can open it
        host, port = self.server_address[:2]
        self.hosts = {f"{h}:{port}" for h in (host, "127.0.0.1", "localhost", "[::1]")}
        self.origins = {f"http://{h}" for h in self.hosts}
        self.max_connections = max_connections or connection_cap()
        self._conns: dict = {}   # socket -> has shown the access key; in accept order, so the first is the oldest
        self._conns_lock = threading.Lock()
        self.evicted = 0         # connections without the key closed to make room
        self.turned_away = 0     # connections refused: every slot held by the key's holders
        self.ratelog = RateLimitedLog(log, burst=20)   # a flood of strangers must not flood the log too

    def process_request(self, request, client_address) -> None:
        victim, full = None, False
        with self._conns_lock:
            if len(self._conns) >= self.max_connections:
                victim = next((sock for sock, trusted in self._conns.items() if not trusted), None)
                if victim is None:
                    full = True
                else:
                    del self._conns[victim]
            if not full:
                self._conns[request] = False
        if full:
            self.turned_away += 1
            self.ratelog(logging.WARNING, "full", "connection from %s refused: all %d connections are the "
                         "operator's", client_address[0], self.max_connections)
            self.shutdown_request(request)
            return
        if victim is not None:
            self.evicted += 1
            self.ratelog(logging.WARNING, "evict", "console full (%d connections): closed the oldest one "
                         "without the access key", self.max_connections)
            try:
                victim.shutdown(socket.SHUT_RDWR)   # its thread wakes, ends and closes it
            except OSError:
                pass
        super().process_request(request, client_address)

    def shutdown_request(self, request) -> None:
        with self._conns_lock:
            self._conns.pop(request, None)
        super().shutdown_request(request)

    def trust(self, request) -> None:
        """`request`'s connection has shown the access key: it is the operator's, never evicted."""
        with self._conns_lock:
            if request in self._conns:
                self._conns[request] = True


class Handler(BaseHTTPRequestHandler):
    server: ConsoleServer
    protocol_version = "HTTP/1.1"
    timeout = REQUEST_TIMEOUT_S   # on every read and write: an idle or stalled peer lets its thread go

    def log_message(self, fmt, *args) -> None:
        log.debug("%s %s", self.address_string(), fmt % args)

    def _send(self, status: int, body: bytes, ctype: str = "application/json", extra: dict | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Frame-Options", "DENY")   # no other page frames the console and clicks STOP/ARM
        self.send_header("Content-Security-Policy", "default-src 'self'; img-src 'self' data:; frame-ancestors 'none'")
        for k, v in (extra or {}).items():
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(body)

    def _json(self, obj, status: int = 200) -> None:
        self._send(status, json.dumps(obj, allow_nan=False, default=str).encode())

    def _host_ok(self) -> bool:
        # DNS rebinding: a foreign name that resolves to this address is another site, refused
        return self.headers.get("Host", "") in self.server.hosts

    def _same(self, given: str, secret: str) -> bool:
        return secrets.compare_digest(given.encode("utf-8", "surrogateescape"), secret.encode())

    def _has_access(self) -> bool:
        """The request carries the access key in the console's cookie (set from the printed URL)."""
        jar = SimpleCookie()
        try:
            jar.load(self.headers.get("Cookie", ""))
        except CookieError:
            return False
        morsel = jar.get(ACCESS_COOKIE)
        if morsel is None or not self._same(morsel.value, self.server.access_key):
            return False
        self.server.trust(self.connection)
        return True

    def _refuse_access(self) -> None:
        self.server.console.refused += 1
        self.server.ratelog(logging.WARNING, "no-key", "request refused: no access key (%s %s from %s)",
                            self.command, urlsplit(self.path).path, self.address_string())
        self._json({"error": "open the URL `armbridge console` printed: it carries the access key"},
                   HTTPStatus.UNAUTHORIZED)

    def do_GET(self) -> None:  # noqa: N802 (http.server's name)
        if not self._host_ok():
            return self._json({"error": "unknown Host"}, HTTPStatus.FORBIDDEN)
        split = urlsplit(self.path)
        path = split.path
        key = parse_qs(split.query).get("key", [""])[0]
        if key:
            if not self._same(key, self.server.access_key):
                return self._refuse_access()
            self.server.trust(self.connection)
            # trade the key for a cookie and take it out of the address bar (and the browser's history)
            return self._send(HTTPStatus.SEE_OTHER, b"", "text/plain", {
                "Location": path or "/",
                "Set-Cookie": f"{ACCESS_COOKIE}={self.server.access_key}; Path=/; HttpOnly; SameSite=Strict"})
        if not self._has_access() and not path.startswith("/static/"):
            return self._refuse_access()
        c = self.server.console
        try:
            if path in ("/", "/index.html"):
                page = _static("index.html").replace(b"{{TOKEN}}", self.server.token.encode())
                return self._send(200, page, STATIC_TYPES[".html"])
            if path.startswith("/static/"):
                name = path[len("/static/"):]
                if "/" in name or name.startswith(".") or Path(name).suffix not in STATIC_TYPES:
                    return self._json({"error": "not found"}, HTTPStatus.NOT_FOUND)
                return self._send(200, _static(name), STATIC_TYPES[Path(name).suffix])
            if path == "/api/state":
                return self._json(c.snapshot())
            if path == "/api/events":
                return self._events()
            if path == "/api/recordings":
                return self._json(c.recordings())
            if path == "/api/calibration/config.toml":
                snap = c.calibration.snapshot()
                if snap["phase"] not in ("done", "written"):
                    return self._json({"error": f"no calibration result (calibration {snap['phase']})"},
                                      HTTPStatus.NOT_FOUND)
                return self._send(200, c.calibration.text.encode(), "application/toml",
                                  {"Content-Disposition": 'attachment; filename="calibrated.toml"'})
            parts = [unquote(p) for p in path.split("/")[1:]]
            if len(parts) == 4 and parts[:2] == ["api", "recordings"] and parts[3] == "report":
                return self._json(c.report(parts[2], self.server.cache_dir))
            if len(parts) == 5 and parts[:2] == ["api", "recordings"] and parts[3] == "plots":
                c._recording(parts[2])
                f = self.server.cache_dir / Path(parts[2]).stem / parts[4]
                if "/" in parts[4] or f.suffix != ".png" or not f.is_file():
                    raise FileNotFoundError(parts[4])
                return self._send(200, f.read_bytes(), "image/png")
        except (FileNotFoundError, OSError) as err:
            return self._json({"error": f"not found: {err}"}, HTTPStatus.NOT_FOUND)
        except Exception as err:  # a damaged recording: said on the page
            log.warning("%s: %s", path, err)
            return self._json({"error": f"{type(err).__name__}: {err}"}, HTTPStatus.INTERNAL_SERVER_ERROR)
        return self._json({"error": "not found"}, HTTPStatus.NOT_FOUND)

    def do_POST(self) -> None:  # noqa: N802
        origin = self.headers.get("Origin")
        if self._host_ok() and not self._has_access():
            return self._refuse_access()
        if not self._host_ok() or (origin is not None and origin not in self.server.origins) or \
                not self._same(self.headers.get("X-Console-Token", ""), self.server.token):
            # another page (or a script without the page's token) may not command the rig
            self.server.console.refused += 1
            self.server.ratelog(logging.WARNING, "foreign", "command refused: not from the console's own page "
                                "(Host %r, Origin %r)", self.headers.get("Host"), origin)
            return self._json({"error": "forbidden: not the console's own page"}, HTTPStatus.FORBIDDEN)
        path = urlsplit(self.path).path
        what = path[len("/api/"):] if path.startswith("/api/") else ""
        if what.startswith("calibration/"):
            return self._calibration(what[len("calibration/"):])
        if what not in ("arm", "disarm", "stop"):
            return self._json({"error": "not found"}, HTTPStatus.NOT_FOUND)
        return self._json(self.server.console.command(what))

    def _calibration(self, what: str) -> None:
        from armbridge.console.calibration import CalibrationRefused

        if what not in ("start", "next", "cancel", "write"):
            return self._json({"error": "not found"}, HTTPStatus.NOT_FOUND)
        try:
            n = int(self.headers.get("Content-Length") or 0)
            body = json.loads(self.rfile.read(n) or b"{}") if 0 <= n <= 4096 else None
            if not isinstance(body, dict):
                raise ValueError("expected a JSON object of at most 4096 bytes")
        except ValueError as err:
            return self._json({"error": f"bad request: {err}"}, HTTPStatus.BAD_REQUEST)
        try:
            return self._json(self.server.console.calibrate(what, body))
        except CalibrationRefused as err:
            return self._json({"error": str(err)}, HTTPStatus.CONFLICT)

    def _events(self) -> None:
        self.send_response(200)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.send_header("Connection", "close")
        self.end_headers()
        self.close_connection = True
        try:
            while True:
                data = json.dumps(self.server.console.snapshot(), allow_nan=False, default=str)
                self.wfile.write(f"data: {data}\n\n".encode())
                self.wfile.flush()
                time.sleep(EVENT_PERIOD_S)
        except (BrokenPipeError, ConnectionResetError, OSError):
            return  # the page went away


# ---- the command ---------------------------------------------------------------------------------------
def parse_listen(text: str) -> tuple[str, int]:
    host, sep, port = (text or "").rpartition(":")
    try:
        if not sep:
            raise ValueError
        p = int(port)
        if not 0 <= p <= 65535:
            raise ValueError
    except ValueError:
        raise ValueError(f"--listen {text!r}: expected HOST:PORT, e.g. {DEFAULT_LISTEN}") from None
    return host.strip("[]") or "127.0.0.1", p


def cli(argv: list[str], prog: str = "armbridge console") -> int:
    from armbridge.config import ConfigError, load_config
    from armbridge.daemon.cli import setup_logging
    from armbridge.daemon.operator import resolve_target

    ap = argparse.ArgumentParser(prog=prog, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--operator", metavar="URL", help="the daemon's operator link (default: [links] operator of "
                    "--config as a client reaches it, else udp://127.0.0.1:14560)")
    ap.add_argument("--live", metavar="URL", default=DEFAULT_LIVE,
                    help=f"the daemon's view-only Foxglove feed, `armbridge run --foxglove` (default {DEFAULT_LIVE})")
    ap.add_argument("--listen", metavar="HOST:PORT", default=DEFAULT_LISTEN, help=f"serve the page here (default {DEFAULT_LISTEN})")
    ap.add_argument("--config", metavar="FILE", help="the daemon's TOML config: signing key, operator link, "
                    "limits, neutral band, logs folder (default: built-in simulator defaults)")
    ap.add_argument("--key-file", metavar="PATH", help="sign with this key (default: [signing] key_file of --config)")
    ap.add_argument("--logs", metavar="DIR", help="recordings folder (default: [recording] dir of --config, logs/)")
    ap.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    try:
        config = load_config(args.config)
        url, signing = resolve_target(args.operator, args.config, args.key_file)
        host, port = parse_listen(args.listen)
    except (ConfigError, ValueError, OSError) as err:
        print(f"{prog}: {err}", file=sys.stderr)
        return 2
    if host not in ("127.0.0.1", "localhost", "::1"):
        log.warning("--listen %s: the console is reachable from other machines; anyone who can load its page "
                    "can arm the rig with this link's authority", args.listen)
    import tempfile

    cache = Path(tempfile.mkdtemp(prefix="armbridge-console-"))
    operator = OperatorClient(url, signing).start()
    live = LiveClient(args.live).start()
    console = Console(config, operator, live, Path(args.logs or config.recording.dir),
                      Path(args.config) if args.config else None)
    try:
        server = ConsoleServer((host, port), console, cache)
    except OSError as err:
        print(f"{prog}: cannot listen on {args.listen}: {err}", file=sys.stderr)
        return 2
    h, p = server.server_address[:2]
    import signal  # before the URL is out: a SIGTERM from then on is a clean stop (the cache removed)
    signal.signal(signal.SIGTERM, lambda *_: threading.Thread(target=server.shutdown, daemon=True).start())
    # the access key is in this line only (not in any process's arguments): paste it into the browser
    print(f"console: http://{h}:{p}/?key={server.access_key}", flush=True)
    log.info("operator link %s (%s), live feed %s", url, "signed" if signing else "unsigned", args.live)
    try:
        server.serve_forever(poll_interval=0.2)
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
        operator.stop()
        live.stop()
        shutil.rmtree(cache, ignore_errors=True)   # the reports' plots: this process's only
    return 0
