"""The session live in Foxglove: `armbridge run --foxglove [HOST:PORT]` (docs/console.md "Foxglove live").

A Foxglove WebSocket server (the `foxglove-sdk` package) with one channel per typed topic of the
recording, each with the recording's own JSON Schema (armbridge.topics.SCHEMAS; /tf is the official
foxglove.FrameTransforms, so the 3D panel shows the arm). The control loop only writes into a
`LiveFeed` (armbridge.live.feed: one deque append per message); the thread `foxglove-live` takes what is
queued every 10 ms, decimates it, encodes it and logs it to the SDK, which sends it to each client from
its own threads with a bounded per-client backlog (oldest dropped): a slow or hostile client can hold
neither this thread nor the loop.

View only: the server advertises no capability (no client publish, parameters or services), so the SDK
answers any such request with an error status, and this module holds no reference to the daemon: nothing
a client sends can reach the loop, the supervisor or a link.
"""

from __future__ import annotations

import logging
import threading

import foxglove

from armbridge import topics
from armbridge.live.feed import DEFAULT_QUEUE_LEN, DEFAULT_RATE_HZ, LIVE_TOPICS, LiveFeed

log = logging.getLogger("armbridge.live")

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765  # Foxglove's default WebSocket connection
DEFAULT_ADDR = f"{DEFAULT_HOST}:{DEFAULT_PORT}"
DRAIN_PERIOD_S = 0.01
#: per-client backlog of the SDK (messages); at 30 Hz x 6 topics about 2 s
CLIENT_BACKLOG = 400


class LiveAddrError(ValueError):
    """A --foxglove address that is not HOST:PORT."""


def parse_addr(addr: str) -> tuple[str, int]:
    """"HOST:PORT", ":PORT" or "PORT" -> (host, port); port 0 asks the OS for a free one."""
    text = (addr or "").strip()
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = "", text
    host = host.strip("[]") or DEFAULT_HOST
    try:
        p = int(port)
    except ValueError:
        raise LiveAddrError(f"--foxglove {addr!r}: expected HOST:PORT, e.g. {DEFAULT_ADDR}") from None
    if not 0 <= p <= 65535:
        raise LiveAddrError(f"--foxglove {addr!r}: port {p} is outside 0..65535")
    return host, p


class FoxgloveLive(LiveFeed):
    """The daemon's live Foxglove server: a LiveFeed (the loop writes into it) plus the serving thread."""

    def __init__(self, addr: str = DEFAULT_ADDR, *, rate_hz: float = DEFAULT_RATE_HZ,
                 queue_len: int = DEFAULT_QUEUE_LEN, name: str = "armbridge") -> None:
        super().__init__(rate_hz=rate_hz, queue_len=queue_len)
        host, port = parse_addr(addr)
        if host not in ("127.0.0.1", "localhost", "::1"):
            log.warning("--foxglove %s: the session's data is served to anyone who reaches this address "
                        "(view only: nothing received there can move or arm the arm)", addr)
        self._ctx = foxglove.Context()
        self._channels = {}
        for topic in LIVE_TOPICS:
            s = topics.SCHEMAS[topic]
            self._channels[topic] = foxglove.Channel(
                topic, schema=foxglove.Schema(name=s.name, encoding=s.encoding, data=s.data),
                message_encoding=s.message_encoding, context=self._ctx)
        self._resend = threading.Event()
        self._latched: list = []   # [(t_ns, /bridge/state)]: the last transition and a later alarm
        # binds now: a port in use is a start-up error (exit 2), before any link opens
        self._server = foxglove.start_server(
            name=name, host=host, port=port, capabilities=[], server_listener=_Listener(self._resend),
            context=self._ctx, message_backlog_size=CLIENT_BACKLOG)
        self.port = self._server.port
        self.host = host
        self._stop = threading.Event()
        self.errors = 0
        self._thread = threading.Thread(target=self._run, name="foxglove-live", daemon=True)
        self._thread.start()
        log.info("Foxglove live on ws://%s:%d (view only, %.0f Hz)", host, self.port, 1e9 / self.period_ns)

    def _run(self) -> None:
        while True:
            stopping = self._stop.wait(DRAIN_PERIOD_S)
            try:
                self._serve()
            except Exception as err:  # a bad message is counted and logged, the viewer keeps going
                self.errors += 1
                if self.errors <= 10:
                    log.warning("Foxglove live: %s: %s", type(err).__name__, err)
            if stopping:
                return

    def _serve(self) -> None:
        state_ch = self._channels[topics.BRIDGE_STATE]
        if self._resend.is_set():
            # a late subscriber gets the current safety state now, not at the next transition: the last
            # transition, then the last alarm if one came after it
            self._resend.clear()
            for t_ns, message in self._latched:
                state_ch.log(topics.encode(message), log_time=t_ns)
        for topic, t_ns, message in self.take():
            if topic == topics.BRIDGE_STATE:
                event = message.get("event")
                if event == "alarm":
                    self._latched = [m for m in self._latched if m[1].get("event") != "alarm"] + [(t_ns, message)]
                elif event != "arm_refused":  # a refusal answers one request; the state and its reason stand
                    self._latched = [(t_ns, message)]
            self._channels[topic].log(topics.encode(message), log_time=t_ns)

    def close(self, timeout_s: float = 3.0) -> None:
        """Serve what is queued, stop the thread and the server. Idempotent, never raises."""
        self._stop.set()
        self._thread.join(timeout_s)
        try:
            self._server.stop()
        except Exception as err:
            log.warning("Foxglove live: stopping the server: %s", err)
        log.info("Foxglove live: %s", self.stats)


class _Listener(foxglove.ServerListener):
    """Only subscriptions are heard, and only to re-send the latched state; nothing else is implemented."""

    def __init__(self, resend: threading.Event) -> None:
        self._resend = resend

    def on_subscribe(self, client, channel) -> None:
        if channel.topic == topics.BRIDGE_STATE:
            self._resend.set()
