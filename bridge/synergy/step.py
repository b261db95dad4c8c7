"""The synergy level's per-tick step and its batch twin (replay), over explicit frozen dataclasses.

    out, state = step(config, state, inputs)            # one tick (the daemon)
    outs, state = step_batch(config, state, arrays)     # many recorded ticks (replay, analysis)

Both call the same compiled kernel (kernel.py), so a batch is bit-identical to a loop of `step`. The
first call compiles (or loads the on-disk cache of) the kernel: call `warmup()` at start-up.
Time and state come in as arguments: no clock, no I/O.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from armbridge.synergy import _layout as L
from armbridge.synergy.config import SynergyConfig
from armbridge.synergy.kernel import run_batch, tick
from armbridge.synergy.limits import LIMIT_NAMES
from armbridge.drivers.names import MovementType

log = logging.getLogger(__name__)

_NAN = float("nan")
_MODES = tuple(MovementType(i) for i in range(4))
_LIMIT_ARRAY = np.array(LIMIT_NAMES)


@dataclass(frozen=True, eq=False)
class SynergyState:
    """Everything the synergy level carries between ticks, as one read-only float64 vector.

    Named views: `mode`, `filters` (low-pass states of u1..u3), `memory`, `previous_command` (rad/s,
    slots S1..S4), `references`. Layout: _layout.py (S_*). Build with `SynergyState.initial()`.
    """

    vec: np.ndarray = field(repr=False)

    @classmethod
    def initial(cls) -> "SynergyState":
        """Inactive, nothing latched, filters unprimed, previous command zero."""
        v = np.zeros(L.N_STATE)
        v[L.S_MODE] = -1.0  # no mode yet: the first active tick is an entry
        for i in (L.S_MEM_PHI, L.S_MEM_THETA, L.S_MEM_ALPHA, L.S_MEM_GAMMA, L.S_REF_A, L.S_REF_G,
                  L.S_TGT_A, L.S_TGT_G, L.S_LP_DT):
            v[i] = _NAN
        v.setflags(write=False)
        return cls(v)

    @property
    def mode(self) -> MovementType | None:
        m = int(self.vec[L.S_MODE])
        return MovementType(m) if 0 <= m <= 3 else None

    @property
    def active(self) -> bool:
        return bool(self.vec[L.S_WAS_ACTIVE])

    @property
    def filters(self) -> tuple[float, float, float] | None:
        """Low-pass states of u1, u2, u3; None while unprimed (after a gap or bad sample)."""
        return tuple(self.vec[L.S_FILT:L.S_FILT + 3].tolist()) if self.vec[L.S_PRIMED] else None

    @property
    def memory(self) -> dict:
        latched = bool(self.vec[L.S_LATCHED])
        m = self.mode
        v = self.vec

        def g(i, ok):
            return float(v[i]) if latched and ok else None
        mem = {"phi": g(L.S_MEM_PHI, m == MovementType.TRANSLATORY),
               "theta": g(L.S_MEM_THETA, m == MovementType.TRANSLATORY),
               "alpha_s": g(L.S_MEM_ALPHA, m == MovementType.FIXED_HAND),
               "gamma_w": g(L.S_MEM_GAMMA, m == MovementType.FIXED_HAND)}
        if v[L.S_HOLD] and m in (MovementType.TANGENTIAL, MovementType.TRANSLATORY):
            # the wrist at rest: the memory element holds the references
            mem["alpha_s"], mem["gamma_w"] = float(v[L.S_REF_A]), float(v[L.S_REF_G])
        return mem

    @property
    def previous_command(self) -> tuple[float, ...]:
        return tuple(self.vec[L.S_PREV:L.S_PREV + 6].tolist())


@dataclass(frozen=True)
class SynergyInputs:
    """One tick's inputs. Angles rad, rates rad/s, time s; raw channels are ADC counts."""

    dt_s: float
    q_measured: Any                 # 5: gamma_s, beta_s, alpha_s, gamma_e, gamma_w (rad)
    raw_channels: Any               # 4 raw transducer counts (uint16 range)
    sample_age_s: float             # age of the transducer sample (s)
    selector: int | MovementType    # ARM_SELECTOR 0..3 or a MovementType
    active: bool                    # False: zero output; memory re-latches on activation
    qdot_measured: Any = (0.0, 0.0, 0.0, 0.0, 0.0)   # 5 (rad/s); checked for finiteness
    s4_measured: float = _NAN       # S4 position (rad); required only when S4 is actuated


