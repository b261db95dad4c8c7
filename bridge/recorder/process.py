"""The process sink: the MCAP writer core in a child process; the control process only appends bytes
to a pipe.

`ProcessRecorder` implements `armbridge.recorder.Sink`; the daemon uses this one. `write_raw()` and
`write()` run in the caller: a typed topic is JSON-encoded there (orjson, ~1 µs) and each message
becomes one small framed record in a local buffer. `flush(period_ns)` (the daemon calls it every loop
turn with 2 ms) hands the buffer to a pipe opened O_NONBLOCK (1 MiB where the kernel allows); a write
also flushes once the buffer passes FLUSH_BYTES. The caller never blocks: what the pipe cannot take
waits in a backlog of blocks, and once the estimated backlog (pipe plus local, in messages) reaches
`queue_size`, new messages are dropped and counted. The child hands every record to the writer core,
`armbridge.recorder.writer.RecordingWriter` (chunks, zstd, writes, fsync, rotation, the free-space check
and the ENOSPC transactions), all off the control process's GIL and heap. Why: in the daemon, a
recorder thread held the GIL for up to a switch interval at a time and its queued messages fed the
garbage collector; both made ~0.3 % of 1 kHz ticks late.

Wire format, parent -> child (one pipe): first one length-prefixed pickle (config, metadata,
attachments, prefix, log level, parent pid), then records `<BHQQIq` (op, topic id, log time ns, publish
time ns, payload length, sequence: the raw frame's read id, or -1 for the recorder's per-topic counter)
each followed by its payload. Ops: MSG (a message on a topic id), TOPIC
(defines a topic id: the payload is the topic name, the publish-time field 1 for a typed JSON topic, 0
for raw MAVLink), ROTATE, CLOSE. Child -> parent (a second pipe): length-prefixed pickled dicts
`started` / `start_failed`, `stats` (every STATUS_PERIOD_S and after each rotation), `error`, `final`.

The child ignores SIGINT, SIGTERM and SIGHUP: the parent alone ends it, over the pipe. At end of file
(the parent closed the pipe, or died, even by SIGKILL) it writes everything received, finishes the file
(summary and index) and exits, so a killed daemon still leaves a valid, indexed recording; it also
finishes and exits when it finds itself re-parented. It runs under SCHED_IDLE by default
(`RecorderConfig.process_priority`). If the child dies, the parent sees the status pipe close without
`final`: `error` is set and `on_error` fires (on the status thread); what the child wrote stays in the
file, and `armbridge recover` indexes it.

    python -c "...; armbridge.recorder.process.main(argv)" PACKAGE_ROOT DATA_FD STATUS_FD
    (started by ProcessRecorder only, with this package's root first on sys.path)
"""

from __future__ import annotations

import collections
import fcntl
import logging
import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import termios
import threading
import time
from pathlib import Path
from typing import Callable

from armbridge import topics
from armbridge.recorder.sink import BaseSink, DropLog, RecorderConfig, RecorderError, RecorderStats, check_metadata, \
    default_prefix
from armbridge.recorder.writer import RecordingWriter, check_out_dir

log = logging.getLogger(__name__)

_REC = struct.Struct("<BHQQIq")
_LEN = struct.Struct("<I")
OP_MSG, OP_TOPIC, OP_ROTATE, OP_CLOSE = 1, 2, 3, 4
PIPE_BYTES = 1 << 20  # F_SETPIPE_SZ wish: ~100 ms of 1 kHz recording; the kernel may cap it
FLUSH_BYTES = 32 * 1024  # a write() also flushes when the buffer reaches this
FLUSH_PERIOD_NS = 2_000_000  # the daemon's flush period: at most one pipe write per 2 ms
BACKLOG_BLOCK = 64 * 1024
MEASURE_EVERY = 16  # flushes between two FIONREAD looks at the pipe (for queue_high_water)
STATUS_PERIOD_S = 0.1
START_TIMEOUT_S = 60.0  # the child imports mcap and zstandard; a loaded machine is slow
_F_SETPIPE_SZ = getattr(fcntl, "F_SETPIPE_SZ", 1031)
_FIONREAD = termios.FIONREAD
_FOUR = b"\0\0\0\0"
# The child must run this very code, whatever its working directory holds (`python -m` would put the
# cwd first on sys.path: another checkout there would answer the import). The root is the folder that
# holds the top-level package of this module.
_PACKAGE_ROOT = str(Path(__file__).resolve().parents[__name__.count(".")])
_CHILD_MAIN = (f"import sys; sys.path.insert(0, sys.argv[1]); from {__name__} import main; "
               "raise SystemExit(main(sys.argv[2:]))")


