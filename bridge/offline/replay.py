"""Replay a recording through the synergy level's batch path and compare with what was sent.

    armbridge replay FILE [FILE ...]                 # bit-exact check; exit 1 on any divergence
    armbridge replay FILE --config other.toml --out DIR   # what-if: re-run with other settings, record it
    armbridge replay FILE --to URL [--rate X]       # feed the recorded patient stream to a live daemon

The recorded raw frames are re-decoded and fed, in the order they were received, through the same
`InputAssembler` the daemon uses; the ticks' inputs then go through `step_batch` in one call. For a
recording made by the same version with the same config the set-points must agree bit for bit;
otherwise the first divergence (tick, joint, size) is reported.

A what-if replay is open loop: the recorded arm motion came from the recorded commands, so the new
set-points are what the synergy level *would have commanded* at each recorded state.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from armbridge import topics
from armbridge.drivers import armlink
from armbridge.drivers.codec import parse_header
from armbridge.drivers.dialect import JOINT_SLOTS
from armbridge.drivers.names import MOTOR_CONTROLLER as CONTROLLER, TRANSDUCER_BOARD as TRANSDUCER


log = logging.getLogger("armbridge.replay")


@dataclass
class Ticks:
    """The per-tick inputs reconstructed from a recording's raw frames, as arrays (batch layout)."""

    batch: dict
    state_seq: np.ndarray
    rx_ns: np.ndarray
    q: np.ndarray
    frames_decoded: int = 0
    frames_bad: int = 0


@dataclass
class ReplayResult:
    ticks: int
    compared: int
    identical: bool
    first_divergence: dict | None = None   # tick, state_seq, joint, recorded, replayed, abs_diff
    max_abs_diff: float = 0.0
    diverging_ticks: int = 0
    wire_identical: bool | None = None     # float32 on the wire vs float32(replayed)
    notes: list = field(default_factory=list)
    outputs: dict | None = None


def _config_for(session, override: str | None):
    from armbridge.config import from_mapping, load_config

    if override:
        return load_config(override)
    text = session.config_toml
    if text:
        return from_mapping(tomllib.loads(text), source=f"{session.paths[0]} (recorded config)", text=text)
    return from_mapping({}, source="<defaults>")


def reconstruct_ticks(session, config, syn) -> Ticks:
    """Decode the recorded rx frames in receive order and assemble each tick's synergy inputs."""
    from armbridge.daemon.inputs import InputAssembler
    from armbridge.drivers.motor_controller import EncoderCalibration, decode_joint_state
    from armbridge.drivers.transducer_board import decode_transducer as decode_sample

    from armbridge.daemon.monitor import FRESH, RESTART, StreamFreshness

    cal = [EncoderCalibration(**asdict(config.encoders[n])) for n in JOINT_SLOTS]
    parsers: dict[str, armlink.MAVLink] = {}
    asm = InputAssembler()
    # the daemon's freshness rule, over the same frames and host times: only fresh samples are used
    dc = config.daemon
    fresh = dict(max_jump_s=dc.device_time_jump_s, restart_frames=dc.stream_restart_frames)
    fresh_state, fresh_sample = StreamFreshness("joint state", **fresh), StreamFreshness("transducer", **fresh)
    usable = (FRESH, RESTART)
    rows = {k: [] for k in ("dt_s", "q_measured", "qdot_measured", "s4_measured", "raw_channels",
                            "sample_age_s", "selector")}
    seqs, rxs = [], []
    ok = bad = 0
    frames = []  # (t_ns, link, msg, read id or None) of every decodable rx frame, in receive order
    signing_on = bool(config.signing.key_file)
    for t_ns, link, direction, data, read_id in session.iter_raw(read_ids=True):
        if direction != "rx" or link == "operator":
            continue
        mav = parsers.get(link)
        if mav is None:
            mav = parsers[link] = armlink.MAVLink(None, 0, 0)
            mav.robust_parsing = True
        try:
            msgs = mav.parse_buffer(bytes(data)) or []
        except Exception as err:  # a recorded frame that does not decode: count it, keep going
            bad += 1
            log.debug("undecodable recorded frame at %d: %s", t_ns, err)
            continue
        # with signing on the daemon acts on signed frames only (armbridge.daemon.authority.trusted; frames with a
        # bad signature never reach the recording): the unsigned ones it let through for liveness are
        # skipped here too. One recorded record holds one frame; its incompat flags say "signed".
        unsigned = signing_on and not ((h := parse_header(data)) is not None and h.signed)
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                bad += 1
                continue
            ok += 1
            if not unsigned:
                frames.append((t_ns, link, msg, read_id))
    for i, (t_ns, link, msg, _read) in enumerate(frames):
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        mid = msg.get_msgId()
        if mid == armlink.MAVLINK_MSG_ID_ARM_TRANSDUCER and src == TRANSDUCER:
            smp = decode_sample(msg)
            if fresh_sample.judge(smp.seq, smp.time_ns, t_ns) in usable:
                asm.on_sample(smp, t_ns)
        elif mid == armlink.MAVLINK_MSG_ID_ARM_JOINT_STATE and src == CONTROLLER:
            if fresh_state.judge(msg.seq, msg.time_usec * 1000, t_ns) not in usable:
                continue  # not fresh by content: the daemon did not act on it either
            if link == "arm" and _newer_state_in_read(frames, i, fresh_state):
                continue  # the daemon skipped it too (a newer state came in the same read)
            js = decode_joint_state(msg, cal)
            inp = asm.on_state(syn, js, t_ns, active=False)
            rows["dt_s"].append(inp.dt_s)
            rows["q_measured"].append(inp.q_measured)
            rows["qdot_measured"].append(inp.qdot_measured)
            rows["s4_measured"].append(inp.s4_measured)
            rows["raw_channels"].append(inp.raw_channels)
            rows["sample_age_s"].append(inp.sample_age_s)
            rows["selector"].append(inp.selector)
            seqs.append(js.seq)
            rxs.append(t_ns)
    n = len(seqs)
    batch = {
        "dt_s": np.asarray(rows["dt_s"], dtype=np.float64),
        "q_measured": np.asarray(rows["q_measured"], dtype=np.float64).reshape(n, 5),
        "qdot_measured": np.asarray(rows["qdot_measured"], dtype=np.float64).reshape(n, 5),
        "s4_measured": np.asarray(rows["s4_measured"], dtype=np.float64),
        "raw_channels": np.asarray(rows["raw_channels"], dtype=np.float64).reshape(n, 4),
        "sample_age_s": np.asarray(rows["sample_age_s"], dtype=np.float64),
        "selector": np.asarray(rows["selector"], dtype=np.float64),
    }
    return Ticks(batch=batch, state_seq=np.asarray(seqs, dtype=np.int64), rx_ns=np.asarray(rxs, dtype=np.int64),
                 q=batch["q_measured"], frames_decoded=ok, frames_bad=bad)