@dataclass(frozen=True)
class SynergyOutput:
    """One tick's result. qdot_cmd: 6 set-points rad/s in slot order S1, S2, S3, E, W, S4."""

    qdot_cmd: tuple
    mode: MovementType
    memory: dict                    # phi, theta, alpha_s, gamma_w (rad) or None when not latched
    references: dict                # alpha_s, gamma_w (rad) or None
    wrist_velocity: tuple           # 3, m/s, commanded (after scaling), from the sent set-points
    scale: float                    # in [0, 1]: fraction of the requested wrist velocity commanded
    limit: str                      # LIMIT_NAMES: the constraint that set the scale
    reason: str                     # "" when all is well
    u: tuple                        # 3 normalised signals after the low-pass (NaN when invalid)
    v_w: float                      # m/s
    phi: float                      # rad (NaN when the signal is invalid)
    theta: float                    # rad
    signal_valid: bool


def _none_if_nan(x: float):
    return None if x != x else x


def reason_text(code: int, arg: int) -> str:
    """The reason string for a kernel reason code and its argument (a channel number or -1)."""
    text = L.REASONS[code]
    return text.format(arg=arg) if "{" in text else text


def _as_float(x) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return _NAN


def _selector_value(sel) -> float:
    if isinstance(sel, bool):
        return _NAN
    if isinstance(sel, (int, np.integer)):
        return float(sel)
    if isinstance(sel, (float, np.floating)):
        return float(sel)
    return _NAN  # strings, None, ...: invalid -> STOP


def _fill(row: np.ndarray, start: int, n: int, values) -> None:
    try:
        a = np.asarray(values, dtype=np.float64)
        if a.shape != (n,):
            raise ValueError(f"expected {n} values, got shape {a.shape}")
        row[start:start + n] = a
    except (TypeError, ValueError) as err:
        log.debug("bad input field at %d: %s", start, err)
        row[start:start + n] = _NAN  # hostile input becomes NaN: the kernel zeroes the output


_FLOATS = (float, int)


def pack_inputs(inputs: SynergyInputs) -> np.ndarray:
    """The kernel's input row for `inputs` (malformed fields become NaN)."""
    q, qd, raw = inputs.q_measured, inputs.qdot_measured, inputs.raw_channels
    act = inputs.active
    sel = inputs.selector
    # fast path: plain tuples of numbers of the right lengths (what the daemon sends)
    if (type(q) is tuple and type(qd) is tuple and type(raw) is tuple and len(q) == 5 and len(qd) == 5
            and len(raw) == 4 and type(act) is bool and type(sel) in (int, MovementType)
            and type(inputs.dt_s) in _FLOATS and type(inputs.sample_age_s) in _FLOATS
            and type(inputs.s4_measured) in _FLOATS):
        try:
            return np.array((inputs.dt_s, *q, *qd, inputs.s4_measured, *raw, inputs.sample_age_s,
                             int(sel), 1.0 if act else 0.0), dtype=np.float64)
        except (TypeError, ValueError):
            pass  # e.g. None or a string inside a tuple: the careful path below
    row = np.empty(L.N_INP)
    row[L.I_DT] = _as_float(inputs.dt_s)
    _fill(row, L.I_Q, 5, inputs.q_measured)
    _fill(row, L.I_QD, 5, inputs.qdot_measured)
    row[L.I_S4] = _as_float(inputs.s4_measured)
    _fill(row, L.I_RAW, 4, inputs.raw_channels)
    row[L.I_AGE] = _as_float(inputs.sample_age_s)
    row[L.I_SEL] = _selector_value(inputs.selector)
    act = inputs.active
    row[L.I_ACTIVE] = 1.0 if isinstance(act, (bool, np.bool_, int, np.integer)) and act == 1 else 0.0
    return row


