"""The doctor's checks as pure functions over an Observation: failing and passing cases, with their fixes."""

from __future__ import annotations

from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from quadlocd.config import Config, config_from_dict
from quadlocd.core.timebase import ClockQuality
from quadlocd.daemon import requested_rates
from quadlocd.doctor import checks, rules
from quadlocd.doctor.observation import Observation, StreamStats
from quadlocd.doctor.param_client import Param
from quadlocd.doctor.results import needs_reboot
from quadlocd.sim.fake_params import EXTERNALNAV_PARM, FakeParameters, parse_parm

PARM = Path(__file__).resolve().parents[3] / "configs" / "ardupilot-externalnav.parm"
CFG = Config()
REQUESTED = requested_rates(CFG)


def _obs(firmware="4.6", **changes) -> Observation:
    """An observation of a fake FC with the shipped .parm loaded, ``changes`` applied."""
    fake = FakeParameters(firmware, [PARM.read_text()])
    for name, value in changes.items():
        fake.store(name, value)
    return Observation(params={n: Param(v, fake.types[n]) for n, v in fake.values.items()}, fc_serial=2)


def _by_check(results):
    return {r.check: r for r in results}


def test_the_shipped_parm_passes_every_parameter_check_and_the_fixes_are_its_values():
    results = rules.parameter_checks(_obs(), REQUESTED, CFG.mavlink.baud)
    assert [r for r in results if r.status not in ("ok", "n/a")] == []
    parm = parse_parm(PARM.read_text())
    for rule in rules.RULES:
        if rule.names[0] in parm and rule.good is None:
            assert rule.want == parm[rule.names[0]], rule.names
    assert parm["ARMING_CHECK"] == rules.PARM_ARMING_CHECK


def test_each_misconfiguration_is_flagged_with_the_value_to_set():
    bad = _obs(VISO_TYPE=0, EK3_SRC1_POSXY=3, GPS1_TYPE=1, VISO_QUAL_MIN=1, COMPASS_ENABLE=0, COMPASS_USE=1,
               FS_EKF_ACTION=0, ARMING_CHECK=1, VISO_POS_M_NSE=0.2, SERIAL2_PROTOCOL=1)
    got = _by_check(rules.parameter_checks(bad, REQUESTED, CFG.mavlink.baud))
    expect = {"param VISO_TYPE": ("FAIL", 1), "param EK3_SRC1_POSXY": ("FAIL", 6), "param GPS1_TYPE": ("FAIL", 0),
              "param VISO_QUAL_MIN": ("FAIL", 0), "param COMPASS_ENABLE": ("FAIL", 1),
              "param COMPASS_USE": ("warn", 0), "param FS_EKF_ACTION": ("FAIL", 1),
              "param ARMING_CHECK": ("FAIL", 1043958), "param VISO_POS_M_NSE": ("warn", 0.05),
              "param SERIAL2_PROTOCOL": ("warn", 2)}
    for check, (status, value) in expect.items():
        assert got[check].status == status, check
        assert got[check].set_param == (check.removeprefix("param "), value)
        assert f"= {rules.shown(value)}" in got[check].fix
    assert "every estimate is ignored" in got["param VISO_TYPE"].found
    assert "then reboot" in got["param VISO_TYPE"].fix and "reboot" not in got["param VISO_POS_M_NSE"].fix


def test_older_and_newer_firmware_names_are_checked_where_present_and_absent_ones_are_na():
    old = _by_check(rules.parameter_checks(_obs("4.5", GPS_TYPE=1), REQUESTED, CFG.mavlink.baud))
    assert old["param GPS_TYPE"].status == "FAIL" and old["param GPS_TYPE"].set_param == ("GPS_TYPE", 0)
    new = _by_check(rules.parameter_checks(_obs("4.7"), REQUESTED, CFG.mavlink.baud))
    assert new["param ARMING_SKIPCHK"].status == "FAIL"  # 4.7 default 0: GPS checks run
    assert new["param ARMING_SKIPCHK"].set_param == ("ARMING_SKIPCHK", 4104)
    fixed = _by_check(rules.parameter_checks(_obs("4.7", ARMING_SKIPCHK=4104), REQUESTED, CFG.mavlink.baud))
    assert fixed["param ARMING_SKIPCHK"].status == "ok"
    skip_visodom = _by_check(rules.parameter_checks(_obs("4.7", ARMING_SKIPCHK=4104 | rules.ARMING_VISODOM),
                                                    REQUESTED, CFG.mavlink.baud))
    assert skip_visodom["param ARMING_SKIPCHK"].status == "warn"
    obs = _obs()
    obs.params["EK2_ENABLE"] = None
    assert _by_check(rules.parameter_checks(obs, REQUESTED, 921600))["param EK2_ENABLE"].found == \
        "absent on this firmware"


def test_serial_checks_need_the_port_and_a_serial_link_must_match_the_config_baud():
    obs = _obs()
    obs.fc_serial = None
    (unknown,) = rules.serial_port(obs, REQUESTED, 921600)
    assert unknown.status == "n/a" and "--fc-serial" in unknown.fix
    slow = _obs(SERIAL2_BAUD=57)
    slow.serial_link = True
    (_, baud) = rules.serial_port(slow, REQUESTED, 921600)
    assert baud.status == "FAIL" and baud.set_param == ("SERIAL2_BAUD", 921)
    budget = _obs(SERIAL2_BAUD=57)  # a network link: only the stream budget counts
    (_, baud) = rules.serial_port(budget, REQUESTED, 57600)
    # 12 B of MAVLink 2 framing + the whole payload, extensions included: RAW_IMU 29 B at 100 Hz, SCALED_PRESSURE
    # 16 B at 50 Hz, ATTITUDE 28 B at 10 Hz, SYSTEM_TIME 12 B at 1 Hz, EXTENDED_SYS_STATE 2 B at 2 Hz
    need = 41 * 100 + 28 * 50 + 40 * 10 + 24 * 1 + 14 * 2
    assert need == 5952
    assert baud.status == "FAIL" and f"5760 B/s, the requested streams need {need} B/s" in baud.found


