"""``quadlocd doctor``: connect, observe, check, report, and with ``--fix`` set the wrong parameters.

Exit codes (cli.py): 0 nothing failed (warnings allowed; with ``--fix``: every failure fixed), 1 a check
failed, 2 a bad config or no flight controller on the link.
"""

from __future__ import annotations

import json
import sys

from quadlocd.config import Config
from quadlocd.core.errors import DeviceGoneError
from quadlocd.daemon import load_signing_key, requested_rates
from quadlocd.doctor.checks import all_checks
from quadlocd.doctor.report import json_report, text_report
from quadlocd.doctor.session import DoctorSession

EXIT_OK, EXIT_PROBLEM, EXIT_NO_LINK = 0, 1, 2


async def run_doctor(cfg: Config, duration_s: float, fc_serial: int | None, fix: bool, as_json: bool) -> int:
    """One doctor run on ``cfg``'s link; prints the report on stdout and returns the exit code."""
    requested = requested_rates(cfg)
    key = load_signing_key(cfg.mavlink.signing_key_file)
    link: dict[str, object] = {"url": cfg.mavlink.url, "fc_serial": fc_serial, "duration_s": duration_s}
    try:
        async with DoctorSession(cfg, requested, key, fc_serial) as session:
            obs = await session.observe(duration_s)
            results = all_checks(obs, cfg, requested)
            outcomes = await session.fix(results) if fix else []
    except DeviceGoneError as exc:
        if as_json:
            print(json.dumps({"link": link, "error": str(exc), "exit_code": EXIT_NO_LINK}))
        print(f"quadlocd doctor: {exc}", file=sys.stderr)
        return EXIT_NO_LINK
    fixed = {o.name for o in outcomes if o.confirmed}
    failed = [r for r in results if r.status == "FAIL" and (r.set_param is None or r.set_param[0] not in fixed)]
    code = EXIT_PROBLEM if failed else EXIT_OK
    link["observed_s"] = round(obs.window_s, 3)
    if as_json:
        print(json_report(results, outcomes, link, code))
    else:
        serial = f"SERIAL{fc_serial}" if fc_serial is not None else "SERIALn unknown"
        print(text_report(results, outcomes, f"quadlocd doctor: {cfg.mavlink.url} ({serial}), streams observed "
                                             f"{obs.window_s:.1f} s"))
    return code