def _unpack(o: list) -> SynergyOutput:
    return SynergyOutput(
        qdot_cmd=tuple(o[0:6]),
        mode=_MODES[int(o[L.O_MODE])],
        memory={"phi": _none_if_nan(o[L.O_MEM_PHI]), "theta": _none_if_nan(o[L.O_MEM_THETA]),
                "alpha_s": _none_if_nan(o[L.O_MEM_ALPHA]), "gamma_w": _none_if_nan(o[L.O_MEM_GAMMA])},
        references={"alpha_s": _none_if_nan(o[L.O_REF_A]), "gamma_w": _none_if_nan(o[L.O_REF_G])},
        wrist_velocity=tuple(o[L.O_WV:L.O_WV + 3]),
        scale=o[L.O_SCALE],
        limit=LIMIT_NAMES[int(o[L.O_LIMIT])],
        reason=reason_text(int(o[L.O_REASON]), int(o[L.O_REASON_ARG])),
        u=tuple(o[L.O_U:L.O_U + 3]),
        v_w=o[L.O_VW], phi=o[L.O_PHI], theta=o[L.O_THETA],
        signal_valid=o[L.O_VALID] != 0.0,
    )


def step(config: SynergyConfig, state: SynergyState,
         inputs: SynergyInputs) -> tuple[SynergyOutput, SynergyState]:
    """One tick of the synergy level: (output, new state). Never raises on bad data: NaN in, zero out."""
    st = state.vec.copy()
    out = np.empty(L.N_OUT)
    tick(config.packed(), st, pack_inputs(inputs), out)
    st.setflags(write=False)
    return _unpack(out.tolist()), SynergyState(st)


# ---- batch ------------------------------------------------------------------------------------------
BATCH_FIELDS = ("dt_s", "q_measured", "qdot_measured", "s4_measured", "raw_channels", "sample_age_s",
                "selector", "active")


def pack_batch(batch: Mapping[str, Any]) -> np.ndarray:
    """(N, N_INP) input rows from arrays: dt_s (N,), q_measured (N,5), qdot_measured (N,5) [default 0],
    s4_measured (N,) [default NaN], raw_channels (N,4), sample_age_s (N,), selector (N,) ints,
    active (N,) bools. Raises ValueError on a missing field or a wrong shape."""
    try:
        n = int(np.shape(batch["dt_s"])[0])
    except (KeyError, IndexError, TypeError) as err:
        raise ValueError("batch needs a 1-D 'dt_s' array") from err
    rows = np.empty((n, L.N_INP))

    def put(name, start, width, default=None):
        if name not in batch:
            if default is None:
                raise ValueError(f"batch is missing {name!r}")
            rows[:, start:start + width] = default
            return
        a = np.asarray(batch[name], dtype=np.float64)
        want = (n,) if width == 1 else (n, width)
        if a.shape != want:
            raise ValueError(f"batch[{name!r}] must have shape {want}, got {a.shape}")
        rows[:, start:start + width] = a.reshape(n, width)
    put("dt_s", L.I_DT, 1)
    put("q_measured", L.I_Q, 5)
    put("qdot_measured", L.I_QD, 5, 0.0)
    put("s4_measured", L.I_S4, 1, _NAN)
    put("raw_channels", L.I_RAW, 4)
    put("sample_age_s", L.I_AGE, 1)
    put("selector", L.I_SEL, 1)
    if "active" not in batch:
        raise ValueError("batch is missing 'active'")
    act = np.asarray(batch["active"])
    if act.shape != (n,):
        raise ValueError(f"batch['active'] must have shape {(n,)}, got {act.shape}")
    rows[:, L.I_ACTIVE] = np.where(act == 1, 1.0, 0.0)
    return rows