def _newer_state_in_read(frames, i: int, fresh) -> bool:
    """The daemon's rule (armbridge.daemon.loop.newer_state_queued) on a recording: the state at `i` was skipped
    if a later one of its read on the arm link would have been fresh. Frames of one read share the
    link's read id (recorded as their MCAP sequence); a recording made before the link's tap has none,
    and there the frames of one read are those with the same receive time."""
    t_ns, _, _, read_id = frames[i]
    for j in range(i + 1, len(frames)):  # not frames[i + 1:]: a copy of the rest per state
        t, link, m, rid = frames[j]
        if read_id is None:
            if t != t_ns:
                return False
            if link != "arm":
                continue
        else:
            if link != "arm":
                continue
            if rid != read_id:
                return False
        if m.get_msgId() == armlink.MAVLINK_MSG_ID_ARM_JOINT_STATE and \
                (m.get_srcSystem(), m.get_srcComponent()) == CONTROLLER and \
                fresh.peek(m.seq, m.time_usec * 1000, t):
            return True
    return False


def replay(path_or_paths, config_path: str | None = None) -> tuple[ReplayResult, object, object, Ticks]:
    """Re-run a recording; returns (result, session, config, ticks)."""
    from armbridge import synergy as syn
    from armbridge.offline.recording import load_session

    session = load_session(path_or_paths, topics=[topics.RAW_TOPICS, topics.SETPOINT])
    config = _config_for(session, config_path)
    ticks = reconstruct_ticks(session, config, syn)
    sp = session.topics.get(topics.SETPOINT)
    notes = [str(e) for e in session.errors]
    n = len(ticks.state_seq)
    if sp is None or n == 0:
        res = ReplayResult(ticks=n, compared=0, identical=False, notes=notes + ["no ticks or no /arm/setpoint"])
        return res, session, config, ticks
    rec_seq = np.asarray(sp["state_seq"], dtype=np.int64)
    rec_zero = np.asarray(sp["zero"], dtype=bool)
    rec_vel = _velocity_matrix(sp)
    m = min(n, len(rec_seq))
    if len(rec_seq) != n:
        notes.append(f"{n} states but {len(rec_seq)} recorded set-points: comparing the first {m}")
    if m and not np.array_equal(rec_seq[:m], ticks.state_seq[:m]):
        k = int(np.nonzero(rec_seq[:m] != ticks.state_seq[:m])[0][0])
        notes.append(f"set-point {k} answers state {rec_seq[k]} but tick {k} is state {ticks.state_seq[k]}")
    batch = {k: v[:m] for k, v in ticks.batch.items()}
    active = ~rec_zero[:m]
    batch["active"] = active
    outs, _ = syn.step_batch(config.synergy, syn.SynergyState.initial(), batch)
    replayed = sent_velocities(outs, active)
    recorded = rec_vel[:m]
    same = (replayed == recorded) | (np.isnan(replayed) & np.isnan(recorded))
    diverging = ~np.all(same, axis=1)
    res = ReplayResult(ticks=n, compared=m, identical=bool(not diverging.any()), notes=notes, outputs=outs,
                       diverging_ticks=int(diverging.sum()))
    if diverging.any():
        k = int(np.nonzero(diverging)[0][0])
        j = int(np.nonzero(~same[k])[0][0])
        diff = np.abs(replayed - recorded)
        res.max_abs_diff = float(np.nanmax(diff))
        res.first_divergence = {"tick": k, "state_seq": int(ticks.state_seq[k]), "joint": JOINT_SLOTS[j],
                                "recorded": float(recorded[k, j]), "replayed": float(replayed[k, j]),
                                "abs_diff": float(diff[k, j])}
    res.wire_identical = _compare_wire(session, replayed, rec_seq[:m], sp)
    return res, session, config, ticks