class ProcessRecorder(BaseSink):
    """Records raw MAVLink frames and typed topics to MCAP in a child process.

    The contract of `armbridge.recorder.Sink`, as `ThreadRecorder` keeps it, with these differences: a typed
    message is encoded when `write()` is called (so the caller may reuse the dict; an unencodable one is
    rejected there: counted in `stats.rejected` and `stats.dropped`, logged); `flush()` should be called
    regularly (at least every few ms; `close()` flushes everything); `queue_high_water` is the largest
    backlog seen at a flush, in messages, estimated from the bytes waiting in the local buffer and the
    pipe; `written`, `bytes_written`, `files` and `current_file` are the child's figures as of its last
    status (within STATUS_PERIOD_S, exact after `close()`); `on_error` is called on the status thread.
    """

    def __init__(self, config: RecorderConfig, metadata: dict[str, dict[str, str]],
                 attachments: dict[str, tuple[str, bytes]] | None = None,
                 on_error: Callable[[Exception], None] | None = None) -> None:
        super().__init__(config, on_error, log, "backlog full, closed or unencodable")
        self._metadata, self._attachments = check_metadata(metadata, attachments)
        self._prefix = config.prefix or default_prefix()
        self._buf = bytearray()  # records not yet offered to the pipe
        # what the pipe could not take, in blocks of ~BACKLOG_BLOCK: a partial write never moves the
        # rest of a big buffer (a memmove of megabytes per flush would itself make ticks late)
        self._backlog: collections.deque[bytearray] = collections.deque()
        self._backlog_off = 0  # bytes of _backlog[0] already written
        self._backlog_bytes = 0  # unwritten bytes in _backlog
        self._topic_ids: dict[str, int] = {}
        self._raw_ids: dict[tuple[str, str], int] = {}
        self._started = False
        self._closed = False
        self._rotate_requested = False
        self._bytes_in = 0  # bytes of MSG records appended, for the bytes -> messages estimate
        self._pipe_bytes = 0  # bytes in the pipe at the last measurement (or the pipe size when full)
        self._pipe_size = 65536
        self._flushes = 0
        self._last_flush_ns = 0
        self._limit_bytes = float("inf")  # backlog (bytes) at which messages are dropped
        self._last_behind_log = -1e9
        self._fd = -1
        self._proc: subprocess.Popen | None = None
        self._status_fd = -1
        self._status_thread: threading.Thread | None = None
        self._child: dict = {}  # last stats from the child
        self._final = threading.Event()
        self._rusage = None

    # -- public API ----------------------------------------------------------------------------------
    def start(self) -> "ProcessRecorder":
        """Start the recorder process and wait until it has created the first file (its errors, e.g.
        an existing file or too little free space, raise here as RecorderError / DiskFullError)."""
        if self._started or self._closed:
            raise RecorderError("recorder already started or closed")
        self._started = True
        cfg = self.config
        check_out_dir(cfg.out_dir)  # again here: the folder may have gone since the caller checked it
        data_r, data_w = os.pipe()
        status_r, status_w = os.pipe()
        try:
            try:
                fcntl.fcntl(data_w, _F_SETPIPE_SZ, PIPE_BYTES)
            except OSError as err:  # above /proc/sys/fs/pipe-max-size: the default 64 KiB will do
                log.debug("pipe size %d refused (%s)", PIPE_BYTES, err)
            self._proc = subprocess.Popen(
                [sys.executable, "-c", _CHILD_MAIN, _PACKAGE_ROOT, str(data_r), str(status_w)],
                pass_fds=(data_r, status_w), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                close_fds=True)
        except OSError as err:
            for fd in (data_r, data_w, status_r, status_w):
                os.close(fd)
            raise RecorderError(f"cannot start the recorder process: {err}") from err
        os.close(data_r)
        os.close(status_w)
        self._fd, self._status_fd = data_w, status_r
        init = pickle.dumps({"config": cfg, "metadata": self._metadata, "attachments": self._attachments,
                             "prefix": self._prefix, "log_level": log.getEffectiveLevel(),
                             "parent": os.getpid()})
        try:
            _write_all(data_w, _LEN.pack(len(init)) + init)  # blocking: the child is reading
            first = self._read_status(timeout=START_TIMEOUT_S)
        except (OSError, EOFError, RecorderError) as err:
            self._abort_start()
            raise RecorderError(f"recorder process did not start: {err}") from err
        if first.get("kind") != "started":
            self._abort_start()
            err = first.get("error") or RecorderError(f"recorder process did not start: {first!r}")
            raise err
        self._child = first
        os.set_blocking(data_w, False)
        try:
            size = fcntl.fcntl(data_w, getattr(fcntl, "F_GETPIPE_SZ", 1032))
        except OSError:
            size = 65536
        self._pipe_size = size
        self._accepting = True
        self._status_thread = threading.Thread(target=self._status_loop, name="armbridge-recorder-status",
                                               daemon=True)
        self._status_thread.start()
        log.info("recording to %s (recorder process %d)", first.get("current_file"), self._proc.pid)
        return self

    def write_raw(self, link: str, direction: str, raw: bytes, t_ns: int, read_id: int | None = None) -> bool:
        """Buffer one MAVLink frame as received ("rx") or sent ("tx") on `link` at host time `t_ns`; read_id
        as in `Sink.write_raw` (a link tap's signature)."""
        if type(raw) is not bytes and not isinstance(raw, (bytearray, memoryview)):
            raise TypeError(f"raw must be bytes, not {type(raw).__name__}")
        with self._lock:
            tid = self._raw_ids.get((direction, link))
            if tid is None:
                topic = topics.raw_topic(link, direction)  # ValueError for a direction other than rx/tx
                tid = self._raw_ids[(direction, link)] = self._define(topic, 0)
            return self._put(tid, t_ns, t_ns, raw, topic_name=f"{direction} {link}",
                             sequence=-1 if read_id is None else read_id)

    def write(self, topic: str, log_time_ns: int, message: dict, publish_time_ns: int | None = None,
              critical: bool = False) -> bool:
        """Encode one typed-topic message (a JSON-able dict, see armbridge.topics) and buffer it; `topic`
        must be in `topics.SCHEMAS` (ValueError otherwise: a programming error, raised here).
        critical: the reserved lane (safety transitions): buffered even past the backlog limit, so a
        flood or a slow disk can delay it but never drop it while the recorder runs."""
        tid = self._topic_ids.get(topic)
        if tid is None:
            if topic not in topics.SCHEMAS:
                raise ValueError(f"unknown topic {topic!r}: register its schema in armbridge.topics.SCHEMAS")
            with self._lock:
                tid = self._topic_ids.get(topic)
                if tid is None:
                    tid = self._topic_ids[topic] = self._define(topic, 1)
        if not self._accepting:
            with self._lock:
                self._dropped += 1
            return False
        try:
            data = topics.encode(message)
        except (TypeError, ValueError, OverflowError) as err:
            self._reject(topic, err)
            return False
        with self._lock:
            return self._put(tid, log_time_ns, log_time_ns if publish_time_ns is None else publish_time_ns,
                             data, topic_name=topic, critical=critical)

    def flush(self, period_ns: int = 0) -> None:
        """Hand the buffered records to the recorder process, unless the last hand-over was less than
        `period_ns` ago (the daemon calls flush(FLUSH_PERIOD_NS) every loop turn). Never blocks: what
        the pipe cannot take now stays buffered."""
        now = time.monotonic_ns()
        if now - self._last_flush_ns >= period_ns or self._rotate_requested:
            with self._lock:
                self._last_flush_ns = now
                self._flush()

    def rotate(self) -> None:
        """Ask the recorder process to finish the current file and continue in the next part (at the
        next flush). Thread- and signal-safe (it only sets a flag)."""
        self._rotate_requested = True

    def close(self, timeout: float | None = None) -> None:
        """Stop accepting, hand over everything buffered, let the child drain and finish the file, and
        wait for it (up to `timeout` s; None: as long as it takes). Idempotent."""
        with self._lock:
            self._accepting = False
            already, self._closed = self._closed, True
            if already or self._proc is None:
                return
            deadline = None if timeout is None else time.monotonic() + timeout
            self._flush()
            self._buf += _REC.pack(OP_CLOSE, 0, 0, 0, 0, -1)
            while (self._buf or self._backlog) and self._fd >= 0:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    break
                try:
                    select.select([], [self._fd], [], 0.5 if left is None else min(left, 0.5))
                except OSError:
                    break
                self._flush()
            if self._buf or self._backlog:
                lost = self._discard_unsent()
                self._dropped += lost
                log.error("recorder process did not take the last %d messages in time", lost)
            if self._fd >= 0:
                os.close(self._fd)  # EOF: the child finishes even without the CLOSE record
                self._fd = -1
        left = None if deadline is None else max(0.0, deadline - time.monotonic())
        if self._status_thread is not None:
            self._status_thread.join(left)
        if self._dropped:
            log.warning("recorder dropped %d items in total (%d in the recorder process)",
                        self.stats.dropped, self._child.get("dropped", 0))
        try:
            _, status, self._rusage = os.wait4(self._proc.pid, 0 if self._final.is_set() or left is None
                                               else os.WNOHANG)
            if status or not self._final.is_set():
                log.info("recorder process ended with status %#x", status)
        except ChildProcessError:
            pass
        if self._status_thread is not None and self._status_thread.is_alive():
            log.error("recorder process still writing after %.1f s", timeout or 0)

    @property
    def started(self) -> bool:
        return self._started

    @property
    def pid(self) -> int | None:
        """The recorder process's id (None before start)."""
        return self._proc.pid if self._proc is not None else None

    @property
    def child_rusage(self):
        """The recorder process's resource usage after close() (os.wait4's), else None."""
        return self._rusage

    @property
    def paths(self) -> list[Path]:
        """Files created so far, in order (the last one may still be open)."""
        return list(self._child.get("files", []))

    @property
    def stats(self) -> RecorderStats:
        c = self._child
        return RecorderStats(
            enqueued=self._enqueued, written=c.get("written", 0), dropped=self._dropped + c.get("dropped", 0),
            queue_high_water=self._high_water, bytes_written=c.get("bytes_written", 0),
            files=list(c.get("files", [])), current_file=c.get("current_file"),
            error=self._error_text(), rejected=self._rejected + c.get("rejected", 0))

    # -- caller side (under the lock) ----------------------------------------------------------------
    def _define(self, topic: str, typed: int) -> int:
        tid = len(self._topic_ids) + len(self._raw_ids) + 1
        if tid > 0xFFFF:
            raise ValueError("more than 65535 topics")
        name = topic.encode()
        self._buf += _REC.pack(OP_TOPIC, tid, 0, typed, len(name), -1)
        self._buf += name
        return tid

    def _put(self, tid: int, log_time, publish_time, data, topic_name: str, critical: bool = False,
             sequence: int = -1) -> bool:
        if not self._accepting:
            self._dropped += 1
            return False
        buf = self._buf
        if self._enqueued and not critical and \
                (len(buf) + self._backlog_bytes + self._pipe_bytes) >= self._limit_bytes:
            self._dropped += 1
            self._drops.poll(self._dropped, time.monotonic())
            return False
        try:
            head = _REC.pack(OP_MSG, tid, log_time, publish_time, len(data), sequence)
        except struct.error:
            try:
                head = _REC.pack(OP_MSG, tid, int(log_time), int(publish_time), len(data), int(sequence))
            except (struct.error, TypeError, ValueError, OverflowError) as err:
                self._reject_locked(topic_name, ValueError(f"timestamp or read id out of range: {err}"))
                return False
        if self._rotate_requested:
            self._rotate_requested = False
            buf += _REC.pack(OP_ROTATE, 0, 0, 0, 0, -1)
        buf += head
        buf += data
        self._enqueued += 1
        self._bytes_in += _REC.size + len(data)
        if len(buf) >= FLUSH_BYTES:
            self._flush()
        return True

    def _reject(self, topic: str, err: Exception) -> None:
        with self._lock:
            self._reject_locked(topic, err)

    def _flush(self) -> None:
        if self._rotate_requested:
            self._rotate_requested = False
            self._buf += _REC.pack(OP_ROTATE, 0, 0, 0, 0, -1)
        fd = self._fd
        if fd < 0:
            return
        buf = self._buf
        backlog = self._backlog
        try:
            if buf:
                n = 0
                if not backlog:
                    try:
                        n = os.write(fd, buf)
                    except BlockingIOError:
                        pass
                if n < len(buf):  # keep order: behind what is already waiting
                    rest = memoryview(buf)[n:]
                    if backlog and len(backlog[-1]) < BACKLOG_BLOCK:
                        backlog[-1] += rest
                    else:
                        backlog.append(bytearray(rest))
                    rest.release()
                    self._backlog_bytes += len(buf) - n
                buf.clear()
            while backlog:
                head = backlog[0]
                with memoryview(head) as view:
                    try:
                        n = os.write(fd, view[self._backlog_off:])
                    except BlockingIOError:
                        break
                self._backlog_off += n
                self._backlog_bytes -= n
                if self._backlog_off < len(head):
                    break  # the pipe is full
                backlog.popleft()
                self._backlog_off = 0
        except OSError as err:  # EPIPE: the child is gone; the status thread reports why
            lost = self._discard_unsent()
            self._dropped += lost
            os.close(fd)
            self._fd = -1
            self._accepting = False
            log.error("recorder process pipe closed (%s): %d buffered messages lost", err, lost)
            return
        self._flushes += 1
        if backlog:  # the pipe took less than offered: it is full
            self._pipe_bytes = self._pipe_size
        elif self._pipe_bytes == self._pipe_size or self._flushes % MEASURE_EVERY == 0:
            # not every flush: an ioctl costs about as much as the write
            try:
                self._pipe_bytes = struct.unpack("i", fcntl.ioctl(fd, _FIONREAD, _FOUR))[0]
            except OSError:
                self._pipe_bytes = 0
        if self._enqueued:
            per_msg = self._bytes_in / self._enqueued
            backlog = int((self._backlog_bytes + self._pipe_bytes) / per_msg)
            if backlog > self._high_water:
                self._high_water = backlog
            if backlog * 2 > self.config.queue_size and time.monotonic() - self._last_behind_log >= 10.0:
                self._last_behind_log = time.monotonic()
                log.warning("the recorder process is %d messages behind (queue_size %d): the CPU is "
                            "overloaded or the disk slow; drops follow if it does not catch up",
                            backlog, self.config.queue_size)
            self._limit_bytes = self.config.queue_size * per_msg
        self._drops.poll(self._dropped, time.monotonic())

    def _discard_unsent(self) -> int:
        """Drop everything not yet in the pipe; returns the number of messages in it."""
        parts = [memoryview(b) for b in self._backlog]
        if parts:
            parts[0] = parts[0][self._backlog_off:]
        n = self._count_records(b"".join(parts) + bytes(self._buf))
        self._backlog.clear()
        self._backlog_off = self._backlog_bytes = 0
        self._buf.clear()
        return n

    @staticmethod
    def _count_records(buf) -> int:
        """MSG records in a buffer that starts at a record boundary (a torn tail counts as one)."""
        n = pos = 0
        view = memoryview(buf)
        while pos + _REC.size <= len(view):
            op, _, _, _, length, _ = _REC.unpack_from(view, pos)
            n += op == OP_MSG
            pos += _REC.size + length
        return n + (0 < len(view) - pos)

    # -- status channel ------------------------------------------------------------------------------
    def _read_status(self, timeout: float | None = None) -> dict:
        head = _read_exact(self._status_fd, _LEN.size, timeout)
        return pickle.loads(_read_exact(self._status_fd, _LEN.unpack(head)[0], timeout))

    def _status_loop(self) -> None:
        try:
            while True:
                try:
                    msg = self._read_status()
                except EOFError:
                    break
                kind = msg.get("kind")
                if kind == "error":
                    self._child = msg
                    self._fail(msg["error"])
                elif kind == "final":
                    self._child = msg
                    self._final.set()
                else:
                    self._child = msg
        except Exception as err:  # a garbled status is as bad as a dead child
            log.exception("recorder status channel failed")
            self._fail(RecorderError(f"recorder status channel failed: {err}"))
        finally:
            os.close(self._status_fd)
            self._status_fd = -1
        if not self._final.is_set():
            code = self._proc.wait(timeout=5) if self._proc is not None else None
            how = (f"killed by signal {-code}" if code is not None and code < 0 else f"exit status {code}")
            self._fail(RecorderError(f"recorder process died ({how}); the file is recoverable with "
                                     f"'armbridge recover'"))

    def _fail(self, err: Exception) -> None:
        with self._lock:
            if not self._failed_locked(err):
                return
            if not self._final.is_set() and self._child.get("kind") != "error":
                # the child died: everything not confirmed written is lost
                lost = self._enqueued - self._child.get("written", 0) - self._child.get("dropped", 0)
                self._dropped += max(0, lost)
                self._discard_unsent()
        log.error("recording stopped: %s (later writes are dropped)", err)
        self._report(err)

    def _abort_start(self) -> None:
        for fd in (self._fd, self._status_fd):
            if fd >= 0:
                os.close(fd)
        self._fd = self._status_fd = -1
        try:
            self._proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        self._closed = True


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def _read_exact(fd: int, n: int, timeout: float | None = None) -> bytes:
    deadline = None if timeout is None else time.monotonic() + timeout
    out = bytearray()
    while len(out) < n:
        if deadline is not None:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                raise RecorderError(f"no answer from the recorder process in {timeout:.0f} s")
        chunk = os.read(fd, n - len(out))
        if not chunk:
            raise EOFError("recorder process closed its status pipe")
        out += chunk
    return bytes(out)


