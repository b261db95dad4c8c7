"""The recorder: raw frames and typed topics to MCAP, off the control thread, crash-safe, rotating.

    sink.py     the `Sink` protocol the daemon records through; RecorderConfig, RecorderStats, errors
    writer.py   the one MCAP writer core: `McapFile` (one file, every write a transaction) and
                `RecordingWriter` (parts, metadata, channels, chunk / fsync / rotation / free-space policy)
    thread.py   `ThreadRecorder`: the writer core on a thread of the caller's process
    process.py  `ProcessRecorder`: the writer core in a child process, fed through a pipe (the daemon's)
    scan.py     the damage-tolerant MCAP scanner shared by the session reader and recover
    recover.py  `armbridge recover`: a valid, indexed MCAP of everything readable in a damaged file

The topic contract is armbridge.topics / logs/README.md.
"""

from armbridge.recorder.sink import (
    OUT_DIR_REASONS,
    BaseSink,
    DiskFullError,
    MiB,
    OutDirError,
    RecorderConfig,
    RecorderError,
    RecorderStats,
    Sink,
    check_metadata,
    default_prefix,
)
from armbridge.recorder.writer import LIBRARY, PROFILE, McapFile, RecordingWriter, check_out_dir, part_path
from armbridge.recorder.thread import ThreadRecorder
from armbridge.recorder.process import FLUSH_PERIOD_NS, ProcessRecorder

__all__ = [
    "FLUSH_PERIOD_NS", "LIBRARY", "OUT_DIR_REASONS", "PROFILE", "BaseSink", "DiskFullError", "McapFile", "MiB",
    "OutDirError",
    "ProcessRecorder", "RecorderConfig", "RecorderError", "RecorderStats", "RecordingWriter", "Sink",
    "ThreadRecorder", "check_metadata", "check_out_dir", "default_prefix", "part_path",
]
