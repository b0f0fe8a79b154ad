"""``quadlocd doctor`` end to end: the real CLI over real UDP on 127.0.0.1 against the bench fake ArduPilot
(quadlocd/sim/bench_fc.py: real MAVLink 2 bytes, the parameter protocol, requested streams)."""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import socket
import threading
import time
from pathlib import Path

import pytest

from quadlocd import cli
from quadlocd.doctor import param_client, session
from quadlocd.protocols import mavlink
from quadlocd.sim.bench_fc import BenchFlightController
from quadlocd.sim.fake_params import FakeParameters
from quadlocd.sim.harness import free_udp_port

ROOT = Path(__file__).resolve().parents[3]
PARM = (ROOT / "configs" / "ardupilot-externalnav.parm").read_text()
SITL_PARM = (ROOT / "sitl" / "sitl.parm").read_text()
DURATION = "2"
PARAM_TIMEOUT_S = 0.2
"""The doctor's wait for each PARAM_VALUE here (``param_client.TIMEOUT_S``, 0.5 s, is for radios and busy FCs).
A parameter this firmware lacks is never answered, so each doctor run waits ATTEMPTS x this for the absent
ones (4.6 has no ARMING_SKIPCHK, 4.7 no ARMING_CHECK, no firmware both SRn_* and MAVn_*): 2 x 1.5 s a run with
the default. The bench FC answers on 127.0.0.1 within milliseconds, and an answer that comes late still resolves
the next attempt's wait, so a parameter it has gets ATTEMPTS x 0.2 s."""