def test_viso_delay_is_judged_against_the_measured_round_trip():
    obs = _obs(VISO_DELAY_MS=100)
    obs.clock = ClockQuality("timesync", 0.004, 0.0005, 10, 0.001)
    result = rules.viso_delay(obs)
    assert result.status == "warn" and result.set_param == ("VISO_DELAY_MS", 10)
    assert "TIMESYNC round trip" in result.expected
    assert rules.viso_delay(_obs()).status == "n/a"  # no round trip measured


def _streams(obs, achieved_hz, result=mavlink2.MAV_RESULT_ACCEPTED, window=10.0):
    n = round(achieved_hz * window)
    obs.window_s = window
    obs.streams = [StreamStats("SCALED_PRESSURE", mavlink2.MAVLINK_MSG_ID_SCALED_PRESSURE, 50.0, n, 0.0,
                               (n - 1) / achieved_hz if n else None, result)]
    return checks.stream_checks(obs, REQUESTED)[0]


def test_stream_shortfalls_are_explained_by_the_budget_an_override_or_the_scheduler():
    ok = _streams(_obs(), 50.0)
    assert ok.status == "ok"
    slow_link = _streams(_obs(SERIAL2_BAUD=38), 30.0)
    assert slow_link.status == "warn" and "baud budget" in slow_link.fix and "SERIAL2_BAUD 921" in slow_link.fix
    override = _streams(_obs(SR2_RAW_SENS=10), 10.0)
    assert override.status == "FAIL" and override.fix.startswith("SR2_RAW_SENS = 10 Hz")
    newer = _streams(_obs("4.7", MAV3_RAW_SENS=10), 10.0)
    assert newer.fix.startswith("MAV3_RAW_SENS = 10 Hz")
    denied = _streams(_obs(), 0.0, mavlink2.MAV_RESULT_DENIED)
    assert denied.status == "FAIL" and "DENIED" in denied.fix
    scheduler = _streams(_obs(), 30.0)
    assert "scheduler" in scheduler.fix and "4x slower" in scheduler.fix


def test_mavlink_channel_counts_the_lower_mavlink_serial_ports():
    assert checks.mavlink_channel(_obs()) == 2
    assert checks.mavlink_channel(_obs(SERIAL1_PROTOCOL=5)) == 1


def test_origin_ours_none_or_another():
    obs = Observation()
    assert checks.origin_check(obs, CFG).status == "ok"
    obs.origin = (510795000, -1141337000, 1100000)
    assert checks.origin_check(obs, CFG).status == "ok"
    obs.origin = (510795000, -1141337000, 1200000)
    other = checks.origin_check(obs, CFG)
    assert other.status == "FAIL" and "reboot the flight controller" in other.fix


def test_time_needs_timesync_answers():
    assert checks.time_check(Observation()).status == "FAIL"
    good = Observation(clock=ClockQuality("timesync", 0.0004, 0.0001, 40, 0.0001))
    assert checks.time_check(good).status == "ok"
    slow = Observation(clock=ClockQuality("timesync", 0.045, 0.0001, 40, 0.0001))
    assert checks.time_check(slow).status == "warn"


def test_extnav_is_na_without_estimates_and_fails_when_they_are_ignored():
    using = mavlink2.EKF_POS_HORIZ_ABS | mavlink2.EKF_ATTITUDE
    assert checks.extnav_check(Observation()).status == "n/a"
    assert checks.extnav_check(Observation(ekf_flags=mavlink2.EKF_CONST_POS_MODE)).status == "n/a"
    ignored = checks.extnav_check(Observation(ekf_flags=mavlink2.EKF_CONST_POS_MODE, vision_received=30))
    assert ignored.status == "FAIL" and "VISO_TYPE" in ignored.fix
    apart = Observation(ekf_flags=using, vision_received=30, vision_position=(1.0, 2.0, -1.0),
                        local_position=(3.0, 2.0, -1.0))
    assert checks.extnav_check(apart).status == "FAIL"
    agree = Observation(ekf_flags=using, vision_received=30, vision_position=(1.0, 2.0, -1.0),
                        local_position=(1.02, 2.0, -1.0))
    assert checks.extnav_check(agree).status == "ok"


def test_reboot_list():
    for name in ("VISO_TYPE", "GPS1_TYPE", "GPS_TYPE", "EK3_SRC1_POSXY", "AHRS_EKF_TYPE", "EK3_ENABLE",
                 "SERIAL2_PROTOCOL", "SERIAL2_BAUD"):
        assert needs_reboot(name), name
    for name in ("VISO_POS_M_NSE", "VISO_DELAY_MS", "ARMING_CHECK", "FS_EKF_THRESH"):
        assert not needs_reboot(name), name


def test_checks_run_on_a_config_from_a_dict():
    cfg = config_from_dict({"origin": {"lat_deg": 1.0, "lon_deg": 2.0, "alt_m": 3.0}})
    names = [r.check for r in checks.all_checks(_obs(), cfg, requested_rates(cfg))]
    assert names[0] == "param SERIAL2_PROTOCOL" and names[-3:] == ["origin", "time", "extnav"]


def test_the_simulated_vehicle_is_set_up_with_the_shipped_parm() -> None:
    """The harness's fake FC loads EXTERNALNAV_PARM (an installed package has no configs/): the same values."""
    assert parse_parm(EXTERNALNAV_PARM) == parse_parm(PARM.read_text())
