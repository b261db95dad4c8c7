"""armbridge export --parquet: one typed Parquet table per topic whose values equal the MCAP contents."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader

from armbridge.topics import TIME_FIELDS, time_ns
from session_factory import SessionSpec, write_session

ARMBRIDGE = str(Path(sys.executable).with_name("armbridge"))
SPEC = SessionSpec(idle=100, seg=(300, 200, 200, 200, 200), fault_ticks=200, late_ticks=(150,),
                   limited={"joint_velocity": (200, 260)})


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    d = tmp_path_factory.mktemp("export")
    a, b = d / "monday.mcap", d / "tuesday.mcap"
    write_session(a, SPEC)
    write_session(b, SessionSpec(**{**SPEC.__dict__, "seed": 7, "t0_ns": SPEC.t0_ns + 86_400_000_000_000}))
    out = subprocess.run([ARMBRIDGE, "export", str(a), str(b), "--parquet", str(d / "pq")],
                         capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr
    return a, b, d / "pq"


def _reference(path):
    out: dict = {}
    with open(path, "rb") as fh:
        for _s, ch, m in make_reader(fh).iter_messages(log_time_order=False):
            out.setdefault(ch.topic, []).append((m.log_time, m.publish_time, m.data))
    return out


def _flat(d, prefix="", times=None):
    for k, v in d.items():
        if times and k in times:  # a time object: one int64 ns column (topics.TIME_FIELDS)
            yield times[k], time_ns(v)
        elif isinstance(v, dict):
            yield from _flat(v, prefix + k + "_")
        else:
            yield prefix + k, v


def test_round_trip_every_topic(exported):
    """Read back with pyarrow, each table equals the MCAP contents message for message: times, every JSON
    field (arrays as fixed-size lists, nested objects as a_b columns, /tf as JSON text), raw frame bytes."""
    a, _, pqdir = exported
    ref = _reference(a)
    for topic, msgs in ref.items():
        table = pq.read_table(pqdir / topic.strip("/").replace("/", ".") / "monday.parquet")
        assert table.num_rows == len(msgs), topic
        assert table.column("log_time_ns").to_pylist() == [m[0] for m in msgs]
        assert table.column("publish_time_ns").to_pylist() == [m[1] for m in msgs]
        assert set(table.column("session").to_pylist()) == {"monday"}
        if topic.startswith("/mavlink/"):
            assert table.schema.field("data").type == pa.binary()
            assert table.column("data").to_pylist() == [m[2] for m in msgs]
            continue
        cols = table.to_pydict()
        for i, (_, _, data) in enumerate(msgs):
            for key, value in _flat(json.loads(data), times=TIME_FIELDS.get(topic)):
                if isinstance(value, list) and value and isinstance(value[0], dict):
                    assert json.loads(cols[key + "_json"][i]) == value
                elif value is None:
                    assert np.isnan(cols[key][i]), (topic, key)
                else:
                    assert cols[key][i] == value, (topic, key, i)


def test_column_types(exported):
    """Timestamps are int64 ns, arrays fixed-size lists, counters int64, flags bool, modes strings."""
    _, _, pqdir = exported
    js = pq.read_schema(pqdir / "arm.joint_state" / "monday.parquet")
    assert js.field("log_time_ns").type == pa.int64() and js.field("t_device_ns").type == pa.int64()
    assert js.field("position").type == pa.list_(pa.float64(), 5)
    assert js.field("flags").type == pa.list_(pa.int64(), 6)
    st = pq.read_schema(pqdir / "synergy.status" / "monday.parquet")
    assert st.field("mode").type == pa.string() and st.field("memory_phi").type == pa.float64()
    assert pq.read_schema(pqdir / "bridge.timing" / "monday.parquet").field("late").type == pa.bool_()


def test_sessions_query_together(exported):
    """A topic's directory reads as one table over all sessions, told apart by the session column."""
    a, b, pqdir = exported
    t = pq.read_table(pqdir / "bridge.timing")
    counts = {s: t.column("session").to_pylist().count(s) for s in ("monday", "tuesday")}
    assert counts == {"monday": len(_reference(a)["/bridge/timing"]), "tuesday": len(_reference(b)["/bridge/timing"])}


def test_export_bad_arguments_exit_2(tmp_path):
    """A missing file or an output path that cannot be a directory: a clear error and exit 2."""
    out = subprocess.run([ARMBRIDGE, "export", str(tmp_path / "none.mcap"), "--parquet", str(tmp_path / "o")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "no such file" in out.stderr
    blocker = tmp_path / "file"
    blocker.write_text("x")
    good = tmp_path / "good.mcap"
    write_session(good, SPEC)
    out = subprocess.run([ARMBRIDGE, "export", str(good), "--parquet", str(blocker / "o")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "cannot create" in out.stderr
