"""A minimal Foxglove WebSocket client (the `websockets` package): subscribes to every channel a server
advertises, or to those of the topics it is given, and returns its JSON messages decoded. The console
(armbridge.console) takes its live picture from the daemon's `--foxglove` server with it; it only ever
subscribes.

Protocol (foxglove.sdk.v1, the ws-protocol's JSON control messages): the server sends `serverInfo`, then
`advertise` with the channels (id, topic, encoding, schemaName, schema); the client sends `subscribe`
[{id, channelId}]; each message arrives as a binary frame: opcode 0x01, the subscription id (uint32 LE),
the log time (uint64 LE, ns), the payload.
"""

from __future__ import annotations

import json
import struct

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
_MESSAGE_DATA = 0x01
_HEAD = struct.Struct("<BIQ")


class FoxgloveClient:
    """One connection. `recv` handles the control messages and returns (topic, log_time_ns, message)."""

    def __init__(self, url: str, open_timeout_s: float = 2.0, topics: frozenset[str] | None = None) -> None:
        """`topics`: subscribe only to the channels of these topics (None: every channel). What is not
        subscribed is not sent: neither the server nor this process spends CPU on it."""
        from websockets.sync.client import connect

        self.url = url
        self.topics = topics
        # __enter__: the connection object itself, in websockets' older and newer APIs alike
        self._ws = connect(url, subprotocols=SUBPROTOCOLS, open_timeout=open_timeout_s,
                           max_size=2 ** 22).__enter__()
        self.server_info: dict = {}
        self.channels: dict[int, dict] = {}   # channel id -> its advertisement
        self.statuses: list[dict] = []        # the server's status messages (e.g. a refused request)

    def recv(self, timeout_s: float) -> tuple[str, int, object] | None:
        """The next data message (JSON payloads decoded), or None when none came within timeout_s (control
        messages in between are handled). Raises websockets' ConnectionClosed when the server goes away."""
        try:
            frame = self._ws.recv(timeout=timeout_s)
        except TimeoutError:
            return None
        if isinstance(frame, str):
            self._control(json.loads(frame))
            return None
        if len(frame) < _HEAD.size or frame[0] != _MESSAGE_DATA:
            return None
        _op, sub_id, log_time = _HEAD.unpack_from(frame)
        ch = self.channels.get(sub_id)
        if ch is None:
            return None
        payload = frame[_HEAD.size:]
        return ch["topic"], log_time, (json.loads(payload) if ch.get("encoding") == "json" else bytes(payload))

    def _control(self, msg: dict) -> None:
        op = msg.get("op")
        if op == "serverInfo":
            self.server_info = msg
        elif op == "advertise":
            new = [c for c in msg.get("channels", []) if c["id"] not in self.channels
                   and (self.topics is None or c.get("topic") in self.topics)]
            for c in new:
                self.channels[c["id"]] = c
            if new:  # the subscription id is the channel id: one subscription per channel
                self._ws.send(json.dumps({"op": "subscribe",
                                          "subscriptions": [{"id": c["id"], "channelId": c["id"]} for c in new]}))
        elif op == "unadvertise":
            for cid in msg.get("channelIds", []):
                self.channels.pop(cid, None)
        elif op == "status":
            self.statuses.append(msg)

    def send_raw(self, data: str | bytes) -> None:
        """Send a frame as it is (tests: what a hostile client could send)."""
        self._ws.send(data)

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> "FoxgloveClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
