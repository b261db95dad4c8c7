"""The transducer calibration as guided steps in the console (docs/console.md "Calibration").

The same procedure and the same numbers as `armbridge calibrate` (bridge/calibrate.py, whose pure parts
this reuses: `channel_results`, `checked_config_text`, `write_config`): a neutral hold, then one excursion
per mapped raw channel in u order. The samples are the raw counts of /patient/signals from the daemon's
live feed (decimated to `--foxglove-rate`, 30 Hz by default: ~90 samples in a 3 s hold), timed by when
the console receives them.

Steps run back to back on a timer once the first sample arrives ("auto", like `calibrate --yes`), or
each waits for the operator's "start step" ("guided"). The flow never commands anything; it refuses to
start while the rig is ACTIVE and stops when the rig becomes ACTIVE (the arm would follow the
excursions). The result is shown (the table and the `[synergy.mapping]` text) and written to the
config file only by `write(digest)` naming exactly the text shown, with FILE.bak kept.
"""

from __future__ import annotations

import hashlib
import threading
import time
from pathlib import Path

import numpy as np

from armbridge.calibrate import (EXCURSION_S, QUIET_S, CalibrationError, channel_results, checked_config_text,
                                 mapped_channels, write_config)

WAIT_S = 30.0            # the first sample may take a while: the operator may start the daemon after this
MAX_SAMPLES = 50_000     # per step: a bound on memory whatever the feed's rate
RUNNING = ("waiting", "ready", "recording")
WRITER = "armbridge console"


class CalibrationRefused(ValueError):
    """A calibration action that cannot be taken now; the message says why."""


