"""`armbridge export FILE... --parquet DIR`: one Parquet table per topic, many sessions side by side.

Layout: a clinic's archive reads as one table per topic (a directory of files, one per session) with
pandas, polars, DuckDB, Spark, Dask:

    DIR/<table>/<file stem>.parquet       <table> = topic without the leading "/", "/" -> "."
                                          (arm.joint_state, synergy.status, mavlink.rx.arm)

Not hive-style `session=<stem>/` directories: the session is a real column inside every file (so one
file read alone still says where it came from), and readers that infer hive partitions (pyarrow's
read_table) refuse a partition key that is also a file column.

Columns: `log_time_ns`, `publish_time_ns` int64 ns; JSON numbers int64 / float64 (null -> NaN for
floats), bools, strings; fixed-length arrays (position[5], velocity[6], u[3], ...) as
fixed_size_list<float64 | int64>; nested objects flattened with "_" (memory_phi, references_alpha_s),
but a {sec, nsec} time object is one int64 ns column named as older recordings' integer field
(t_device -> t_device_ns, t_rx -> rx_ns, t_tx -> tx_ns: armbridge.topics.TIME_FIELDS);
anything else (the /tf transforms list) as a JSON text column `<name>_json`. Raw /mavlink channels:
`log_time_ns`, `publish_time_ns`, `link`, `direction`, `data` (binary: the exact frame bytes). Every
table has a `session` string column (the file stem).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

import numpy as np

from armbridge.offline.recording import RecordingError, Session, load_session
from armbridge.topics import ns_columns

log = logging.getLogger(__name__)


def table_name(topic: str) -> str:
    return topic.strip("/").replace("/", ".") or "root"


def _arrow_column(arr: np.ndarray):
    import pyarrow as pa
    if arr.dtype.kind == "O":
        return pa.array([json.dumps(v) for v in arr], pa.string()), True
    if arr.ndim == 2:
        typ = pa.int64() if arr.dtype.kind in "iu" else pa.float64() if arr.dtype.kind == "f" else None
        flat = pa.array(arr.reshape(-1), typ)
        return pa.FixedSizeListArray.from_arrays(flat, arr.shape[1]), False
    if arr.dtype.kind == "U":
        return pa.array(arr.tolist(), pa.string()), False
    if arr.dtype.kind in "iu":
        return pa.array(arr.astype(np.int64), pa.int64()), False
    return pa.array(arr), False


def session_tables(session: Session, stem: str) -> dict:
    """topic -> pyarrow.Table for every loaded topic (typed and raw)."""
    import pyarrow as pa
    tables = {}
    for topic, cols in session.topics.items():
        cols = ns_columns(topic, cols)  # a time object -> one int64 ns column (old recordings: already)
        names, arrays = [], []
        for name, arr in cols.items():
            a, is_json = _arrow_column(arr)
            names.append(name.replace(".", "_") + ("_json" if is_json else ""))
            arrays.append(a)
        n = len(cols["log_time_ns"])
        names.append("session")
        arrays.append(pa.array([stem] * n, pa.string()))
        tables[topic] = pa.Table.from_arrays(arrays, names=names)
    for topic, rc in session.raw.items():
        n = len(rc.data)
        tables[topic] = pa.Table.from_arrays(
            [pa.array(rc.log_time_ns, pa.int64()),
             pa.array(rc.log_time_ns if rc.publish_time_ns is None else rc.publish_time_ns, pa.int64()),
             pa.array([rc.link] * n, pa.string()), pa.array([rc.direction] * n, pa.string()),
             pa.array(rc.data, pa.binary()), pa.array([stem] * n, pa.string())],
            names=["log_time_ns", "publish_time_ns", "link", "direction", "data", "session"])
    return tables


def export_session(session: Session, out_dir: Path, stem: str) -> list[Path]:
    """Write one part file per topic under out_dir; returns the files written."""
    import pyarrow.parquet as pq
    written = []
    for topic, table in session_tables(session, stem).items():
        d = out_dir / table_name(topic)
        d.mkdir(parents=True, exist_ok=True)
        path = d / f"{stem}.parquet"
        pq.write_table(table, path, compression="zstd")
        written.append(path)
    return written


def cli(argv: list[str], prog: str = "armbridge export") -> int:
    ap = argparse.ArgumentParser(prog=prog, description="Export recordings to Parquet, one table per topic "
                                 "(see docs/analysis.md). Exit 0 ok, 1 a file was damaged (its readable part "
                                 "is exported), 2 bad arguments.")
    ap.add_argument("files", nargs="+", metavar="FILE", help="MCAP recording(s)")
    ap.add_argument("--parquet", required=True, metavar="DIR", help="output directory (created if missing)")
    args = ap.parse_args(argv)
    from armbridge.offline.analysis import _check_file
    bad = [m for m in (_check_file(f) for f in args.files) if m]
    if bad:
        for m in bad:
            print(f"{prog}: error: {m}", file=sys.stderr)
        return 2
    out = Path(args.parquet)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        print(f"{prog}: error: --parquet {out}: cannot create: {err.strerror or err}", file=sys.stderr)
        return 2
    if not os.access(out, os.W_OK):
        print(f"{prog}: error: --parquet {out}: not writable", file=sys.stderr)
        return 2
    stems = [Path(f).stem for f in args.files]
    if len(set(stems)) != len(stems):
        print(f"{prog}: error: two files share a name (stem); sessions are keyed by it", file=sys.stderr)
        return 2
    status = 0
    for f in args.files:
        try:
            session = load_session(f, progress=sys.stderr.isatty())
        except RecordingError as err:
            print(f"{prog}: error: {err}", file=sys.stderr)
            return 2
        for e in session.errors:
            print(f"{prog}: {f}: damaged recording, exporting what is readable: {e}", file=sys.stderr)
            status = 1
        files = export_session(session, out, Path(f).stem)
        print(f"{f}: {len(files)} tables -> {out}")
    return status
