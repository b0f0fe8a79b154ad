"""The doctor's checks inside the daemon, on synthetic inputs: said once per episode, a shortfall only when it lasts
(not a gap in the link), recoveries with hysteresis, external navigation judged only while sending, STATUSTEXTs
within 50 characters, parameters read (never set) over a link, an absent one reported as absent."""

from __future__ import annotations

import asyncio
import contextlib

import structlog
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from quadlocd.config import Config
from quadlocd.core.timebase import ClockQuality
from quadlocd.daemon import requested_rates
from quadlocd.doctor import live, param_client, rules
from quadlocd.doctor.checks import stream_checks
from quadlocd.doctor.live import ExtnavWatch, FcChecks, ProblemLog, StreamWatch, statustext
from quadlocd.doctor.observation import Observation, StreamStats
from quadlocd.doctor.param_client import Param
from quadlocd.doctor.results import Result
from quadlocd.pipeline.health import Notice
from quadlocd.protocols import mavlink
from quadlocd.sim.fake_params import EXTERNALNAV_PARM, FakeParameters

RAW_IMU = mavlink2.MAVLINK_MSG_ID_RAW_IMU
SYSTEM_TIME = mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME
ABS = mavlink2.EKF_POS_HORIZ_ABS | mavlink2.EKF_ATTITUDE


def _fail(check: str = "param VISO_TYPE", status: str = "FAIL") -> Result:
    return Result(check, status, "0: off", "1", "set VISO_TYPE = 1", ("VISO_TYPE", 1), "VISO_TYPE 0, set 1 +reboot")


def test_a_problem_is_said_once_per_episode_and_its_clearing_only_logged() -> None:
    said: list[Notice] = []
    problems = ProblemLog(said.append)
    problems.judge(_fail())
    problems.judge(_fail())  # persists: not repeated
    assert [(n.event, n.text, n.fields["fix"], n.severity) for n in said] == [
        ("flight controller misconfigured", "QL: VISO_TYPE 0, set 1 +reboot", "set VISO_TYPE = 1", 3)
    ]
    problems.new_episode()
    problems.judge(_fail())  # found again after a reboot: a new episode
    problems.judge(_fail())
    assert len(said) == 2
    problems.judge(Result("param VISO_TYPE", "n/a", "absent on this firmware", "-"))
    with structlog.testing.capture_logs() as logs:
        problems.judge(Result("param VISO_TYPE", "ok", "1", "1"))
        problems.judge(Result("param VISO_TYPE", "ok", "1", "1"))
    assert [e["event"] for e in logs] == ["flight controller check cleared"] and len(said) == 2
    problems.judge(_fail("stream RAW_IMU", "warn"))
    assert said[-1].severity == 4 and said[-1].event == "flight controller stream short"
    assert problems.reported == {"param VISO_TYPE": 2, "stream RAW_IMU": 1}


def test_every_statustext_fits_in_one_message() -> None:
    fake = FakeParameters("4.6", [EXTERNALNAV_PARM])
    for name, value in {
        "VISO_TYPE": 0,
        "EK3_SRC1_POSXY": 3,
        "EK3_SRC1_VELXY": 3,
        "EK3_SRC1_POSZ": 2,
        "EK3_SRC1_VELZ": 3,
        "EK3_SRC1_YAW": 2,
        "GPS1_TYPE": 1,
        "VISO_QUAL_MIN": 50,
        "VISO_POS_M_NSE": 0.25,
        "VISO_YAW_M_NSE": 0.3,
        "VISO_SCALE": 1.5,
        "VISO_POS_X": 0.12,
        "COMPASS_ENABLE": 0,
        "COMPASS_USE": 1,
        "FS_EKF_ACTION": 0,
        "FS_EKF_THRESH": 2.5,
        "ARMING_CHECK": 1,
        "AHRS_EKF_TYPE": 2,
        "EK3_ENABLE": 0,
        "EK2_ENABLE": 1,
    }.items():
        fake.store(name, value)
    obs = Observation(params={n: Param(v, fake.types[n]) for n, v in fake.values.items()})
    bad = [r for r in rules.parameter_checks(obs, requested_rates(Config()), 921600) if r.status != "ok" and r.brief]
    assert len(bad) >= 18
    for result in bad:
        assert len(f"QL: {result.brief}") <= 50, result.brief
    streams = [
        StreamStats(mavlink2.mavlink_map[i].msgname, i, hz, 1, None, None, None)
        for i, hz in requested_rates(Config()).items()
    ]
    for result in stream_checks(Observation(streams=streams, window_s=10.0), requested_rates(Config())):
        assert result.status == "FAIL" and len(f"QL: {result.brief}") <= 50, result.brief
    assert len(statustext(Result("x", "FAIL", "", "", brief="y" * 80))) == 50