class CalibrationFlow:
    """The steps' state, fed with raw samples (`add`) and the daemon's state (`observe`). Thread-safe."""

    def __init__(self, mapping, config_path: Path | None, clock=time.monotonic, quiet_s: float = QUIET_S,
                 excursion_s: float = EXCURSION_S, wait_s: float = WAIT_S) -> None:
        self.mapping, self.config_path, self.clock = mapping, (Path(config_path) if config_path else None), clock
        self.wait_s = wait_s
        self.steps = [{"key": "neutral", "channel": None, "role": "", "duration_s": quiet_s,
                       "prompt": f"Hold still at neutral ({quiet_s:g} s): all channels are recorded"}]
        for ch, role in mapped_channels(mapping).items():
            self.steps.append({"key": f"ch{ch}", "channel": ch, "role": role, "duration_s": excursion_s,
                               "prompt": f"Move the {role} source (channel {ch}) through its full range, "
                                         f"both ways ({excursion_s:g} s)"})
        self._lock = threading.Lock()
        self._reset("idle")

    def _reset(self, phase: str, error: str = "") -> None:
        self.phase, self.error, self.auto = phase, error, False
        self.step = 0                 # index of the current (or next) step
        self.t_step = 0.0             # clock at the current step's start
        self.t_wait = 0.0             # clock when waiting for a sample began
        self.samples: list[list] = [[] for _ in self.steps]
        self.last_raw: list | None = None
        self.results: list = []
        self.text = ""                # the whole updated config, as it would be written
        self.source_text = ""         # the config file's text the result was computed from
        self.written = ""

    # -- actions ---------------------------------------------------------------------------------------
    def start(self, auto: bool, state: str) -> None:
        with self._lock:
            if state == "ACTIVE":
                raise CalibrationRefused("the rig is ACTIVE: disarm first (the arm would follow the excursions)")
            self._reset("waiting")
            self.auto, self.t_wait = bool(auto), self.clock()

    def next(self) -> None:
        """Guided: start the step the page shows as next."""
        with self._lock:
            if self.phase != "ready":
                raise CalibrationRefused(f"no step is waiting to start (calibration {self.phase})")
            self.phase, self.t_wait = "waiting", self.clock()

    def cancel(self, why: str = "cancelled by the operator") -> None:
        with self._lock:
            if self.phase in RUNNING:
                self.phase, self.error = "cancelled", why

    def observe(self, state: str) -> None:
        """The daemon's state: ACTIVE ends a running calibration."""
        if state == "ACTIVE" and self.phase in RUNNING:
            self.cancel("stopped: the rig became ACTIVE (the arm would follow the excursions); nothing computed")
        self._advance(self.clock())

    def add(self, raw) -> None:
        """One /patient/signals sample's raw counts (4 channels); others are ignored."""
        if not isinstance(raw, (list, tuple)) or len(raw) != 4 or \
                not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in raw):
            return
        now = self.clock()
        with self._lock:
            self.last_raw = list(raw)
            if self.phase == "waiting":   # the step starts with the first sample after "start"
                self.phase, self.t_step = "recording", now
            self._advance_locked(now)
            if self.phase == "recording" and len(self.samples[self.step]) < MAX_SAMPLES:
                self.samples[self.step].append(list(raw))

    def _advance(self, now: float) -> None:
        with self._lock:
            self._advance_locked(now)

    def _advance_locked(self, now: float) -> None:
        if self.phase == "waiting" and now - self.t_wait > self.wait_s:
            self.phase, self.error = "failed", (f"no transducer samples in the live feed within {self.wait_s:g} s "
                                                "(is the daemon running with --foxglove, the board powered?)")
        while self.phase == "recording" and now >= self.t_step + self.steps[self.step]["duration_s"]:
            end = self.t_step + self.steps[self.step]["duration_s"]
            self.step += 1
            if self.step == len(self.steps):
                self._finish()
            elif self.auto:   # back to back, no gap, like `calibrate --yes`
                self.t_step = end
            else:
                self.phase = "ready"

    def _finish(self) -> None:
        quiet = np.asarray(self.samples[0], dtype=float).reshape(-1, 4)
        exc = {s["channel"]: np.asarray(self.samples[k], dtype=float).reshape(-1, 4)
               for k, s in enumerate(self.steps) if s["channel"] is not None}
        self.results = channel_results(self.mapping, quiet, exc)
        bad = [r.error for r in self.results if r.calibration is None]
        if bad:
            self.phase, self.error = "failed", "rejected: " + "; ".join(bad)
            return
        try:
            self.source_text = self.config_path.read_text(encoding="utf-8") if self.config_path else ""
            self.text = checked_config_text(self.source_text, self.results,
                                            str(self.config_path or "calibrated.toml"), WRITER)
            self.phase = "done"
        except (CalibrationError, OSError) as err:
            self.phase, self.error = "failed", str(err)

    @property
    def digest(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()[:16] if self.text else ""

    def write(self, digest: str) -> str:
        """Write the result shown (named by its digest) to the config file, keeping FILE.bak; the path."""
        with self._lock:
            if self.phase != "done" or not self.text:
                raise CalibrationRefused(f"nothing to write (calibration {self.phase})")
            if self.config_path is None:
                raise CalibrationRefused("the console was started without --config: download the file instead")
            if digest != self.digest:
                raise CalibrationRefused("the result shown is not the current one: reload the page")
            try:
                if self.config_path.read_text(encoding="utf-8") != self.source_text:
                    raise CalibrationRefused(f"{self.config_path} changed since the calibration: run it again")
                write_config(self.config_path, self.text, backup=True)
            except OSError as err:
                raise CalibrationRefused(f"cannot write {self.config_path}: {err}") from err
            self.phase, self.written = "written", str(self.config_path)
            return self.written

    # -- what the page shows -------------------------------------------------------------------------
    def snapshot(self) -> dict:
        now = self.clock()
        self._advance(now)
        with self._lock:
            cur = min(self.step, len(self.steps) - 1)
            steps = []
            for k, s in enumerate(self.steps):
                status = ("done" if k < self.step or self.phase in ("done", "written") else
                          self.phase if k == self.step else "todo")
                steps.append({**s, "status": status, "samples": len(self.samples[k])})
            out = {"phase": self.phase, "auto": self.auto, "step": cur, "steps": steps, "error": self.error,
                   "config": str(self.config_path) if self.config_path else None, "digest": self.digest,
                   "written": self.written}
            if self.phase == "recording":
                out["remaining_s"] = max(0.0, self.t_step + self.steps[cur]["duration_s"] - now)
            if self.phase == "waiting":
                out["waited_s"] = now - self.t_wait
            if self.phase in RUNNING:
                # only while a step runs: the raw counts change with every sample, and a snapshot that
                # changes makes the page redraw the panel (docs/console.md, "the page draws only what changed")
                out["live"] = self._feedback(cur)
            if self.results:
                out["results"] = [{"channel": r.channel, "role": r.role, "n_quiet": r.n_quiet,
                                   "n_excursion": r.n_excursion, "noise_sigma": _num(r.noise_sigma),
                                   "error": r.error, **({k: round(float(getattr(r.calibration, k)), 1) for k in
                                                         ("neutral", "deadband", "full_scale")}
                                                        if r.calibration is not None else {})}
                                  for r in self.results]
            if self.text:
                out["mapping_toml"] = mapping_section(self.text)
            return out

    def _feedback(self, cur: int) -> dict:
        """What the current step has seen so far: per channel of the step, the last, min, max, mean and
        sigma of the raw counts."""
        x = np.asarray(self.samples[cur], dtype=float).reshape(-1, 4)
        chans = [s["channel"] for s in self.steps[1:]] if cur == 0 else [self.steps[cur]["channel"]]
        out = {"raw": self.last_raw, "channels": []}
        neutral = np.asarray(self.samples[0], dtype=float).reshape(-1, 4)
        for ch in chans:
            col = x[:, ch]
            item = {"channel": ch, "n": int(col.size)}
            if col.size:
                item.update(min=float(col.min()), max=float(col.max()), mean=float(col.mean()),
                            sigma=float(col.std()))
            if cur > 0 and len(neutral):
                item["neutral"] = float(neutral[:, ch].mean())
            out["channels"].append(item)
        return out


def _num(x):
    return float(x) if np.isfinite(x) else None


def mapping_section(text: str) -> str:
    """The `[synergy.mapping]` tables (and their chN sub-tables) of a TOML text, as TOML."""
    import tomlkit

    doc = tomlkit.parse(text)
    out = tomlkit.document()
    syn = tomlkit.table(is_super_table=True)
    syn["mapping"] = doc["synergy"]["mapping"]
    out["synergy"] = syn
    return tomlkit.dumps(out).strip() + "\n"
