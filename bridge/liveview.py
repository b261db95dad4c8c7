"""A decimated live view of the running daemon in Rerun (`armbridge run --rerun ADDR`). docs/liveview.md.

ADDR grammar:
    rerun+http://HOST:PORT/proxy   connect to a running viewer (gRPC), e.g. rerun+http://127.0.0.1:9876/proxy
    spawn                          start a viewer process and connect to it
    PATH.rrd                       save to a file (open later with `rerun PATH.rrd`)

The control thread calls `offer(t_ns, q, out)` every tick: one append to a bounded deque, never a lock,
never I/O; when the deque is full the oldest tick is dropped and counted. A background thread takes
the ticks, keeps one per 1/rate_hz of *tick* time (so a burst of ticks is still <= rate_hz of data) and
logs it with the Rerun SDK. Any Rerun failure (no viewer, bad path, SDK missing) is logged once and the
view disables itself; the control loop never notices.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger("armbridge.liveview")

#: entity paths written (docs/liveview.md)
ENTITIES = ("arm/segments", "arm/wrist", "arm/wrist_trail", "arm/hand", "arm/velocity",
            "signals/u1", "signals/u2", "signals/u3", "signals/v_w", "signals/phi", "signals/theta",
            "synergy/scale", "synergy/mode", "joints/gamma_s", "joints/beta_s", "joints/alpha_s",
            "joints/gamma_e", "joints/gamma_w", "setpoint/S1", "setpoint/S2", "setpoint/S3",
            "setpoint/E", "setpoint/W", "setpoint/S4")
JOINT_NAMES = ("gamma_s", "beta_s", "alpha_s", "gamma_e", "gamma_w")
SLOT_NAMES = ("S1", "S2", "S3", "E", "W", "S4")
HAND_ARROW_M = 0.1
FLUSH_TIMEOUT_S = 1.0
PROBE_TIMEOUT_S = 1.0


class LiveViewError(ValueError):
    """An ADDR that is not one of the grammar's forms."""


@dataclass(frozen=True)
class Target:
    kind: str   # "connect", "spawn", "save"
    where: str  # URL or path ("" for spawn)


def parse_addr(addr: str) -> Target:
    """ADDR -> Target; LiveViewError when it is none of the forms in the module header."""
    a = (addr or "").strip()
    if a == "spawn":
        return Target("spawn", "")
    if a.startswith(("rerun://", "rerun+http://", "rerun+https://")):
        return Target("connect", a)
    if a.lower().endswith(".rrd"):
        return Target("save", a)
    raise LiveViewError(f"--rerun {addr!r}: expected rerun+http://HOST:PORT/proxy, 'spawn' or a path ending "
                        "in .rrd")


def _probe(url: str) -> None:
    """Raise OSError unless something accepts TCP connections at the URL's host:port."""
    import socket
    from urllib.parse import urlsplit

    u = urlsplit(url.replace("rerun+", "", 1).replace("rerun://", "http://", 1))
    port = u.port or 9876
    with socket.create_connection((u.hostname or "127.0.0.1", port), timeout=PROBE_TIMEOUT_S):
        pass


@dataclass(frozen=True)
class LiveViewStats:
    offered: int
    dropped: int       # the deque was full: the oldest tick was discarded
    decimated: int     # taken but inside the 1/rate_hz window of the last logged tick
    logged: int
    disabled: str      # "" or why the view stopped