def sent_velocities(outs: dict, active: np.ndarray) -> np.ndarray:
    """The set-points the daemon sends for step_batch's outputs: zero unless active, and never a non-finite
    one (the daemon then sends zeros and faults)."""
    vel = np.where(active[:, None], outs["qdot_cmd"], 0.0)
    return np.where(np.all(np.isfinite(vel), axis=1, keepdims=True), vel, 0.0)


def _velocity_matrix(sp) -> np.ndarray:
    if "velocity" in sp and np.ndim(sp["velocity"]) == 2:
        return np.asarray(sp["velocity"], dtype=np.float64)
    cols = [sp[f"velocity_{i}"] for i in range(6)]
    return np.stack(cols, axis=1).astype(np.float64)


def _compare_wire(session, replayed, state_seq, sp) -> bool | None:
    """The float32 set-points on the wire (raw tx frames) against float32 of the replay."""
    rc = session.raw.get(topics.raw_topic("arm", "tx"))
    if rc is None:
        return None
    mav = armlink.MAVLink(None, 0, 0)
    by_seq = {}
    for data in rc.data:
        try:
            for msg in mav.parse_buffer(bytes(data)) or []:
                if msg.get_msgId() == armlink.MAVLINK_MSG_ID_ARM_SETPOINT:
                    by_seq[msg.seq] = msg.velocity
        except Exception:
            continue
    seqs = np.asarray(sp["seq"], dtype=np.int64)[: len(replayed)]
    wire = [by_seq.get(int(s)) for s in seqs]
    if any(w is None for w in wire):
        return None
    wire = np.asarray(wire, dtype=np.float32)
    return bool(np.array_equal(wire, replayed.astype(np.float32)))


# -- what-if -----------------------------------------------------------------------------------------
def write_whatif(session, config, ticks: Ticks, outs: dict, active: np.ndarray, out_dir: Path) -> list[str]:
    """A new recording: the original raw rx frames plus the set-points and status of the new config, with
    the daemon's metadata for that config (armbridge.publish) and `replay_of`."""
    from armbridge import publish
    from armbridge.daemon.clock import Clock
    from armbridge.recorder import RecorderConfig, ThreadRecorder

    meta = publish.metadata(config, Clock().utc_label(), replay_of=",".join(session.paths))
    stem = Path(session.paths[0]).stem + "-whatif"
    rec = ThreadRecorder(RecorderConfig(out_dir=out_dir, prefix=stem), metadata=meta,
                         attachments=publish.attachments(config))
    rec.start()
    try:
        for t_ns, link, direction, data, read_id in session.iter_raw(read_ids=True):
            if direction == "rx":
                rec.write_raw(link, "rx", bytes(data), t_ns, read_id)
        qd = sent_velocities(outs, active)
        for k, status in enumerate(publish.synergy_status_rows(outs)):
            t = int(ticks.rx_ns[k])
            rec.write(topics.SETPOINT, t, publish.setpoint(k + 1, int(ticks.state_seq[k]), qd[k], not active[k]))
            rec.write(topics.SYNERGY_STATUS, t, status)
            if k % 4096 == 4095:
                while rec.stats.enqueued - rec.stats.written > 32768:  # keep the queue from overflowing
                    time.sleep(0.01)
    finally:
        rec.close()
    return [str(p) for p in rec.stats.files]


