"""Running evaluation trials: the real daemon against the simulator (with the simulated patient) in
lockstep, one recording per trial, its figures computed from that recording.

Each trial: the simulator (armbridge.firmware_sim.Simulator with SimConfig(patient=TrialSpec)) runs in a
process forked from the worker (already imported and compiled, so it starts in milliseconds) on a UDP
link; the worker runs armbridge.daemon.Daemon against it with the evaluation's configuration, recording
to `<out>/<trial id>.mcap` with the trial's specification in the metadata record "evaluation". The trial
ends when the patient presses STOP after its last target (ACTIVE -> DISARMED), or at a device-time
bound. The figures come from the recording (armbridge.evaluate.metrics.session_metrics), the same
function `armbridge analyze` runs on it.
"""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger("armbridge.evaluate")

RATE_HZ = 100.0   # joint-state (and transducer) rate of the evaluation: 10x fewer ticks than the rig's 1 kHz
#: The daemon's wall-clock thresholds, relaxed as for every lockstep run (tests/e2e.py, bench/fault_campaign.py):
#: device time runs several times faster than the host's clock, so the staleness bounds (wall time) are
#: what a loaded machine needs, and the arming hold is short in wall time (the patient holds neutral for
#: half a second of device time before it presses ARM).
#: /tf (3D view only; no figure reads it) at 10 Hz of device time instead of 50 (the daemon decimates it on
#: the device's clock): ~55 poses in a 5.5 s trial, which made a trial ~7 % longer in wall time than the
#: 2 poses the host's clock gave at 20x real time (median wall per device second 0.0466 against 0.0436, 6
#: TAC trials each way).
EVAL_DAEMON = {"stale_state_s": 0.5, "stale_transducer_s": 0.5, "heartbeat_timeout_s": 3.0,
               "arm_neutral_hold_s": 0.02, "enable_timeout_s": 2.0, "realtime_priority": 0, "lock_memory": False,
               "tf_rate_hz": 10.0, "device_clock_drift_ppm": 800000.0}
#: device_clock_drift_ppm: a loaded host runs the lockstep trial slower than real time (0.6x measured at a
#: load average of 7 on 2 cores), which the freshness monitor would otherwise take for growing delay and
#: fault after 0.5 s of accumulated lag; at 800000 ppm a stopped simulator is still stale after 5 x 0.5 s.
#: The recorder on a thread of the worker, not a child process: a lockstep trial has no deadline the
#: shared GIL could miss, and a child process per trial costs ~0.2 s of start-up (a fresh interpreter).
EVAL_RECORDER = "thread"
#: The signal mapping of the evaluation: phi over the whole circle (u2 = +-1 is +-pi), so every wrist
#: direction is reachable with u1 >= 0 (the default +-pi/2 cannot move the wrist back toward the body).
EVAL_MAPPING = {"phi_range": math.pi, "max_age_s": 0.5}


#: /tf (and with a scene /scene/cup, the cup's tilt) at the daemon's usual rate when a scene is recorded:
#: there the recording is looked at, and the tilt's peak must be in it
SCENE_TF_RATE_HZ = 50.0


def eval_config(scheme: str, base_path: str | None = None, scene: bool = False):
    """The daemon configuration of a trial: `base_path` (or the built-in defaults) with the scheme, the
    evaluation's mapping and the lockstep relaxations above."""
    import tomllib

    from armbridge.config import from_mapping

    data: dict = {}
    if base_path:
        data = tomllib.loads(Path(base_path).read_text(encoding="utf-8"))
    data.setdefault("daemon", {}).update(EVAL_DAEMON)
    if scene:
        data["daemon"]["tf_rate_hz"] = SCENE_TF_RATE_HZ
    syn = data.setdefault("synergy", {})
    syn["scheme"] = scheme
    syn.setdefault("mapping", {}).update(EVAL_MAPPING)
    data.setdefault("recording", {})["process_priority"] = "normal"
    data.setdefault("links", {})["operator"] = ""
    return from_mapping(data, source=base_path or "<evaluation defaults>")


@dataclass(frozen=True)
class TrialJob:
    task: str
    scheme: str
    index: int
    seed: int

    @property
    def trial_id(self) -> str:
        return f"{self.task}-{self.scheme}-{self.index:03d}"