class LiveView:
    """Decimated live 3D arm, wrist trail, hand arrow and time series, logged off the control thread."""

    def __init__(self, addr: str, geometry, *, rate_hz: float = 30.0, trail_s: float = 10.0,
                 queue_len: int = 4096, application_id: str = "armbridge-live") -> None:
        self.target = parse_addr(addr)
        if not 0 < rate_hz <= 1000:
            raise LiveViewError(f"rate_hz must be within (0, 1000], got {rate_hz}")
        self.geometry = geometry
        self.period_ns = int(1e9 / rate_hz)
        self.application_id = application_id
        self._q: collections.deque = collections.deque(maxlen=int(queue_len))
        self._maxlen = int(queue_len)
        self._trail = collections.deque(maxlen=max(2, int(trail_s * rate_hz)))
        self.offered = 0
        self.dropped = 0
        self.decimated = 0
        self.logged = 0
        self.disabled = ""
        self._enabled = True
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._last_t = None
        self._last_mode = None
        self._rec = None
        self._thread = threading.Thread(target=self._run, name="liveview", daemon=True)
        self._thread.start()

    # -- control thread ------------------------------------------------------------------------------
    def offer(self, t_ns: int, q, out) -> None:
        """Hand one tick to the view: O(1), never blocks (oldest dropped and counted when full)."""
        if not self._enabled:
            return
        self.offered += 1
        if len(self._q) == self._maxlen:
            self.dropped += 1  # deque(maxlen) discards the oldest on append
        self._q.append((t_ns, q, out))

    def close(self, timeout_s: float = 3.0) -> None:
        """Log what is queued (decimated), flush and close the sink. Idempotent."""
        self._stop.set()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.warning("live view: worker did not stop within %.1f s", timeout_s)
        log.info("live view: %s", self.stats)

    @property
    def stats(self) -> LiveViewStats:
        return LiveViewStats(self.offered, self.dropped, self.decimated, self.logged, self.disabled)

    # -- worker --------------------------------------------------------------------------------------
    def _disable(self, what: str, err: BaseException) -> None:
        if self._enabled:
            self.disabled = f"{what}: {type(err).__name__}: {err}"
            log.warning("live view disabled (%s); the daemon carries on without it", self.disabled)
        self._enabled = False
        self._q.clear()

    def _open(self):
        import rerun as rr

        rec = rr.RecordingStream(self.application_id)
        t = self.target
        if t.kind == "save":
            Path(t.where).parent.mkdir(parents=True, exist_ok=True)
            rec.save(t.where)
        elif t.kind == "connect":
            _probe(t.where)  # the SDK would buffer forever for a viewer that is not there
            rec.connect_grpc(t.where)
        else:
            rec.spawn(connect=True)
        rec.log("arm", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)  # body frame: z up
        return rr, rec

    def _run(self) -> None:
        try:
            rr, self._rec = self._open()
        except Exception as err:  # no viewer, no SDK, unwritable path: never the daemon's problem
            self._disable("opening the Rerun sink", err)
            return
        try:
            while True:
                stopping = self._stop.wait(0.01)
                self._drain(rr)
                if stopping:
                    break
            try:
                self._rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
            except RuntimeError as err:  # the viewer went away: what is unsent is lost, nothing else
                log.warning("live view: flush at close: %s", err)
            if self.target.kind == "save":
                self._rec.disconnect()  # writes the .rrd's footer
        except Exception as err:
            self._disable("logging to Rerun", err)

    def _drain(self, rr) -> None:
        q = self._q
        while q and self._enabled:
            t_ns, joints, out = q.popleft()
            if self._last_t is not None and t_ns - self._last_t < self.period_ns:
                self.decimated += 1
                continue
            self._last_t = t_ns
            self._log_tick(rr, t_ns, joints, out)
            self.logged += 1

    def _log_tick(self, rr, t_ns: int, joints, out) -> None:
        from armbridge.synergy import frames

        rec = self._rec
        rec.set_time("time", timestamp=np.datetime64(int(t_ns), "ns"))
        qa = np.asarray(joints, dtype=float)
        if qa.shape == (5,) and np.all(np.isfinite(qa)):
            pos, rot = frames(qa, self.geometry)
            chain = pos[:6]  # s1 .. wrist (the hand frame sits at the wrist)
            wrist = pos[5]
            self._trail.append(wrist)
            rec.log("arm/segments", rr.LineStrips3D([chain]))
            rec.log("arm/wrist", rr.Points3D([wrist], radii=0.01))
            rec.log("arm/wrist_trail", rr.LineStrips3D([np.asarray(self._trail)]))
            rec.log("arm/hand", rr.Arrows3D(origins=[wrist], vectors=[rot[6][:, 0] * HAND_ARROW_M]))
            wv = np.asarray(getattr(out, "wrist_velocity", (math.nan,) * 3), dtype=float)
            if wv.shape == (3,) and np.all(np.isfinite(wv)):
                rec.log("arm/velocity", rr.Arrows3D(origins=[wrist], vectors=[wv]))
            for name, v in zip(JOINT_NAMES, qa):
                rec.log(f"joints/{name}", rr.Scalars(float(v)))
        if out is None:
            return
        u = tuple(getattr(out, "u", ()) or ())
        for i, v in enumerate(u[:3]):
            rec.log(f"signals/u{i + 1}", rr.Scalars(float(v)))
        for name in ("v_w", "phi", "theta"):
            rec.log(f"signals/{name}", rr.Scalars(float(getattr(out, name, math.nan))))
        rec.log("synergy/scale", rr.Scalars(float(getattr(out, "scale", math.nan))))
        for name, v in zip(SLOT_NAMES, tuple(getattr(out, "qdot_cmd", ()) or ())):
            rec.log(f"setpoint/{name}", rr.Scalars(float(v)))
        mode = getattr(getattr(out, "mode", None), "name", str(getattr(out, "mode", "")))
        if mode != self._last_mode:
            text = mode if not getattr(out, "limit", "") else f"{mode} (limit: {out.limit})"
            rec.log("synergy/mode", rr.TextLog(text))
            self._last_mode = mode
