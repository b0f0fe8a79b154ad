"""The recorder: complete, replayable files; flushed within the interval; rotation and pruning."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from quadlocd.core.errors import InputError
from quadlocd.pipeline.recorder import Recorder
from quadlocd.protocols import mavlink
from quadlocd.protocols.tlog import TlogReader

T0 = 1_800_000_000.0


def packets(n: int) -> list[bytes]:
    mav = mavlink.new_mav(1, 197)
    out = []
    for k in range(n):
        out.append(bytes(mavlink.build_timesync(0, k + 1).pack(mav)))
        mav.seq = (mav.seq + 1) % 256
    return out


def read_all(directory: Path) -> list[tuple[int, int]]:
    """(time µs, ts1) of every record in the directory's recordings, in file-name order."""
    out = []
    for path in sorted(directory.glob("*.tlog")):
        out += [(r.t_usec, r.msg.ts1) for r in TlogReader(path) if r.msg is not None]
    return out


def test_everything_written_is_read_back_in_order(tmp_path: Path) -> None:
    pk = packets(500)
    with Recorder(tmp_path, max_file_bytes=10_000_000, max_total_bytes=20_000_000) as rec:
        for k, p in enumerate(pk):
            rec.write(T0 + 0.01 * k, p)
    got = read_all(tmp_path)
    assert [ts1 for _, ts1 in got] == list(range(1, 501))
    assert got[10][0] == round((T0 + 0.1) * 1e6) & ~3
    assert rec.stats.records == 500 and rec.stats.dropped == 0


def test_data_reach_the_file_within_the_flush_interval_without_close(tmp_path: Path) -> None:
    """A crash after the interval keeps what came before: the file is complete without close()."""
    rec = Recorder(tmp_path, max_file_bytes=10_000_000, max_total_bytes=20_000_000, flush_interval_s=0.2)
    rec.open()
    try:
        for k, p in enumerate(packets(100)):
            rec.write(T0 + 0.01 * k, p)
        time.sleep(0.5)
        assert rec.current_path is not None
        # read a copy, as another process would after the daemon was killed
        assert len(read_all(tmp_path)) == 100
    finally:
        rec.close()


def test_rotation_by_size_keeps_every_record_and_pruning_keeps_the_budget(tmp_path: Path) -> None:
    pk = packets(3000)  # 3000 x (8 + 25) bytes ~ 99 kB
    with Recorder(tmp_path, max_file_bytes=10_000, max_total_bytes=10**9, flush_interval_s=0.01) as rec:
        for k, p in enumerate(pk):
            rec.write(T0 + 0.01 * k, p)
            if k % 200 == 0:
                time.sleep(0.03)
    files = sorted(tmp_path.glob("*.tlog"))
    assert len(files) >= 5
    assert [ts1 for _, ts1 in read_all(tmp_path)] == list(range(1, 3001))

    budget = 30_000
    with Recorder(tmp_path, max_file_bytes=10_000, max_total_bytes=budget, flush_interval_s=0.01) as rec:
        for k, p in enumerate(pk[:400]):
            rec.write(T0 + 100 + 0.01 * k, p)
            if k % 100 == 0:
                time.sleep(0.03)
    assert rec.stats.pruned > 0
    sizes = [f.stat().st_size for f in tmp_path.glob("*.tlog")]
    assert sum(sizes) <= budget + 10_000 + 1000  # the budget plus at most one file's overshoot of a flush
    newest = read_all(tmp_path)[-1]
    assert newest[1] == 400  # the newest data are never pruned


def test_clock_stepping_back_is_recorded_monotonically(tmp_path: Path) -> None:
    pk = packets(3)
    with Recorder(tmp_path, max_file_bytes=10_000, max_total_bytes=10_000) as rec:
        rec.write(T0 + 10.0, pk[0])
        rec.write(T0 + 5.0, pk[1])  # NTP stepped the clock back
        rec.write(T0 + 10.5, pk[2])
    times = [t for t, _ in read_all(tmp_path)]
    assert times == sorted(times) and len(times) == 3
    assert rec.stats.clock_steps == 1


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes anywhere")
def test_unwritable_directory_is_a_clear_error(tmp_path: Path) -> None:
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    with pytest.raises(InputError, match="cannot write recordings"):
        Recorder(locked / "rec", max_file_bytes=10, max_total_bytes=10).open()


def test_a_vanished_directory_is_counted_and_writing_resumes(tmp_path: Path) -> None:
    d = tmp_path / "rec"
    rec = Recorder(d, max_file_bytes=10_000_000, max_total_bytes=20_000_000, flush_interval_s=0.05)
    rec.open()
    try:
        pk = packets(20)
        rec.write(T0, pk[0])
        time.sleep(0.15)
        for f in d.glob("*.tlog"):
            f.unlink()
        d.rmdir()
        rec.write(T0 + 1, pk[1])
        time.sleep(0.15)  # the file handle still works on Linux even with the path gone: no error yet
        d.mkdir()
        for k in range(2, 20):
            rec.write(T0 + k, pk[k])
        time.sleep(0.15)
    finally:
        rec.close()
    assert rec.stats.records + rec.stats.dropped == 20
