"""The daemon's recorder: every packet received and sent, as a rotating set of tlog files.

:meth:`Recorder.write` only appends to an in-memory list (cheap, from the event loop); a
writer thread wakes every ``flush_interval_s``, writes what was queued as tlog records
(interfaces.md section 2), flushes and ``fsync``\\ s the file, so a crash or a power cut loses at
most the last interval. A file is closed (fsynced) and the next one started when it reaches
``max_file_bytes`` or is ``max_file_s`` old; after each rotation the oldest recordings in the
directory are deleted until they and a full file being written fit in ``max_total_bytes``
(the file being written is never deleted).

Files are named ``quadlocd-YYYYmmddTHHMMSSZ-NNN.tlog`` (UTC wall-clock time of opening, then
a number counting files opened within that second), so their names sort by time. Timestamps are
made non-decreasing (a clock stepped back is recorded at the last time and counted in
``clock_steps``). Errors of the disk (full, removed, read-only) are logged and counted, and
writing is retried at the next interval; the queue is bounded (``max_queue_bytes``): what does
not fit is dropped and counted, never the daemon's memory.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import structlog

from quadlocd.core.errors import InputError
from quadlocd.protocols.tlog import TlogWriter

_log = structlog.get_logger(__name__)

SUFFIX = ".tlog"
PREFIX = "quadlocd-"


@dataclass
class RecorderStats:
    """Counters of the recorder (records and bytes written, files opened, losses and errors)."""

    records: int = 0
    bytes: int = 0
    files: int = 0
    pruned: int = 0
    dropped: int = 0
    clock_steps: int = 0
    write_errors: int = 0
    last_flush_monotonic: float | None = None


class Recorder:
    """Rotating tlog recorder with a writer thread (module docstring).

    ``directory`` is created if missing; :meth:`open` raises :class:`InputError` when it cannot
    be written. Use as a context manager, or call :meth:`open` and :meth:`close`.
    """

    def __init__(self, directory: str | os.PathLike[str], *, max_file_bytes: int, max_total_bytes: int,
                 flush_interval_s: float = 1.0, max_file_s: float = 3600.0,
                 max_queue_bytes: int = 64_000_000) -> None:
        if not (0 < max_file_bytes <= max_total_bytes and flush_interval_s > 0.0 and max_file_s > 0.0):
            raise ValueError("recorder limits must be positive with max_file_bytes <= max_total_bytes")
        self.directory = Path(directory)
        self.max_file_bytes = max_file_bytes
        self.max_total_bytes = max_total_bytes
        self.flush_interval_s = flush_interval_s
        self.max_file_s = max_file_s
        self.max_queue_bytes = max_queue_bytes
        self.stats = RecorderStats()
        self.current_path: Path | None = None
        self._queue: list[tuple[int, bytes]] = []
        self._queued_bytes = 0
        self._last_usec = 0
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._file: BinaryIO | None = None
        self._writer: TlogWriter | None = None
        self._file_bytes = 0
        self._file_opened = 0.0

    # -- the event-loop side ----------------------------------------------------------------

    def open(self) -> None:
        """Create the directory, open the first file and start the writer thread."""
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            self._open_file()
        except OSError as exc:
            raise InputError(f"{self.directory}: cannot write recordings: {exc.strerror or exc}") from exc
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    def write(self, t_unix_s: float, packet: bytes) -> None:
        """Queue one record: the packet as received or sent at ``t_unix_s`` (UNIX s)."""
        t_usec = round(t_unix_s * 1e6)
        with self._lock:
            if t_usec < self._last_usec:
                self.stats.clock_steps += 1
                t_usec = self._last_usec
            self._last_usec = t_usec
            if self._queued_bytes + len(packet) > self.max_queue_bytes:
                self.stats.dropped += 1
                return
            self._queue.append((t_usec, packet))
            self._queued_bytes += len(packet) + 8

    def close(self) -> None:
        """Write everything queued, fsync and close the file, stop the thread; idempotent."""
        thread = self._thread
        if thread is not None:
            self._stopping = True
            self._wake.set()
            thread.join()
            self._thread = None
        empty = self._file is not None and self._file_bytes == 0
        self._close_file()
        if empty and self.current_path is not None:  # a file opened by the last rotation, never written
            with contextlib.suppress(OSError):
                self.current_path.unlink()

    def __enter__(self) -> Recorder:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the writer thread --------------------------------------------------------------------

    def _run(self) -> None:
        while True:
            stopping = self._stopping
            self._flush()
            if stopping:
                return
            self._wake.wait(self.flush_interval_s)
            self._wake.clear()

    def _flush(self) -> None:
        with self._lock:
            batch, self._queue = self._queue, []
            self._queued_bytes = 0
        try:
            if self._writer is None:
                self._open_file()
            assert self._writer is not None and self._file is not None
            for t_usec, packet in batch:
                self._writer.write_packet(t_usec, packet)
                self._file_bytes += 8 + len(packet)
            self._file.flush()
            os.fsync(self._file.fileno())
        except (OSError, ValueError) as exc:
            self.stats.write_errors += 1
            self.stats.dropped += len(batch)
            _log.error("recording write failed", path=str(self.current_path), error=str(exc))
            self._close_file()
            return
        self.stats.records += len(batch)
        self.stats.bytes += sum(8 + len(p) for _, p in batch)
        self.stats.last_flush_monotonic = time.monotonic()
        if self._file_bytes >= self.max_file_bytes or time.monotonic() - self._file_opened >= self.max_file_s:
            self._close_file()
            try:
                self._open_file()
            except OSError as exc:
                self.stats.write_errors += 1
                _log.error("recording rotation failed", directory=str(self.directory), error=str(exc))

    def _open_file(self) -> None:
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        n = 0
        while (path := self.directory / f"{PREFIX}{stamp}-{n:03d}{SUFFIX}").exists():
            n += 1
        self._file = open(path, "xb")  # noqa: SIM115 (closed in _close_file)
        self._writer = TlogWriter(self._file)
        self.current_path = path
        self._file_bytes = 0
        self._file_opened = time.monotonic()
        self.stats.files += 1
        _log.info("recording", path=str(path))
        self._prune()

    def _close_file(self) -> None:
        f, self._file, self._writer = self._file, None, None
        if f is None:
            return
        with contextlib.suppress(OSError):
            f.flush()
            os.fsync(f.fileno())
        with contextlib.suppress(OSError):
            f.close()

    def _prune(self) -> None:
        """Delete the oldest recordings until the directory's total fits the budget."""
        try:
            files = sorted((p for p in self.directory.glob(f"*{SUFFIX}") if p.is_file()),
                           key=lambda p: (p.stat().st_mtime, p.name))
            sizes = {p: p.stat().st_size for p in files}
        except OSError:
            return
        total = sum(sizes.values()) - sizes.get(self.current_path, 0) if self.current_path else sum(sizes.values())
        for path in files:
            if total + self.max_file_bytes <= self.max_total_bytes:  # room for the file being written
                break
            if path == self.current_path:
                continue
            try:
                path.unlink()
            except OSError as exc:
                _log.warning("cannot prune recording", path=str(path), error=str(exc))
                continue
            total -= sizes[path]
            self.stats.pruned += 1
            _log.info("recording pruned", path=str(path), bytes=sizes[path])