@pytest.fixture(autouse=True)
def _quick_parameter_timeout(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(param_client, "TIMEOUT_S", PARAM_TIMEOUT_S)


class RunningFc:
    """A bench FC on its own event loop thread."""

    def __init__(self, fc: BenchFlightController) -> None:
        self.fc = fc
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        with contextlib.suppress(asyncio.CancelledError):
            self.loop.run_until_complete(self.task)
        self.loop.close()

    def __enter__(self) -> BenchFlightController:
        self.task = self.loop.create_task(self.fc.run())
        self.thread.start()
        while self.fc.address is None:
            time.sleep(0.01)
        return self.fc

    def __exit__(self, *exc) -> None:
        self.loop.call_soon_threadsafe(self.task.cancel)
        self.thread.join(5.0)


def _fc(port: int, firmware: str = "4.6", *parm: str, **kw) -> BenchFlightController:
    return BenchFlightController(port, FakeParameters(firmware, [PARM, *parm]), **kw)


def _config(tmp_path: Path, port: int) -> Path:
    path = tmp_path / "quadlocd.toml"
    path.write_text(f'[mavlink]\nurl = "udpin:127.0.0.1:{port}"\n', encoding="utf-8")
    return path


def _doctor(config: Path, *extra: str) -> tuple[int, dict]:
    """Run the CLI with --json; the exit code and the report."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = cli.main(["doctor", "--config", str(config), "--duration", DURATION, "--fc-serial", "2", "--json",
                         *extra])
    report = json.loads(out.getvalue())
    assert report["exit_code"] == code
    return code, report


def _checks(report: dict) -> dict[str, dict]:
    return {c["check"]: c for c in report["checks"]}


def test_a_flight_controller_set_up_with_the_shipped_parm_passes(tmp_path, capsys):
    port = free_udp_port()
    with RunningFc(_fc(port)):
        code = cli.main(["doctor", "--config", str(_config(tmp_path, port)), "--duration", DURATION,
                         "--fc-serial", "2"])
    lines = capsys.readouterr().out.splitlines()
    assert code == 0
    assert lines[0].startswith("quadlocd doctor: udpin:127.0.0.1:")
    assert any(line.startswith("ok    param VISO_TYPE ") for line in lines)
    assert any(line.startswith("ok    stream SCALED_PRESSURE") and "requested 50 Hz" in line for line in lines)
    assert any(line.startswith("n/a   extnav") and "cannot be judged yet" in line for line in lines)
    assert lines[-1].endswith("0 FAIL, 1 n/a")


def test_misconfiguration_is_flagged_fixed_and_the_fix_survives_a_reboot(tmp_path):
    port = free_udp_port()
    fc = _fc(port, stream_caps_hz={"SCALED_PRESSURE": 10.0})
    for name, value in (("VISO_TYPE", 0), ("EK3_SRC1_POSXY", 3), ("GPS1_TYPE", 1), ("VISO_DELAY_MS", 120)):
        fc.params.store(name, value)
    fc.params.reboot()
    config = _config(tmp_path, port)
    with RunningFc(fc):
        code, report = _doctor(config)
        assert code == 1
        got = _checks(report)
        assert got["param VISO_TYPE"]["status"] == "FAIL"
        assert got["param VISO_TYPE"]["fix"].startswith("set VISO_TYPE = 1")
        assert got["param EK3_SRC1_POSXY"]["set_param"] == {"name": "EK3_SRC1_POSXY", "value": 6,
                                                              "reboot_required": True}
        assert got["param GPS1_TYPE"]["status"] == "FAIL"
        assert got["param VISO_DELAY_MS"]["status"] == "warn"
        pressure = got["stream SCALED_PRESSURE"]
        assert pressure["status"] == "FAIL" and pressure["found"].startswith("10.0 Hz")
        assert "scheduler" in pressure["fix"]
        assert fc.params.sets == 0  # nothing changed without --fix

        code, report = _doctor(config, "--fix")
        assert code == 1  # every parameter fixed and confirmed; the capped stream is no parameter
        assert {f["name"] for f in report["fixes"] if f["confirmed"]} == \
            {"VISO_TYPE", "EK3_SRC1_POSXY", "GPS1_TYPE", "VISO_DELAY_MS"}
        assert set(report["reboot_required"]) == {"VISO_TYPE", "EK3_SRC1_POSXY", "GPS1_TYPE"}
        assert fc.params.values["VISO_TYPE"] == 1
        assert fc.params.boot["VISO_TYPE"] == 0  # acts on it after the reboot only

    fc.reboot()  # powered off and on: the EEPROM is kept
    with RunningFc(fc):
        code, report = _doctor(config)
    got = _checks(report)
    for name in ("VISO_TYPE", "EK3_SRC1_POSXY", "GPS1_TYPE", "VISO_DELAY_MS"):
        assert got[f"param {name}"]["status"] == "ok", name
    assert fc.params.boot["VISO_TYPE"] == 1
    assert got["stream SCALED_PRESSURE"]["status"] == "FAIL"  # the cap is the link's, not a parameter
    assert code == 1


def _send_estimates(fc_address, stop: threading.Event) -> None:
    """quadlocd's daemon on another link: VISION_POSITION_ESTIMATE at 30 Hz from component 197."""
    mav = mavlink.new_mav(1, 197)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        while not stop.is_set():
            msg = mavlink.build_vision_position_estimate(round(time.time() * 1e6), (1.0, 2.0, -0.5), 0.0, 0.0, 0.0,
                                                         None, 0)
            sock.sendto(msg.pack(mav), fc_address)
            stop.wait(1 / 30)


@pytest.mark.parametrize("viso_type", [1, 0])
def test_extnav_is_judged_when_the_daemon_sends(tmp_path, viso_type):
    port = free_udp_port()
    fc = _fc(port)
    fc.params.store("VISO_TYPE", viso_type)
    fc.params.reboot()
    with RunningFc(fc):
        fc.origin = (510795000, -1141337000, 1100000)  # taken from the daemon earlier this boot
        stop = threading.Event()
        sender = threading.Thread(target=_send_estimates, args=(fc.address, stop), daemon=True)
        sender.start()
        try:
            code, report = _doctor(_config(tmp_path, port))
        finally:
            stop.set()
            sender.join()
    extnav = _checks(report)["extnav"]
    origin = _checks(report)["origin"]
    assert origin["status"] == "ok" and origin["found"].startswith("51.0795000, -114.1337000")
    failed = {c["check"] for c in report["checks"] if c["status"] == "FAIL"}
    if viso_type:
        assert extnav["status"] == "ok", failed
        assert code == (1 if failed else 0)
        assert "LOCAL_POSITION_NED within 0.00 m" in extnav["found"]
    else:
        assert (code, extnav["status"]) == (1, "FAIL")
        assert "not used" in extnav["found"] and "VISO_TYPE" in extnav["fix"]


def test_firmware_4_7_names_and_another_origin_and_no_timesync(tmp_path):
    port = free_udp_port()
    fc = _fc(port, "4.7", SITL_PARM, answer_timesync=False)
    with RunningFc(fc):
        fc.origin = (1, 2, 3)
        code, report = _doctor(_config(tmp_path, port))
    got = _checks(report)
    assert code == 1
    assert got["param ARMING_SKIPCHK"]["status"] == "ok"  # sitl.parm's 4104
    assert "param ARMING_CHECK" not in got
    assert got["param GPS1_TYPE"]["status"] == "ok"
    assert got["origin"]["status"] == "FAIL" and "reboot the flight controller" in got["origin"]["fix"]
    assert got["time"]["status"] == "FAIL" and got["param VISO_DELAY_MS"]["status"] == "n/a"


def test_no_flight_controller_and_a_bad_config_exit_2(tmp_path, capsys, monkeypatch):
    # (the doctor gives up after CONNECT_TIMEOUT_S, 5 s, without a heartbeat; nothing answers here, so 1 s
    # shows the same: the FC's heartbeat comes at 1 Hz, the wait is for the first one)
    monkeypatch.setattr(session, "CONNECT_TIMEOUT_S", 1.0)
    code, report = _doctor(_config(tmp_path, free_udp_port()))
    assert code == 2 and "no heartbeat from the flight controller" in report["error"]
    bad = tmp_path / "bad.toml"
    bad.write_text("[mavlink]\nurl = 5\n", encoding="utf-8")
    assert cli.main(["doctor", "--config", str(bad)]) == 2
    assert "mavlink.url" in capsys.readouterr().err