def _fork_simulator(sim_config) -> tuple[int, str]:
    """The simulator in a forked child (pid, device URL)."""
    from armbridge.firmware_sim import Simulator

    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: the simulator until SIGTERM, nothing else
        code = 0
        try:
            os.close(r)
            signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(SystemExit(0)))
            sim = Simulator(sim_config)
            os.write(w, (sim.open() + "\n").encode())
            os.close(w)
            sim.run()
        except SystemExit:
            pass
        except BaseException:  # noqa: BLE001 - reported by the parent's missing device / trial error
            code = 1
        finally:
            os._exit(code)
    os.close(w)
    with os.fdopen(r) as f:
        device = f.readline().strip()
    if not device:
        os.waitpid(pid, 0)
        raise RuntimeError("the simulator did not start")
    return pid, device


def trial_scene(spec):
    """The simulator's scene for a trial (armbridge.firmware_sim.scene.Scene): the default table and cup,
    the trial's targets as markers and, in feeding, its target as the mouth."""
    from armbridge.firmware_sim.scene import Scene

    points = tuple(tuple(t.position_m) for t in spec.targets)
    if spec.task == "feeding":
        return Scene(mouth=points[-1], targets=points[:-1])
    return Scene(targets=points)


#: A trial whose only faults are these wall-clock staleness verdicts is re-run (at most this many times):
#: in lockstep nothing is late in device time, so such a fault says the machine paused the simulator or
#: the daemon (a loaded host), not how the patient did. The same seed gives the same trial.
STALE_FAULTS = ("stale joint state", "stale transducer data")
STALE_RETRIES = 2


def _stalled(result: dict) -> bool:
    faults = result.get("faults") or []
    return bool(faults) and all(f.startswith(STALE_FAULTS) for f in faults)


def run_trial(job: TrialJob, out_dir: Path, config_path: str | None = None, rate_hz: float = RATE_HZ,
              wall_limit_s: float = 300.0, plant: str = "builtin", scene: bool = False) -> dict:
    """One trial (re-run when a loaded machine stalled it: STALE_FAULTS); its figures, from its recording,
    with `recording`, `wall_s`, `device_s`, `faults` and `stall_retries`. `plant`: the simulator's plant;
    `scene` (MuJoCo only): the table, the cup in the hand, the mouth and the targets in the simulator, and
    recorded (/scene, /scene/cup)."""
    for attempt in range(STALE_RETRIES + 1):
        r = _run_once(job, out_dir, config_path, rate_hz, wall_limit_s, plant, scene)
        if not _stalled(r) or attempt == STALE_RETRIES:
            r["stall_retries"] = attempt
            return r
        log.warning("%s: %s (a stalled host, not a result): run again", job.trial_id, "; ".join(r["faults"]))
        for path in r["recording"]:
            Path(path).unlink(missing_ok=True)
    raise AssertionError("unreachable")


def _run_once(job: TrialJob, out_dir: Path, config_path: str | None, rate_hz: float, wall_limit_s: float,
              plant: str = "builtin", scene: bool = False) -> dict:
    from armbridge.daemon import Daemon
    from armbridge.evaluate.metrics import EVALUATION_METADATA, session_metrics
    from armbridge.evaluate.tasks import trial_spec
    from armbridge.firmware_sim import SimConfig
    from armbridge.offline.recording import load_session
    from armbridge import topics

    cfg = eval_config(job.scheme, config_path, scene=scene)
    spec = trial_spec(job.task, job.scheme, job.index, cfg.synergy)
    trial_ns = int((spec.go_s + spec.timeout_s * len(spec.targets) + 3.0) * 1e9)
    sc = trial_scene(spec) if scene else None
    t0 = time.monotonic()
    pid, device = _fork_simulator(SimConfig(transport="udp", lockstep=True, seed=job.seed, rate_hz=rate_hz,
                                            baud=0, patient=spec, plant=plant, scene=sc or False))
    try:
        meta = {EVALUATION_METADATA: {"trial": json.dumps(spec.to_dict()), "id": job.trial_id,
                                      "seed": str(job.seed), "task": job.task, "scheme": job.scheme}}
        daemon = Daemon(cfg, [device], out_dir=out_dir, prefix=job.trial_id, metadata=meta,
                        scene=sc.to_dict() if sc else None, recorder=EVAL_RECORDER)
        done = threading.Event()

        def watch():
            # the trial is over when the patient's STOP disarms the rig (or it faults, or runs too long)
            armed_ns = None
            while not done.wait(0.005):
                tr = daemon.summary.transitions
                dev = daemon.inputs.last_state_dev_ns or 0
                if armed_ns is None and any(new == "ACTIVE" for new, _, _, _ in tr):
                    armed_ns = dev
                if any(prev == "ACTIVE" for _, prev, _, _ in tr) or dev > (armed_ns or 0) + trial_ns + \
                        (0 if armed_ns is not None else int(30e9)):
                    daemon.stop()
                    return
        watcher = threading.Thread(target=watch, name="evaluate-watch", daemon=True)
        watcher.start()
        summary = daemon.run(duration_s=wall_limit_s)
        done.set()
        watcher.join()
    finally:
        os.kill(pid, signal.SIGTERM)
        os.waitpid(pid, 0)
    wall = time.monotonic() - t0
    rec = [str(p) for p in summary.recording]
    session = load_session(rec, topics=(topics.JOINT_STATE, topics.SYNERGY_STATUS, topics.BRIDGE_STATE))
    out = session_metrics(session) or {"task": job.task, "scheme": job.scheme, "completed": False}
    out.update({"trial_id": job.trial_id, "index": job.index, "seed": job.seed, "recording": rec, "wall_s": wall,
                "device_s": (daemon.inputs.last_state_dev_ns or 0) / 1e9, "faults": list(summary.faults),
                "final_state": summary.final_state})
    return out


