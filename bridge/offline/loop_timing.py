"""The control loop as the motor controller sees it, from the raw frames, and the floor the UART sets.

Pure (numpy over arrays, no I/O): `armbridge analyze` and bench/bench_wire.py feed it the frames of a
recording (/mavlink/rx/arm, /mavlink/tx/arm); the tests feed it synthetic sequences.

The device's view: every ARM_JOINT_STATE k says which set-point the controller last applied
(`setpoint_seq`), and every ARM_SETPOINT says which state it answered (`state_seq`). So the lag of
state k is k - (the state answered by the set-point in force when k was sampled), in periods: 1 when
the host's answer to each state arrived before the next one was sampled, the best a loop closed over a
link can do. A state that no set-point ever answered is a miss ("skipped" when the host received it,
"lost" when it never arrived). Unlike the daemon's receive -> send latency, this counts time in OS
buffers, USB adapters and the wire, and the states the host dropped.

The floor (`loop_floor`): for a rate and baud, the shortest lag the line allows: the state's bytes
down, the host's time, the set-point's bytes up (8N1: 10 bits a byte), rounded up to whole periods.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Sequence

import numpy as np

from armbridge.drivers import armlink, codec, dialect
from armbridge.drivers.names import MOTOR_CONTROLLER

LAG_HISTOGRAM_MAX = 10       # lag counts are kept one by one up to this many periods, the rest in ">10"
_NP_CODES = {"Q": "u8", "q": "i8", "I": "u4", "i": "i4", "H": "u2", "h": "i2", "B": "u1", "b": "i1",
             "f": "f4", "d": "f8"}


# ----------------------------------------------------------------------------------------------------
# Frames -> columns


def payload_dtype(cls) -> np.dtype:
    """The numpy record type of a dialect message's payload, in wire order (from the generated class)."""
    fmt = cls.native_format.decode()[1:]  # "<QQifIIB": one code per field, arrays by array_lengths
    fields = []
    for name, code, n in zip(cls.ordered_fieldnames, fmt, cls.array_lengths):
        fields.append((name, "<" + _NP_CODES[code], (n,)) if n else (name, "<" + _NP_CODES[code]))
    dt = np.dtype(fields)
    assert dt.itemsize == cls.unpacker.size, (cls.msgname, dt.itemsize, cls.unpacker.size)
    return dt


def decode_frames(frames: Sequence[bytes], msg_id: int, src: tuple[int, int] | None = MOTOR_CONTROLLER):
    """The frames of one message type among raw MAVLink 2 frames (recorded accepted frames: CRC and
    signature already checked), vectorised: (records, index) with records a numpy record array of the
    payload (trailing-zero truncation undone) and index the positions in `frames`. `src`: keep only
    frames from this (sysid, compid)."""
    cls = armlink.mavlink_map[msg_id]
    dt = payload_dtype(cls)
    n = len(frames)
    if n == 0:
        return np.zeros(0, dt), np.zeros(0, np.int64)
    lens = np.fromiter(map(len, frames), np.int64, n)
    # zero padding past the end: a short (hostile) frame's header reads stay inside the array
    blob = np.frombuffer(b"".join(frames) + bytes(16), np.uint8)
    off = np.concatenate([[0], np.cumsum(lens)[:-1]])
    ok = lens >= dialect.MAVLINK2_HEADER + dialect.MAVLINK2_CRC
    h = codec.parse_headers(blob, np.where(ok, off, 0))
    ok &= (h.magic == codec.V2) & (h.msgid == msg_id)
    if src is not None:
        ok &= (h.sysid == src[0]) & (h.compid == src[1])
    idx = np.nonzero(ok)[0]
    plen = h.length[idx]
    width = dt.itemsize
    col = np.arange(width)
    # gather each payload into a zero-padded row (MAVLink 2 drops trailing zero bytes on the wire)
    src_pos = off[idx, None] + dialect.MAVLINK2_HEADER + np.minimum(col[None, :], np.maximum(plen[:, None] - 1, 0))
    src_pos = np.minimum(src_pos, len(blob) - 1)
    rows = np.where(col[None, :] < plen[:, None], blob[src_pos], 0).astype(np.uint8)
    return np.ascontiguousarray(rows).view(dt).reshape(len(idx)), idx