def _feed(watch: StreamWatch, t0: float, t1: float, hz: float, msg_id: int = RAW_IMU) -> None:
    n = round((t1 - t0) * hz)
    for k in range(n):
        watch.arrival(msg_id, t0 + k / hz)


def _run(watch: StreamWatch, t0: float, t1: float, rates: dict[int, float]) -> list[tuple[float, Result]]:
    """Feed ``rates`` (id -> Hz) second by second and evaluate after each; the verdicts passed on."""
    out = []
    t = t0
    while t < t1:
        for msg_id, hz in rates.items():
            _feed(watch, t, t + 1.0, hz, msg_id)
        t += 1.0
        out += [(t, r) for r in watch.evaluate(t, {RAW_IMU: 0, SYSTEM_TIME: 0}, {})]
    return out


def test_a_stream_shortfall_is_said_once_it_has_lasted_and_a_gap_in_the_link_is_none() -> None:
    watch = StreamWatch({RAW_IMU: 100.0, SYSTEM_TIME: 1.0})
    watch.start(0.0)
    full = _run(watch, 0.0, 30.0, {RAW_IMU: 100.0, SYSTEM_TIME: 1.0})
    assert full and all(r.status == "ok" for _, r in full)  # 1 Hz counted exactly over 8 s too
    # a 2.5 s gap in the whole link (shorter than the heartbeat timeout): every window over it falls short, for
    # less than the hold
    gap = _run(watch, 32.5, 60.0, {RAW_IMU: 100.0, SYSTEM_TIME: 1.0})
    assert all(r.status == "ok" for _, r in gap)
    assert watch.latest["RAW_IMU"].status == "ok"
    short = _run(watch, 60.0, 90.0, {RAW_IMU: 40.0, SYSTEM_TIME: 1.0})
    first = next(t for t, r in short if r.status != "ok")
    assert first >= 60.0 + live.STREAM_HOLD_S
    assert "40.0 Hz" in watch.latest["RAW_IMU"].found and watch.latest["RAW_IMU"].status == "FAIL"
    # back to 92 %: ok for the doctor, not recovered here (hysteresis); 98 %: recovered after STREAM_CLEAR_S
    almost = _run(watch, 90.0, 110.0, {RAW_IMU: 92.0, SYSTEM_TIME: 1.0})
    assert not [r for _, r in almost if r.check == "stream RAW_IMU" and r.status == "ok"]
    assert watch.latest["RAW_IMU"].status == "ok"
    back = _run(watch, 110.0, 130.0, {RAW_IMU: 98.0, SYSTEM_TIME: 1.0})
    assert next(r.status for _, r in back if r.check == "stream RAW_IMU") == "ok"
    watch.stop()
    assert watch.evaluate(131.0, {}, {}) == [] and not watch.counting