# reason strings by (code, channel + 1): a table lookup instead of formatting per tick
_REASON_TABLE = np.array([[reason_text(c, a - 1) for a in range(5)] for c in range(len(L.REASONS))],
                         dtype=object)


def unpack_batch(out: np.ndarray) -> dict:
    """Kernel output rows -> named arrays (None memory/references are NaN; limit/reason are str arrays)."""
    codes = out[:, L.O_REASON].astype(np.int64)
    args = out[:, L.O_REASON_ARG].astype(np.int64)
    texts = _REASON_TABLE[codes, np.clip(args + 1, 0, _REASON_TABLE.shape[1] - 1)]
    limit_codes = out[:, L.O_LIMIT].astype(np.int64)
    return {
        "qdot_cmd": out[:, 0:6].copy(),
        "mode": out[:, L.O_MODE].astype(np.int64),
        "memory_phi": out[:, L.O_MEM_PHI].copy(),
        "memory_theta": out[:, L.O_MEM_THETA].copy(),
        "memory_alpha_s": out[:, L.O_MEM_ALPHA].copy(),
        "memory_gamma_w": out[:, L.O_MEM_GAMMA].copy(),
        "ref_alpha_s": out[:, L.O_REF_A].copy(),
        "ref_gamma_w": out[:, L.O_REF_G].copy(),
        "wrist_velocity": out[:, L.O_WV:L.O_WV + 3].copy(),
        "scale": out[:, L.O_SCALE].copy(),
        "limit_code": limit_codes,
        "limit": _LIMIT_ARRAY[limit_codes],
        "reason_code": codes,
        "reason": texts,
        "u": out[:, L.O_U:L.O_U + 3].copy(),
        "v_w": out[:, L.O_VW].copy(),
        "phi": out[:, L.O_PHI].copy(),
        "theta": out[:, L.O_THETA].copy(),
        "signal_valid": out[:, L.O_VALID] != 0.0,
    }


def step_batch_raw(config: SynergyConfig, state: SynergyState,
                   rows: np.ndarray) -> tuple[np.ndarray, SynergyState]:
    """The kernel over pre-packed input rows (N, N_INP): (output rows (N, N_OUT), final state)."""
    rows = np.ascontiguousarray(rows, dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] != L.N_INP:
        raise ValueError(f"rows must have shape (N, {L.N_INP}), got {rows.shape}")
    st = state.vec.copy()
    out = np.empty((rows.shape[0], L.N_OUT))
    run_batch(config.packed(), st, rows, out)
    st.setflags(write=False)
    return out, SynergyState(st)


def step_batch(config: SynergyConfig, state: SynergyState,
               batch: Mapping[str, Any]) -> tuple[dict, SynergyState]:
    """`step` over arrays of recorded samples (see `pack_batch`): (named output arrays, final state).

    Bit-identical to a Python loop of `step` from the same state (same compiled kernel).
    """
    out, final = step_batch_raw(config, state, pack_batch(batch))
    return unpack_batch(out), final


def warmup() -> None:
    """Compile (or load from numba's on-disk cache) every kernel by running it on dummy data.

    The first compile takes several seconds (the on-disk cache then makes later start-ups ~1 s); call
    this once at start-up, before ticks are timed, so the first real tick is not slow."""
    cfg = SynergyConfig.default()
    st = SynergyState.initial()
    inp = SynergyInputs(dt_s=0.01, q_measured=(0.0, -0.3, 0.2, 1.5, 0.3), raw_channels=(40000, 33000,
                        32000, 32768), sample_age_s=0.001, selector=1, active=True)
    for _ in range(3):
        _, st = step(cfg, st, inp)
    step_batch_raw(cfg, st, np.tile(pack_inputs(inp), (4, 1)))
    from armbridge.synergy import converters
    q = np.array([[0.0, -0.3, 0.2, 1.5, 0.3]])
    converters.c0(q, 0.1, 0.2, 0.3)
    converters.c1(q, 0.2, 0.3)
    converters.c1_branch(q, 0.2, 0.3)
