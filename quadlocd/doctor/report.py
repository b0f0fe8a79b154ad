"""The doctor's output: one line per check (text), or one JSON object."""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Mapping, Sequence

from quadlocd.doctor.results import Result, Status, shown
from quadlocd.doctor.session import FixOutcome

STATUSES: tuple[Status, ...] = ("ok", "warn", "FAIL", "n/a")


def check_line(result: Result) -> str:
    """``STATUS  CHECK  found ...; expected ...; fix: ...``."""
    line = f"{result.status:<4}  {result.check:<24} found {result.found}; expected {result.expected}"
    return line + (f"; fix: {result.fix}" if result.fix and result.status != "ok" else "")


def fix_line(outcome: FixOutcome) -> str:
    """What one PARAM_SET of ``--fix`` did."""
    if outcome.confirmed:
        reboot = "; takes effect after a reboot" if outcome.reboot_required else ""
        return f"fixed {outcome.name}: {shown(outcome.old)} -> {shown(outcome.new)} (confirmed by PARAM_VALUE){reboot}"
    echoed = "no echo" if outcome.echoed is None else f"the FC kept {shown(outcome.echoed)}"
    return f"NOT fixed {outcome.name}: asked {shown(outcome.new)}, {echoed}"


def reboot_names(outcomes: Sequence[FixOutcome]) -> list[str]:
    """The parameters changed by ``--fix`` that need a reboot."""
    return [o.name for o in outcomes if o.confirmed and o.reboot_required]


def summary(results: Sequence[Result]) -> dict[str, int]:
    """Results counted by status."""
    counts = Counter(r.status for r in results)
    return {status: counts[status] for status in STATUSES}


def text_report(results: Sequence[Result], outcomes: Sequence[FixOutcome], header: str) -> str:
    """The text form: a header, a line per check, the fixes, the summary."""
    lines = [header, *(check_line(r) for r in results)]
    lines += [fix_line(o) for o in outcomes]
    reboot = reboot_names(outcomes)
    if reboot:
        lines.append(f"reboot the flight controller for: {', '.join(reboot)}; then run quadlocd doctor again")
    counts = summary(results)
    lines.append("summary: " + ", ".join(f"{n} {status}" for status, n in counts.items()))
    return "\n".join(lines)


def json_report(results: Sequence[Result], outcomes: Sequence[FixOutcome], link: Mapping[str, object],
                exit_code: int) -> str:
    """The JSON form: ``link``, ``summary``, ``checks``, ``fixes``, ``reboot_required``, ``exit_code``."""
    return json.dumps({
        "link": link,
        "summary": summary(results),
        "checks": [r.as_dict() for r in results],
        "fixes": [{"name": o.name, "old": o.old, "new": o.new, "echoed": o.echoed, "confirmed": o.confirmed,
                   "reboot_required": o.reboot_required} for o in outcomes],
        "reboot_required": reboot_names(outcomes),
        "exit_code": exit_code,
    }, indent=2)