# ----------------------------------------------------------------------------------------------------
# The floor


@dataclass(frozen=True)
class LoopFloor:
    """The shortest loop the line allows at one rate and baud (see `loop_floor`)."""

    rate_hz: float
    baud: int
    period_us: float
    state_us: float            # the state frame's bytes down (plus the transducer's when sent ahead of it)
    host_us: float             # the host's receive -> send time it was given (measured)
    setpoint_us: float         # the set-point frame's bytes up
    round_trip_us: float       # state_us + host_us + setpoint_us
    lag_periods: int | None    # ceil(round trip / period), at least 1; None when the line cannot carry the stream
    down_line_share: float     # (state + transducer) bytes per period / what the line carries in a period
    up_line_share: float       # set-point bytes per period / line capacity

    @property
    def lag_ms(self) -> float | None:
        return None if self.lag_periods is None else self.lag_periods * self.period_us / 1e3

    def as_dict(self) -> dict:
        d = asdict(self)
        d["lag_ms"] = self.lag_ms
        return d

    def describe(self) -> str:
        lag = "the line cannot carry the stream" if self.lag_periods is None else \
            f"lag >= {self.lag_periods} period{'s' if self.lag_periods > 1 else ''} ({self.lag_ms:.2f} ms)"
        return (f"floor {lag}: round trip {self.round_trip_us:.0f} us = state {self.state_us:.0f} + host "
                f"{self.host_us:.0f} + set-point {self.setpoint_us:.0f} us, period {self.period_us:.0f} us "
                f"({self.rate_hz:g} Hz, {self.baud} baud)")


def frame_sizes(signed: bool = False) -> dict[str, int]:
    """Bytes on the wire of the loop's frames (full payload, MAVLink 2 header and CRC, + signature)."""
    return {"state": dialect.frame_size("ARM_JOINT_STATE", signed),
            "transducer": dialect.frame_size("ARM_TRANSDUCER", signed),
            "setpoint": dialect.frame_size("ARM_SETPOINT", signed)}


def loop_floor(rate_hz: float, baud: int, state_bytes: int, transducer_bytes: int, setpoint_bytes: int,
               host_s: float, *, transducer_ahead: bool = False,
               bits_per_byte: int = dialect.BITS_PER_BYTE_8N1) -> LoopFloor:
    """The shortest possible lag, in periods, of a loop closed over a UART: state k's last byte reaches
    the host state_bytes·bits/baud after it was sampled, the host answers in host_s, the set-point's last
    byte reaches the controller setpoint_bytes·bits/baud later; the answer counts for state k+1 only if
    all of that fits in one period, else for k + ceil(round trip / period). The transducer frame shares
    the line down: it delays the state only when it is sent ahead of it (`transducer_ahead`; the
    simulator sends it after), and with the state it must fit in a period or the line backs up
    (lag_periods None). Pure."""
    if not (rate_hz > 0 and baud > 0 and host_s >= 0 and bits_per_byte > 0):
        raise ValueError(f"loop_floor needs rate_hz > 0, baud > 0, host_s >= 0 (got {rate_hz}, {baud}, {host_s})")
    byte_us = bits_per_byte * 1e6 / baud
    period_us = 1e6 / rate_hz
    state_us = (state_bytes + (transducer_bytes if transducer_ahead else 0)) * byte_us
    setpoint_us = setpoint_bytes * byte_us
    host_us = host_s * 1e6
    rtt = state_us + host_us + setpoint_us
    down = (state_bytes + transducer_bytes) * byte_us / period_us
    up = setpoint_us / period_us
    lag = None if max(down, up) > 1.0 else max(1, math.ceil(rtt / period_us - 1e-9))
    return LoopFloor(float(rate_hz), int(baud), period_us, state_us, host_us, setpoint_us, rtt, lag, down, up)


# ----------------------------------------------------------------------------------------------------
# Lag, round trip, misses, watchdog


def _share(mask: np.ndarray) -> float | None:
    return float(mask.mean()) if len(mask) else None


def _q(x: np.ndarray, p: float) -> float | None:
    # the smallest value v with at least p % of the samples <= v (an integer lag stays an integer)
    return float(np.quantile(x, p / 100.0, method="inverted_cdf")) if len(x) else None