# -- the child ---------------------------------------------------------------------------------------
class _Child:
    """The recorder process: reads records from the parent and hands them to the writer core."""

    def __init__(self, data_fd: int, status_fd: int) -> None:
        self.fd = data_fd
        self.status_fd = status_fd
        self.status_ok = True
        self.error: Exception | None = None  # the failure that stopped the recording
        self.dropped = 0  # rejected, lost with a failed chunk, or received after the failure
        self.rejected = 0
        self.topics: dict[int, tuple[str, object]] = {}
        self.drops = DropLog(log, "rejected, or lost with the recording")

    def send(self, msg: dict) -> None:
        if not self.status_ok:
            return
        data = pickle.dumps(msg)
        try:
            _write_all(self.status_fd, _LEN.pack(len(data)) + data)
        except OSError:  # the parent is gone: carry on, finishing the file matters more
            self.status_ok = False

    def status(self, kind: str, **extra) -> None:
        w = self.writer
        self.send({"kind": kind, "written": w.written, "dropped": self.dropped, "bytes_written": w.bytes_written,
                   "files": list(w.files), "current_file": w.current_file, "rejected": self.rejected, **extra})

    def fail(self, err: Exception) -> None:
        """The recording stopped: keep what can be kept, tell the parent; later records are dropped."""
        if self.error is not None:
            return
        self.error = err
        log.error("recording stopped: %s (later writes are dropped)", err)
        self.dropped += self.writer.abort()
        self.status("error", error=err)

    def run(self) -> int:
        init = pickle.loads(_read_exact(self.fd, _LEN.unpack(_read_exact(self.fd, _LEN.size))[0]))
        logging.basicConfig(level=init["log_level"], stream=sys.stderr,
                            format="%(asctime)s %(levelname)-7s %(name)s[%(process)d]: %(message)s")
        parent = init["parent"]
        cfg: RecorderConfig = init["config"]
        cfg.prefix = init["prefix"]
        _set_priority(cfg.process_priority)
        _set_cpus(cfg.cpus)
        self.writer = w = RecordingWriter(cfg, init["metadata"], init["attachments"])
        try:
            w.open()
        except Exception as err:
            self.send({"kind": "start_failed", "error": err if isinstance(err, RecorderError)
                       else RecorderError(f"{type(err).__name__}: {err}")})
            return 1
        self.status("started")
        last_status = time.monotonic()
        pending = bytearray()
        eof = closing = False
        while not (eof or closing):
            ready = select.select([self.fd], [], [], STATUS_PERIOD_S)[0]
            got = 0
            if ready:
                data = os.read(self.fd, PIPE_BYTES)
                if not data:
                    eof = True
                got = len(data)
                pending += data
            elif os.getppid() != parent:  # re-parented: whoever holds the pipe, the daemon is gone
                log.error("parent %d gone without closing the recording; finishing the file", parent)
                eof = True
            consumed, closing = self.handle(pending)
            del pending[:consumed]
            now = time.monotonic()
            self.guarded(w.tick, now)
            self.drops.poll(self.dropped, now)
            if now - last_status >= STATUS_PERIOD_S:
                last_status = now
                self.status("stats")
            if got and got < 65536 and not (eof or closing):
                time.sleep(0.005)  # let records pile up: fewer, larger reads, fewer wake-ups
        if pending:
            log.error("recorder process: %d bytes of a torn record at the end of the pipe", len(pending))
        if eof and not closing:
            log.warning("the recording's pipe closed without a close request (parent gone?): finishing the file")
        self.guarded(w.finish)
        self.status("final", cpu_s=time.process_time())
        return 0

    def guarded(self, step, *args) -> None:
        """Run one writer step unless the recording has failed; a failure stops the recording."""
        if self.error is None:
            try:
                step(*args)
            except Exception as err:
                self.fail(err)

    def handle(self, buf: bytearray) -> tuple[int, bool]:
        """Parse and write the complete records in `buf`; returns (bytes consumed, close requested)."""
        view = memoryview(buf)
        pos, end, size = 0, len(view), _REC.size
        unpack = _REC.unpack_from
        write = self.writer.write
        closing = False
        while pos + size <= end:
            op, tid, t_log, t_pub, length, seq = unpack(view, pos)
            if pos + size + length > end:
                break
            body = pos + size
            pos = body + length
            if op == OP_MSG:
                if self.error is not None:
                    self.dropped += 1
                    continue
                topic, schema = self.topics[tid]
                try:
                    write(topic, bytes(view[body:pos]), t_log, t_pub, schema, None if seq < 0 else seq)
                except (TypeError, ValueError, OverflowError) as err:  # a bad record: counted, logged
                    self.rejected += 1
                    self.dropped += 1
                    self.drops.rejected(topic, self.rejected, err)
                except Exception as err:
                    self.fail(err)
            elif op == OP_TOPIC:
                name = bytes(view[body:pos]).decode()
                self.topics[tid] = (name, topics.SCHEMAS[name] if t_pub else None)
            elif op == OP_ROTATE:
                self.guarded(self.writer.rotate)
                self.status("stats")
            elif op == OP_CLOSE:
                closing = True
                break
            else:
                view.release()
                raise RecorderError(f"unknown record op {op} from the parent")
        view.release()
        return pos, closing


