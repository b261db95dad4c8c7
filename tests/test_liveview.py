"""The daemon's live Rerun view: offer() is cheap and never blocks, the worker decimates to <= 30 Hz of
tick time and writes a .rrd that the Rerun SDK loads with the arm's FK points; a bad sink disables the
view without raising."""

from __future__ import annotations

import logging
import statistics
import time

import numpy as np
import pytest

from armbridge.liveview import LiveView, LiveViewError, parse_addr
from armbridge.synergy import ArmGeometry, SynergyConfig, SynergyInputs, SynergyState, frames, step

rr = pytest.importorskip("rerun")
GEOM = ArmGeometry()
N, DT_NS, T0 = 10_000, 1_000_000, 1_700_000_000_000_000_000


def _out():
    """A real SynergyOutput (inactive tick: zero set-points, valid neutral signals)."""
    out, _ = step(SynergyConfig.default(), SynergyState.initial(), SynergyInputs(
        dt_s=0.001, q_measured=(0.0, 0.2, 0.0, 1.2, 0.0), qdot_measured=(0.0,) * 5, s4_measured=-0.6,
        raw_channels=(32768, 32768, 32768, 32768), sample_age_s=0.001, selector=1, active=False))
    return out


def q_at(i: int) -> tuple:
    t = i * 1e-3
    return (0.5 * np.sin(t), 0.3 * np.sin(0.7 * t), 0.1 * t, 1.0 + 0.4 * np.cos(t), 0.2 * np.sin(2 * t))


def _column(rrd, entity, component):
    import pyarrow as pa
    times, values = [], []
    for c in rr.chunk.RrdReader(rrd).stream().to_chunks():
        if c.entity_path != entity:
            continue
        rb = c.to_record_batch()
        names = [n for n in rb.schema.names if n.endswith(component)]
        if not names or "time" not in rb.schema.names:
            continue
        times += rb.column("time").cast(pa.int64()).to_pylist()
        values += rb.column(names[0]).to_pylist()
    return times, values


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    rrd = tmp_path_factory.mktemp("live") / "live.rrd"
    out = _out()
    qs = [q_at(i) for i in range(N)]
    view = LiveView(str(rrd), GEOM)
    per_call = []
    for i in range(N):
        t = time.perf_counter_ns()
        view.offer(T0 + i * DT_NS, qs[i], out)
        per_call.append(time.perf_counter_ns() - t)
        if i % 500 == 499:
            time.sleep(0.002)  # a real daemon offers at 1 kHz; give the worker a little room
    view.close()
    med = statistics.median(per_call) / 1e3
    print(f"offer(): median {med:.2f} us, p99 {np.percentile(per_call, 99) / 1e3:.2f} us over {N} calls; "
          f"{view.stats}")
    return rrd, view, med


def test_offer_is_cheap_and_every_tick_is_accounted_for(saved):
    """offer() median < 200 us (generous: its cost is one deque append); offered = logged + decimated +
    dropped; at most 30 Hz of the 10 s of ticks were logged, and some were."""
    _rrd, view, med = saved
    s = view.stats
    assert med < 200
    assert s.disabled == ""
    assert s.offered == N and s.offered == s.logged + s.decimated + s.dropped
    assert 0 < s.logged <= 10 * 30 + 1


def test_rrd_loads_with_entities_and_fk_points(saved):
    """The .rrd loads with the SDK's reader, holds the documented entity paths, its segment strips are
    FK (armbridge.synergy.frames) of the q offered at that tick, and logged ticks are >= 1/30 s apart."""
    rrd, view, _ = saved
    paths = set(rr.chunk.RrdReader(rrd).stream().collect().schema().entity_paths())
    expected = {"/arm/segments", "/arm/wrist", "/arm/wrist_trail", "/arm/hand", "/signals/u1", "/signals/v_w",
                "/synergy/scale", "/joints/gamma_e", "/setpoint/S1", "/synergy/mode"}
    assert expected <= paths, expected - paths
    times, strips = _column(rrd, "/arm/segments", "LineStrips3D:strips")
    rows = sorted((t, v) for t, v in zip(times, strips) if v is not None)
    assert len(rows) == view.stats.logged
    assert np.all(np.diff([t for t, _ in rows]) >= 1e9 / 30 - 1)
    for t, st in rows[:: max(1, len(rows) // 15)]:
        i = (t - T0) // DT_NS
        pos, _rot = frames(np.asarray(q_at(i)), GEOM)
        np.testing.assert_allclose(np.array(st[0]), pos[:6], atol=1e-6)  # float32 in Rerun


def test_addr_grammar():
    """ADDR: rerun+http URL (connect), 'spawn', a .rrd path (save); anything else is a clear error."""
    assert parse_addr("rerun+http://127.0.0.1:9876/proxy").kind == "connect"
    assert parse_addr("spawn").kind == "spawn"
    assert parse_addr("/tmp/x.rrd") .kind == "save"
    with pytest.raises(LiveViewError, match="rerun\\+http"):
        parse_addr("127.0.0.1:9876")


def test_unreachable_viewer_disables_the_view_without_raising(tmp_path, caplog):
    """A sink that cannot be opened (a .rrd inside a path that is a file) is logged once and disables the
    view; offer() and close() keep working and raise nothing."""
    blocker = tmp_path / "file"
    blocker.write_text("x")
    out = _out()
    with caplog.at_level(logging.WARNING, logger="armbridge.liveview"):
        view = LiveView(str(blocker / "sub" / "x.rrd"), GEOM)
        deadline = time.monotonic() + 20
        while view.stats.disabled == "" and time.monotonic() < deadline:
            view.offer(T0, q_at(0), out)
            time.sleep(0.01)
        for i in range(100):
            view.offer(T0 + i * DT_NS, q_at(i), out)
        view.close()
    assert view.stats.disabled and view.stats.logged == 0
    assert sum("live view disabled" in r.message for r in caplog.records) == 1


def test_no_viewer_at_the_url_disables_the_view_quickly():
    """--rerun rerun+http://127.0.0.1:PORT/proxy with nothing listening: disabled with a reason naming
    the failure, offer() stays a no-op, close() returns within its timeout."""
    import socket
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    view = LiveView(f"rerun+http://127.0.0.1:{port}/proxy", GEOM)
    deadline = time.monotonic() + 20
    while view.stats.disabled == "" and time.monotonic() < deadline:
        time.sleep(0.01)
    view.offer(T0, q_at(0), _out())
    t = time.monotonic()
    view.close()
    assert time.monotonic() - t < 4.0
    assert "opening the Rerun sink" in view.stats.disabled and "Connection" in view.stats.disabled
    assert view.stats.logged == 0


def test_connects_to_a_grpc_viewer_endpoint():
    """With a Rerun gRPC server listening (the SDK's serve_grpc, as a viewer's proxy), the view connects
    and logs every tick that is >= 1/30 s apart, without disabling itself."""
    import socket
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    server = rr.RecordingStream("test-server")
    uri = server.serve_grpc(grpc_port=port)
    view = LiveView(uri, GEOM)
    out = _out()
    for i in range(60):
        view.offer(T0 + i * 40_000_000, q_at(i * 40), out)  # 25 Hz: none decimated
        time.sleep(0.002)
    view.close()
    st = view.stats
    assert st.disabled == "" and st.logged == 60 and st.decimated == 0 and st.dropped == 0
    server.disconnect()