def _increase(v: np.ndarray) -> int:
    """Increase of a cumulative counter; a step down (device reboot) counts its new value."""
    if len(v) < 2:
        return 0
    d = np.diff(v)
    return int(np.where(d >= 0, d, v[1:]).sum())


def wire_lag(state_seq, state_t_dev_us, state_setpoint_seq, sp_seq, sp_state_seq, *, sp_state_t_dev_us=None,
             state_watchdog=None, status_watchdog_trips=None) -> dict:
    """Figures of the loop from the controller's side. Pure, vectorised.

    state_*: the controller's ARM_JOINT_STATE frames in receive order (seq, device time_usec,
    setpoint_seq; `state_watchdog` bool per state: any joint's WATCHDOG flag); sp_*: the host's
    ARM_SETPOINT frames in send order (seq, state_seq, and `sp_state_t_dev_us`: state_time_usec, the
    device time of the state answered, which gives the lag in ms on the device's clock; without it the
    lag in periods times the period); `status_watchdog_trips`: the
    ARM_CONTROLLER_STATUS counter, in receive order.

    Judged: states whose set-point in force is among the recorded ones (so not those before the host's
    first set-point was applied), up to the state after the last one the host answered (later states
    could not be answered: the host had stopped). lag = seq - state_seq of the set-point in force.
    Round trip (µs, device time): from a state to the first state showing its answer (or a later one)
    applied, an upper bound with one period's resolution (the frames tell in which period an answer was
    applied, not when within it). Misses, over the seq range the host answered: skipped = received and
    never answered, lost = never received.
    """
    s = np.asarray(state_seq, np.int64)
    t = np.asarray(state_t_dev_us, np.int64)
    a = np.asarray(state_setpoint_seq, np.int64)
    q = np.asarray(sp_seq, np.int64)
    r = np.asarray(sp_state_seq, np.int64)
    out: dict = {"states": int(len(s)), "setpoints": int(len(q))}
    out["period_us"] = None
    if len(s) >= 2:
        ds, dt = np.diff(s), np.diff(t)
        dt = dt[(ds == 1) & (dt > 0)]
        if len(dt):
            # the most common step: a controller (or simulator) that skipped periods it could not send
            # steps by several periods now and then, its clock by exactly one period otherwise
            vals, cnt = np.unique(dt, return_counts=True)
            out["period_us"] = float(vals[np.argmax(cnt)])
    period_us = out["period_us"]
    wd = np.zeros(len(s), bool) if state_watchdog is None else np.asarray(state_watchdog, bool)
    out["watchdog_states"] = int(wd.sum())
    out["watchdog_events"] = int(np.count_nonzero(wd[1:] & ~wd[:-1]) + (1 if len(wd) and wd[0] else 0))
    out["watchdog_trips"] = _increase(np.asarray(status_watchdog_trips, np.int64)) \
        if status_watchdog_trips is not None else None
    empty = {"judged": 0, "lag_periods": None, "lag_ms": None, "round_trip_us": None,
             "misses": {"skipped": 0, "lost": 0, "first_skipped": []}}
    if not len(s) or not len(q):
        out.update(empty)
        return out
    # answers only advance: a set-point sent after one that answered a newer state answers none (the
    # daemon's zero set-points at shutdown carry state_seq 0; taken for answers, the state after them
    # showed a lag as long as the whole run). The states they are in force for are not judged.
    not_answer = r < np.maximum.accumulate(r)
    out["not_answers"] = int(np.count_nonzero(not_answer))
    sp_t = None if sp_state_t_dev_us is None else np.asarray(sp_state_t_dev_us, np.int64)[~not_answer]
    q, r = q[~not_answer], r[~not_answer]
    # the set-point in force at each state -> the state it answered (the last one sent with that seq)
    order = np.argsort(q, kind="stable")
    qs, rs = q[order], r[order]
    last_of = np.r_[qs[1:] != qs[:-1], True]
    qs, rs = qs[last_of], rs[last_of]
    pos = np.minimum(np.searchsorted(qs, a), len(qs) - 1)
    found = qs[pos] == a
    answered = np.where(found, rs[pos], -1)
    answered_t = None if sp_t is None else sp_t[order][last_of][pos]
    first_ans, last_ans = int(r.min()), int(r.max())
    lag = s - answered
    judged = found & (lag >= 1) & (s <= last_ans + 1)
    out["inconsistent"] = int(np.count_nonzero(found & (lag < 1)))  # a reboot, or frames that lie
    lj = lag[judged]
    out["judged"] = int(len(lj))
    if len(lj):
        hist = np.bincount(np.minimum(lj, LAG_HISTOGRAM_MAX + 1))
        counts = {str(k): int(hist[k]) for k in range(1, min(len(hist), LAG_HISTOGRAM_MAX + 1)) if hist[k]}
        if len(hist) > LAG_HISTOGRAM_MAX + 1:
            counts[f">{LAG_HISTOGRAM_MAX}"] = int(hist[LAG_HISTOGRAM_MAX + 1])
        out["lag_periods"] = {"share_1": _share(lj == 1), "share_le2": _share(lj <= 2), "p50": _q(lj, 50),
                              "p99": _q(lj, 99), "p999": _q(lj, 99.9), "max": int(lj.max()), "counts": counts}
        lp = out["lag_periods"]
        if answered_t is not None:  # the age of the answer in force, on the device's clock
            ms = (t[judged] - answered_t[judged]) / 1e3
            out["lag_ms"] = {"p50": float(np.median(ms)), "p99": float(np.percentile(ms, 99)),
                             "p999": float(np.percentile(ms, 99.9)), "max": float(ms.max()), "source": "device time"}
        elif period_us is not None:
            out["lag_ms"] = {**{k: lp[k] * period_us / 1e3 for k in ("p50", "p99", "p999", "max")},
                             "source": "periods x period"}
        else:
            out["lag_ms"] = None
    else:
        out["lag_periods"] = out["lag_ms"] = None
    # round trip: first later state whose applied answer covers this one (running max: answers only advance)
    covered = np.maximum.accumulate(np.where(judged, answered, -1))
    in_range = (s >= first_ans) & (s <= last_ans)
    was_answered = np.isin(s, r)
    src = np.nonzero(in_range & was_answered)[0]
    m = np.searchsorted(covered, s[src], side="left")
    okm = (m < len(s)) & (m > src)
    src, m = src[okm], m[okm]
    rtt = (t[m] - t[src]).astype(np.float64)
    out["round_trip_us"] = None if not len(rtt) else {
        "p50": float(np.median(rtt)), "p99": float(np.percentile(rtt, 99)), "max": float(rtt.max()),
        "samples": int(len(rtt)), "resolution_us": period_us, "bound": "upper"}
    # misses over the answered range
    rec = np.unique(s[in_range])
    skipped = np.setdiff1d(rec, r, assume_unique=False)
    lost = (last_ans - first_ans + 1) - len(rec)
    out["misses"] = {"skipped": int(len(skipped)), "lost": int(max(lost, 0)),
                     "first_skipped": skipped[:10].tolist()}
    return out


def wire_lag_from_frames(rx_frames: Sequence[bytes], tx_frames: Sequence[bytes]) -> dict:
    """`wire_lag` of one link's raw frames: the controller's states and status in, the set-points out."""
    js, idx = decode_frames(rx_frames, armlink.MAVLINK_MSG_ID_ARM_JOINT_STATE)
    st, _ = decode_frames(rx_frames, armlink.MAVLINK_MSG_ID_ARM_CONTROLLER_STATUS)
    sp, _ = decode_frames(tx_frames, armlink.MAVLINK_MSG_ID_ARM_SETPOINT, src=None)
    wd = (js["flags"] & armlink.ARM_JOINT_FLAGS_WATCHDOG).any(axis=1) if len(js) else np.zeros(0, bool)
    out = wire_lag(js["seq"], js["time_usec"], js["setpoint_seq"], sp["seq"], sp["state_seq"],
                   sp_state_t_dev_us=sp["state_time_usec"], state_watchdog=wd, status_watchdog_trips=st["watchdog_trips"] if len(st) else None)
    out["signed"] = bool(len(idx) and codec.parse_header(rx_frames[idx[0]]).signed)
    return out