def _set_priority(how: str) -> None:
    """Lower this process's CPU priority (RecorderConfig.process_priority): on a machine with few cores
    the control loop and the link must win every wake-up; the recorder has the pipe (~1 s of 1 kHz
    recording) and the parent's backlog (queue_size messages) to catch up."""
    try:
        if how == "idle" and hasattr(os, "SCHED_IDLE"):
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        elif how == "batch" and hasattr(os, "SCHED_BATCH"):
            os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
            os.nice(10)
    except OSError as err:
        log.warning("cannot set the recorder process's CPU priority to %s: %s", how, err)


def _set_cpus(cpus: tuple[int, ...]) -> None:
    """Keep this process (and the threads it starts) on `cpus` (RecorderConfig.cpus; empty: as inherited)."""
    if not cpus:
        return
    try:
        os.sched_setaffinity(0, cpus)
    except (OSError, ValueError) as err:
        log.warning("cannot keep the recorder process on CPUs %s: %s", list(cpus), err)


def main(argv: list[str]) -> int:
    # The parent alone ends the recording: a Ctrl-C or a systemd stop aimed at the process group must
    # not cut the file short before the daemon has written its last set-points.
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    data_fd, status_fd = int(argv[0]), int(argv[1])
    return _Child(data_fd, status_fd).run()


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