# -- feeding a live daemon ---------------------------------------------------------------------------
def feed(session, url: str, rate: float = 1.0, stop=None) -> int:
    """Send the recorded ARM_TRANSDUCER frames (and a transducer HEARTBEAT at 1 Hz) to `url` with the
    recorded timing scaled by 1/rate, acting as the transducer board. Returns frames sent."""
    from armbridge.drivers.link import open_link

    frames = [(t, data) for t, link, d, data in session.iter_raw() if d == "rx" and link != "operator"]
    mav = armlink.MAVLink(None, 0, 0)
    patient = []
    for t, data in frames:
        try:
            msgs = mav.parse_buffer(bytes(data)) or []
        except Exception:
            continue
        for msg in msgs:
            if msg.get_msgId() == armlink.MAVLINK_MSG_ID_ARM_TRANSDUCER:
                patient.append((t, msg))
    if not patient:
        return 0

    def heartbeat():
        return armlink.MAVLink_heartbeat_message(armlink.MAV_TYPE_GENERIC, armlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                 armlink.MAV_STATE_ACTIVE, 3)

    sent = 0
    with open_link(url, source_system=TRANSDUCER[0], source_component=TRANSDUCER[1], heartbeat=heartbeat,
                   name="replay") as link:
        t0_rec = patient[0][0]
        t0 = time.monotonic()
        for t, msg in patient:
            if stop is not None and stop.is_set():
                break
            due = t0 + (t - t0_rec) / 1e9 / rate
            while True:
                now = time.monotonic()
                if now >= due:
                    break
                link.recv(timeout=min(due - now, 0.01))  # keeps heartbeats going while waiting
            link.send(armlink.MAVLink_arm_transducer_message(int(time.time_ns() // 1000), list(msg.channels),
                                                             msg.seq, msg.buttons, msg.selector))
            sent += 1
    return sent


# -- CLI ----------------------------------------------------------------------------------------------
def cli(argv: list[str], prog: str = "armbridge replay") -> int:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="+", metavar="FILE", help="a recording (rotated parts in order)")
    ap.add_argument("--config", metavar="TOML", help="re-run with this config (what-if); writes a new recording")
    ap.add_argument("--out", metavar="DIR", default=None, help="folder for the what-if recording (default: logs/)")
    ap.add_argument("--to", metavar="URL", help="feed the recorded patient stream to a live daemon at URL")
    ap.add_argument("--rate", type=float, default=1.0, metavar="X", help="--to: playback speed (default 1.0)")
    args = ap.parse_args(argv)
    from armbridge.config import ConfigError
    from armbridge.offline.recording import RecordingError, load_session

    if not (args.rate > 0 and math.isfinite(args.rate)):
        print(f"{prog}: --rate must be a positive number", file=sys.stderr)
        return 2
    for f in args.files:
        if not Path(f).is_file():
            print(f"{prog}: {f}: no such file", file=sys.stderr)
            return 2
    if args.config:  # a what-if run records: check its folder before the replay's work
        from armbridge.recorder import OutDirError, check_out_dir
        try:
            check_out_dir(args.out or "logs")
        except OutDirError as err:
            print(f"{prog}: {err}", file=sys.stderr)
            return 2
    try:
        if args.to:
            session = load_session(args.files, topics=[topics.RAW_TOPICS])
            n = feed(session, args.to, args.rate)
            print(f"sent {n} transducer frames to {args.to}")
            return 0 if n else 1
        res, session, config, ticks = replay(args.files, args.config)
    except (RecordingError, ConfigError) as err:
        print(f"{prog}: {err}", file=sys.stderr)
        return 2
    for note in res.notes:
        print(f"note: {note}", file=sys.stderr)
    if args.config:
        active = ~np.asarray(session.topics[topics.SETPOINT]["zero"], dtype=bool)[: res.compared]
        paths = write_whatif(session, config, ticks, res.outputs, active, Path(args.out or "logs"))
        print(f"what-if replay with {args.config}: {res.compared} ticks, "
              f"{res.diverging_ticks} differ from the recording (max |diff| {res.max_abs_diff:.3g} rad/s)")
        for p in paths:
            print(f"recording: {p}")
        return 0
    if res.identical and res.compared:
        wire = {True: "; wire float32 identical", False: "; WIRE float32 DIFFERS", None: ""}[res.wire_identical]
        print(f"replay: {res.compared} ticks, set-points bit-identical{wire}")
        return 0 if res.wire_identical is not False else 1
    if not res.compared:
        print(f"{prog}: nothing to compare ({'; '.join(res.notes)})", file=sys.stderr)
        return 1
    d = res.first_divergence
    print(f"replay: DIVERGES at tick {d['tick']} (state seq {d['state_seq']}), joint {d['joint']}: recorded "
          f"{d['recorded']!r} rad/s, replayed {d['replayed']!r} rad/s (|diff| {d['abs_diff']:.3g}); "
          f"{res.diverging_ticks} of {res.compared} ticks differ, max |diff| {res.max_abs_diff:.3g} rad/s")
    return 1
