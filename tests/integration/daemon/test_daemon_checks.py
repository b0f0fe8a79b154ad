"""GIVEN the daemon on the simulated vehicle whose flight controller is set up wrong (VISO_TYPE 0 and
EK3_SRC1_POSXY 3 saved in its EEPROM, SCALED_PRESSURE capped at 10 Hz of the 50 asked for) and reboots once,
WHEN it flies, THEN the daemon runs the doctor's checks itself: each misconfigured parameter is logged once with its
fix and sent once as STATUSTEXT per FC boot, the short stream and the ignored estimates are said once each, nothing
is said twice while it lasts, and no parameter is ever set."""

from __future__ import annotations

import dataclasses
from typing import Any

import pytest
import structlog

from quadlocd.daemon import Daemon
from quadlocd.sim.fake_params import EXTERNALNAV_PARM, FakeParameters
from quadlocd.sim.harness import Harness
from quadlocd.sim.scenario import Faults, Reboot, Scenario
from quadlocd.sim.simulate import Flight

from .conftest import run_with_daemon

REBOOT = Reboot(at_s=24.0, gap_s=2.0)
DURATION_S = 40.0  # 10 s of wall time at 4x: both boots' parameter checks, one stream verdict


@pytest.fixture(scope="module")
def checked(
    tmp_path_factory: pytest.TempPathFactory, demo_scenario: Scenario, demo_flight: Flight
) -> tuple[Harness, Daemon, list[dict[str, Any]]]:
    scenario = demo_scenario.model_copy(update={"faults": Faults(fc_reboots=[REBOOT])})
    flight = dataclasses.replace(demo_flight, scenario=scenario)
    params = FakeParameters(parm_texts=[EXTERNALNAV_PARM])
    params.store("VISO_TYPE", 0)  # set from a ground station earlier: in the EEPROM, kept over the reboot
    params.store("EK3_SRC1_POSXY", 3)
    params.reboot()
    h = Harness(
        scenario,
        2,
        tmp_path_factory.mktemp("checks"),
        speedup=4.0,
        duration_s=DURATION_S,
        flight=flight,
        flow=False,
        fc_params=params,
        fc_stream_caps_hz={"SCALED_PRESSURE": 10.0},
    )
    with structlog.testing.capture_logs() as logs:
        daemon, _ = run_with_daemon(h)
    return h, daemon, logs


def _split_at_reboot(logs: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    k = next(i for i, e in enumerate(logs) if e["event"] == "flight controller reboot")
    return logs[:k], logs[k:]


def _texts(h: Harness, start: str) -> list[float]:
    """Flight times (s) the FC received STATUSTEXTs starting with ``start``."""
    return [r.t - h.start_unix_s for r in h.fc_log.statustext if r.msg.text.startswith(start)]


def test_each_misconfigured_parameter_is_logged_once_with_its_fix_and_sent_once_per_boot(checked) -> None:
    h, daemon, logs = checked
    assert h.fc_log.reboots == 1
    before, after = _split_at_reboot(logs)
    for name, want in (("VISO_TYPE", 1), ("EK3_SRC1_POSXY", 6)):
        for part in (before, after):
            said = [
                e for e in part if e["event"] == "flight controller misconfigured" and e["check"] == f"param {name}"
            ]
            assert len(said) == 1, (name, said)
            assert (
                said[0]["fix"] == f"set {name} = {want} (quadlocd doctor --fix does), then reboot the flight controller"
            )
            assert said[0]["log_level"] == "warning" and said[0]["status"] == "FAIL"
        times = _texts(h, f"QL: {name} ")
        assert len(times) == 2 and times[0] < REBOOT.at_s < REBOOT.at_s + REBOOT.gap_s < times[1], times
    text = next(r.msg.text for r in h.fc_log.statustext if r.msg.text.startswith("QL: VISO_TYPE"))
    assert text == "QL: VISO_TYPE 0, set 1 +reboot"
    # the rest of the table is right, and was checked: nothing else about parameters was said
    said = {e["check"] for e in logs if e["event"] == "flight controller misconfigured"}
    # (VISO_DELAY_MS is judged on measured round trips: a host loaded by more than this test makes them long)
    assert said - {"param VISO_DELAY_MS"} == {"param VISO_TYPE", "param EK3_SRC1_POSXY"}
    assert daemon.checks.values["VISO_QUAL_MIN"] is not None and daemon.checks.values["ARMING_SKIPCHK"] is None
    # the daemon reads and never writes
    assert h.fc is not None and h.fc.params.sets == 0 and h.fc.params.values["VISO_TYPE"] == 0


def test_after_the_fc_reboot_the_parameters_and_the_origin_are_checked_again(checked) -> None:
    _, daemon, logs = checked
    before, after = _split_at_reboot(logs)
    for part in (before, after):
        assert sum(e["event"] == "flight controller parameters checked" for e in part) == 1
        assert sum(e["event"] == "flight controller origin set" for e in part) == 1
    assert daemon.checks.parameter_checks == 2
    assert daemon.stats.origin_confirmed == 2


def test_an_under_delivered_stream_is_said_once_with_the_doctors_explanation(checked) -> None:
    h, daemon, logs = checked
    said = [e for e in logs if e["event"] == "flight controller stream short"]
    assert [e["check"] for e in said] == ["stream SCALED_PRESSURE"]  # the others are delivered in full
    assert said[0]["found"].startswith(("9.", "10.0 Hz")) and "requested 50 Hz" in said[0]["expected"]
    assert "ArduPilot's scheduler" in said[0]["fix"]
    (text,) = [r.msg.text for r in h.fc_log.statustext if r.msg.text.startswith("QL: SCALED_PRESSURE")]
    assert text.endswith("/50Hz, FC busy (scheduler)") and len(text) <= 50
    assert daemon.checks.streams.latest["RAW_IMU"].status == "ok"


def test_estimates_the_fc_ignores_are_said_once_per_boot_while_sending(checked) -> None:
    h, _, logs = checked
    before, after = _split_at_reboot(logs)
    said = [e for e in before if e["event"] == "flight controller ignores our estimate"]
    assert len(said) == 1 and "not used" in said[0]["found"] and "VISO_TYPE" in said[0]["fix"]
    assert sum(e["event"] == "flight controller ignores our estimate" for e in after) <= 1
    times = _texts(h, "QL: EKF ignores our estimate")
    sending = _texts(h, "QL: sending ext nav")[0]
    assert times and times[0] >= sending + 5.0  # judged once the daemon has been sending for a while
    assert len([t for t in times if t < REBOOT.at_s]) == 1
