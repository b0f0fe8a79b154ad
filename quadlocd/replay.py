"""``quadlocd replay``: a recording through the daemon's pipeline, as fast as it goes.

recording (tlog) -> :class:`~quadlocd.pipeline.decode.RecordingDecoder` (the real codecs,
the FC clock mapping) -> :class:`~quadlocd.pipeline.merge.ReorderBuffer` (the fusion horizon)
-> optional outage injection -> :class:`~quadlocd.estimation.filter.Estimator` -> the estimate
CSV and a summary. The same pieces serve the live daemon.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from typing import TextIO

from quadlocd.app import pipeline
from quadlocd.config import Config, load_config
from quadlocd.core.errors import InputError
from quadlocd.evaluation.outages import OutageSchedule
from quadlocd.pipeline.decode import PACKET_IDS
from quadlocd.pipeline.run import Pipeline
from quadlocd.pipeline.sinks import EstimateCsvWriter
from quadlocd.protocols.tlog import TlogReader


@dataclass
class ReplaySummary:
    """What a replay did (interfaces.md section 4, plus quadlocd's extra keys)."""

    flight_s: float = 0.0
    wall_s: float = 0.0
    events: dict[str, int] = field(default_factory=dict)
    fused: dict[str, int] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)
    decode_errors: dict[str, int] = field(default_factory=dict)
    rows: int = 0
    withheld: int = 0
    late: int = 0
    fc_reboots: int = 0
    resets: dict[str, int] = field(default_factory=dict)
    tlog: dict[str, int] = field(default_factory=dict)

    def to_json(self) -> str:
        return json.dumps(self.__dict__, sort_keys=False)


class ReplayRun(Pipeline):
    """One replay: the shared pipeline writing every solution to the estimate CSV ``out``."""

    def __init__(self, cfg: Config, out: TextIO, strategy: str | None = None,
                 outages: OutageSchedule | None = None) -> None:
        self.writer = EstimateCsvWriter(out, cfg.estimator.output_hz)
        parts = pipeline(cfg, strategy, outages)
        super().__init__(parts.decoder, parts.buffer, parts.estimator, outages, on_solution=self.writer.write)


def run_replay(recording: str, config: str, out: str, strategy: str | None = None,
               outages: OutageSchedule | None = None, progress: bool | None = None) -> ReplaySummary:
    """Replay ``recording`` with ``config`` into the estimate CSV ``out``; return the summary."""
    cfg = load_config(config)
    if not os.path.isfile(recording):
        raise InputError(f"{recording}: no such recording")
    show = sys.stderr.isatty() if progress is None else progress
    started = time.perf_counter()
    reader = TlogReader(recording, raw_ids=PACKET_IDS)
    first_t = last_t = None
    next_report = 0.0
    try:
        stream = open(out, "w", encoding="utf-8", newline="")  # noqa: SIM115 (closed below)
    except OSError as exc:
        raise InputError(f"{out}: cannot write the estimate: {exc.strerror}") from exc
    with stream:
        run = ReplayRun(cfg, stream, strategy, outages)
        feed, feed_packet = run.feed, run.feed_packet
        for t_usec, msg, packet in reader:
            t = t_usec * 1e-6
            if msg is not None:
                feed(t, msg)
            elif not feed_packet(t, packet):
                continue
            if first_t is None:
                first_t = t
            last_t = t
            if show and t >= next_report:
                next_report = t + 10.0
                print(f"\rreplay: {t - first_t:7.1f} s of flight", end="", file=sys.stderr, flush=True)
        run.finish()
    if show:
        print(file=sys.stderr)
    est = run.estimator
    return ReplaySummary(
        flight_s=(last_t - first_t) if first_t is not None and last_t is not None else 0.0,
        wall_s=time.perf_counter() - started,
        events={str(k): v for k, v in run.decoder.counters.events.items()},
        fused={str(k): v for k, v in est.counters.fused.items()},
        rejected={str(k): v for k, v in est.counters.rejected.items()},
        decode_errors=run.decoder.decode_errors(),
        rows=run.writer.rows,
        withheld=run.withheld,
        late=run.buffer.stats.late,
        fc_reboots=run.decoder.session.counters["fc_reboots"],
        resets={str(k): v for k, v in est.counters.resets.items()},
        tlog={k: getattr(reader.stats, k) for k in ("records", "bad_crc", "skipped_bytes", "truncated", "unknown_ids")},
    )


def outage_schedule(length: float | None, period: float | None, start: float | None) -> OutageSchedule | None:
    """The ``--outage-*`` options as a schedule (None without ``--outage-length``)."""
    if length is None:
        if period is not None or start is not None:
            raise InputError("--outage-period and --outage-start need --outage-length")
        return None
    try:
        return OutageSchedule(length, period, 60.0 if start is None else start)
    except ValueError as exc:
        raise InputError(str(exc)) from exc


def print_summary(summary: ReplaySummary, as_json: bool) -> None:
    """The summary on stdout: JSON, or a few readable lines."""
    if as_json:
        print(summary.to_json())
        return
    rate = summary.flight_s / summary.wall_s if summary.wall_s > 0 else math.inf
    print(f"replayed {summary.flight_s:.1f} s of flight in {summary.wall_s:.1f} s ({rate:.0f}x real time), "
          f"{summary.rows} estimate rows")
    for name in sorted(set(summary.events) | set(summary.fused)):
        print(f"  {name:10s} events {summary.events.get(name, 0):7d}  fused {summary.fused.get(name, 0):7d}  "
              f"rejected {summary.rejected.get(name, 0):6d}  decode errors {summary.decode_errors.get(name, 0)}")