def test_extnav_is_judged_only_while_sending_and_matches_our_estimate_by_time() -> None:
    watch = ExtnavWatch()
    fed = [0]

    def ekf(now: float, flags: int = ABS, off_m: float = 0.0) -> None:
        """Our estimates at 30 Hz until ``now``, moving north at 2 m/s; the EKF's reports of just before."""
        while fed[0] / 30 <= now:
            watch.sent(fed[0] / 30, (2.0 * fed[0] / 30, 0.0, -1.0))
            fed[0] += 1
        watch.ekf_status(now - 0.1, flags)
        watch.local_position(now - 0.4, (2.0 * (now - 0.4) + off_m, 0.0, -1.0))  # 0.8 m behind our newest

    ekf(10.0)
    assert watch.evaluate(10.0, None) is None  # not sending
    assert watch.evaluate(10.0, 6.0) is None  # sending, within the grace
    assert watch.evaluate(10.0, 0.0) is None  # ok, not held yet
    ekf(13.0)
    ok = watch.evaluate(13.0, 0.0)
    assert ok is not None and ok.status == "ok" and "within 0.00 m" in ok.found
    ekf(14.0, off_m=1.2)
    assert watch.evaluate(14.0, 0.0) is None
    ekf(17.0, off_m=1.2)
    off = watch.evaluate(17.0, 0.0)
    assert off is not None and off.status == "FAIL" and off.brief == "EKF 1.2m off ours; check VISO_POS/origin"
    ekf(17.5, mavlink2.EKF_ATTITUDE)
    watch.evaluate(17.5, 0.0)
    ekf(20.5, mavlink2.EKF_ATTITUDE)
    unused = watch.evaluate(20.5, 0.0)
    assert unused is not None and "not used" in unused.found and watch.last is unused
    assert watch.evaluate(23.0, 0.0) is None  # the EKF's report is stale: nothing to judge


class _Link:
    """What FcChecks uses of an AutopilotLink; PARAM_* answered by a FakeParameters on the next loop turn."""

    system_id, fc_component_id, fc_alive = 1, 1, True

    def __init__(self, fake: FakeParameters | None) -> None:
        self.fake = fake
        self.sent: list[str] = []
        self.rate_results: dict[int, int | None] = {}
        self.clock_quality = ClockQuality("timesync", 0.0004, 0.0001, 10, 0.0002)
        self.checks: FcChecks | None = None

    def send(self, msg: mavlink.MavMessage) -> bytes:
        self.sent.append(msg.get_type())
        if self.fake is not None:
            for reply in self.fake.handle(msg):
                reply._header = mavlink2.MAVLink_header(reply.id, srcSystem=1, srcComponent=1)
                asyncio.get_running_loop().call_soon(self.checks.on_message, 0.0, reply)
        return b""


async def _checked(link: _Link, until: str) -> tuple[list[dict], list[Notice]]:
    """Run one episode's parameter check on ``link`` until the log says ``until``: the log, the notices said."""
    said: list[Notice] = []
    checks = FcChecks(Config(), link, requested_rates(Config()), said.append)  # type: ignore[arg-type]
    link.checks = checks
    with structlog.testing.capture_logs() as logs:
        task = asyncio.create_task(checks.run())
        checks.new_episode()
        for _ in range(200):
            await asyncio.sleep(0.02)
            if any(e["event"] == until for e in logs):
                break
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
    return logs, said


def test_parameters_are_read_never_set_and_an_absent_one_is_reported_as_absent(monkeypatch) -> None:
    monkeypatch.setattr(param_client, "TIMEOUT_S", 0.02)
    fake = FakeParameters("4.6", [EXTERNALNAV_PARM])
    fake.store("VISO_DELAY_MS", 120)
    del fake.values["EK2_ENABLE"]  # a firmware without EKF2
    link = _Link(fake)
    logs, said = asyncio.run(_checked(link, "flight controller parameters checked"))
    assert {"PARAM_SET"}.isdisjoint(link.sent) and "PARAM_REQUEST_READ" in link.sent
    (absent,) = [e for e in logs if e["event"] == "flight controller parameters absent"]
    assert absent["log_level"] == "info" and "EK2_ENABLE" in absent["names"]  # reported, not a problem
    # VISO_DELAY_MS on the measured round trips (0.4 ms + a 400 Hz loop + 1 ms): 120 ms is far too late
    assert [n.fields["check"] for n in said] == ["param VISO_DELAY_MS"]
    assert said[0].text == "QL: VISO_DELAY_MS 120, set 10"


def test_a_flight_controller_that_answers_no_parameter_is_warned_about_once(monkeypatch) -> None:
    monkeypatch.setattr(param_client, "TIMEOUT_S", 0.005)
    link = _Link(None)
    logs, said = asyncio.run(_checked(link, "flight controller parameters unanswered"))
    (warning,) = [e for e in logs if e["event"] == "flight controller parameters unanswered"]
    assert warning["log_level"] == "warning" and warning["retry_s"] == live.PARAM_RETRY_S
    assert link.checks is not None and link.checks.parameter_checks == 0 and said == []