def _worker(jobs, out_dir, config_path, rate_hz, queue, plant, scene) -> None:
    logging.getLogger("armbridge").setLevel(logging.ERROR)
    for job in jobs:
        try:
            queue.put(run_trial(job, Path(out_dir), config_path, rate_hz, plant=plant, scene=scene))
        except Exception as err:  # noqa: BLE001 - one broken trial is reported, the rest go on
            queue.put({"trial_id": job.trial_id, "task": job.task, "scheme": job.scheme, "index": job.index,
                       "seed": job.seed, "completed": False, "error": f"{type(err).__name__}: {err}"})
    queue.put(None)


def run_trials(jobs: list[TrialJob], out_dir: Path, n_jobs: int = 1, config_path: str | None = None,
               rate_hz: float = RATE_HZ, progress=None, plant: str = "builtin", scene: bool = False) -> list[dict]:
    """Every job, in `n_jobs` forked worker processes (1: in this one); results in job order.
    `progress(done, total, result)` is called as each trial finishes; `plant`, `scene`: as run_trial."""
    import multiprocessing as mp

    from armbridge import synergy
    from armbridge.firmware_sim import dynamics

    synergy.warmup()      # compiled (or loaded) once, before the workers and simulators are forked
    dynamics.warmup()
    if plant == "mujoco":
        from armbridge.firmware_sim import mujoco_plant
        mujoco_plant.warmup()
    # imported once here too: otherwise every forked worker imports the daemon, recorder and reader itself
    import armbridge.daemon.loop, armbridge.evaluate.metrics, armbridge.evaluate.tasks  # noqa: F401, E401
    import armbridge.offline.recording, armbridge.recorder  # noqa: F401, E401
    results: dict[str, dict] = {}
    if n_jobs <= 1:
        for k, job in enumerate(jobs, 1):
            try:
                r = run_trial(job, out_dir, config_path, rate_hz, plant=plant, scene=scene)
            except Exception as err:  # noqa: BLE001
                r = {"trial_id": job.trial_id, "task": job.task, "scheme": job.scheme, "index": job.index,
                     "seed": job.seed, "completed": False, "error": f"{type(err).__name__}: {err}"}
            results[job.trial_id] = r
            if progress:
                progress(k, len(jobs), r)
    else:
        ctx = mp.get_context("fork")
        queue = ctx.Queue()
        procs = [ctx.Process(target=_worker, args=(jobs[i::n_jobs], str(out_dir), config_path, rate_hz, queue,
                                                          plant, scene))
                 for i in range(n_jobs)]
        for p in procs:
            p.start()
        finished = 0
        while finished < len(procs):
            r = queue.get()
            if r is None:
                finished += 1
                continue
            results[r["trial_id"]] = r
            if progress:
                progress(len(results), len(jobs), r)
        for p in procs:
            p.join()
    return [results[j.trial_id] for j in jobs if j.trial_id in results]
