"""The pieces of sitl/run_sitl.py that need no SITL, against hand-computed truth.

sitl/ is not a package: the script is imported from its path.
"""

from __future__ import annotations

import importlib.util
import itertools
import math
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavparm
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from quadlocd.config import config_from_dict, dump_toml, load_config
from quadlocd.core.frames import dcm_from_euler, earth_radii_m
from quadlocd.protocols import mavlink
from quadlocd.protocols.marvelmind import BeaconPositions, HedgePosition, MarvelmindDecoder, RawDistances

ROOT = Path(__file__).resolve().parents[3]
SCRIPT = ROOT / "sitl" / "run_sitl.py"
SITL_PARM = ROOT / "sitl" / "sitl.parm"
BASE_PARM = ROOT / "configs" / "ardupilot-externalnav.parm"


def _load():
    if str(SCRIPT.parent) not in sys.path:  # its siblings sitl_figures, sitl_flow (as `python sitl/run_sitl.py`)
        sys.path.insert(0, str(SCRIPT.parent))
    spec = importlib.util.spec_from_file_location("run_sitl", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["run_sitl"] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


rs = _load()

CMAC = rs.Home(-35.363261, 149.165230, 584.0)


# --- geodetic -> NED --------------------------------------------------------------------------------


def test_a_hundred_thousandth_of_a_degree_of_latitude_is_1_11_m_north():
    home = rs.Home(51.0, -114.0, 1100.0)
    ned = rs.geodetic_to_ned(51.0 + 1e-5, -114.0, 1100.0, home)
    # 2 pi 6378100 m / 360 deg * 1e-5 deg = 1.11319 m (ArduPilot's sphere)
    assert ned[0] == pytest.approx(6378100.0 * math.pi / 180.0 * 1e-5, rel=1e-9)
    assert ned[0] == pytest.approx(1.11, abs=0.005)
    assert ned[1] == 0.0 and ned[2] == 0.0
    # within 0.3 % of the WGS-84 meridian radius at 51 deg
    r_m, _ = earth_radii_m(math.radians(51.0))
    assert ned[0] == pytest.approx(r_m * math.radians(1e-5), rel=3e-3)


def test_longitude_shrinks_with_the_cosine_of_latitude_and_altitude_is_up():
    home = rs.Home(60.0, 10.0, 100.0)
    ned = rs.geodetic_to_ned(60.0, 10.0 + 1e-5, 101.5, home)
    assert ned[0] == 0.0
    assert ned[1] == pytest.approx(1.1131884502 * 0.5, rel=1e-6)  # cos 60 deg = 1/2
    assert ned[2] == pytest.approx(-1.5)


def test_longitude_difference_wraps_at_the_antimeridian():
    home = rs.Home(0.0, 179.99999, 0.0)
    ned = rs.geodetic_to_ned(0.0, -179.99999, 0.0, home)
    assert ned[1] == pytest.approx(2 * 1.1131884502, rel=1e-6)


def test_sitl_degE7_integers_resolve_centimetres():
    a = rs.geodetic_to_ned(-353632610 * 1e-7, 1491652300 * 1e-7, 584.0, CMAC)
    b = rs.geodetic_to_ned(-353632609 * 1e-7, 1491652300 * 1e-7, 584.0, CMAC)
    assert np.allclose(a, 0.0, atol=1e-6)
    assert b[0] - a[0] == pytest.approx(0.011131884502, rel=1e-5)


def test_parse_home_takes_sim_vehicle_location_strings():
    assert rs.parse_home("-35.363261,149.165230,584,353") == CMAC
    assert rs.parse_home("51.0795, -114.1337, 1100") == rs.Home(51.0795, -114.1337, 1100.0)
    for bad in ("1,2", "91,0,0", "0,181,0", "a,b,c", "0,0,nan"):
        with pytest.raises(ValueError):
            rs.parse_home(bad)


# --- NED -> Marvelmind frames -------------------------------------------------------------------------


def _decode(data):
    frames = MarvelmindDecoder().feed(data)
    assert all(f is not None for f in frames)
    return frames


def test_frames_decode_to_the_hand_computed_ranges_enu_map():
    # map_yaw 90: the map is ENU. Antenna at NED (4, 3, 0) -> map (x=E=3, y=N=4, z=up=0).
    room = rs.Room(map_yaw_deg=90.0, map_origin_ned_m=(0.0, 0.0, 0.0),
                   beacons=((1, (0.0, 0.0, 0.0)), (2, (3.0, 4.0, 12.0)), (3, (6.0, 8.0, 0.0)), (4, (3.0, -4.0, 6.0))),
                   hedge_address=7)
    # 3-4-5, 0-0-12, 3-4-5, 0-8-6 triangles
    frames = _decode(rs.marvelmind_frames((4.0, 3.0, 0.0), room, 123456))
    assert [type(f) for f in frames] == [RawDistances, HedgePosition]
    dist, pos = frames
    assert dist.hedge_address == 7
    assert dist.slots == ((1, 5000), (2, 12000), (3, 5000), (4, 10000))
    assert dist.timestamp == 123456 and pos.timestamp == 123456
    assert (pos.x, pos.y, pos.z) == (3000, 4000, 0)
    assert pos.valid and pos.address == 7 and pos.flags & 0x02  # ms timestamps
    assert pos.t_source_s == pytest.approx(123.456)


def test_frames_in_a_north_aligned_map_and_an_offset_origin():
    # map_yaw 0: +x north, +y west (heading -90), +z up. Map origin at NED (1, 1, 0).
    room = rs.Room(map_yaw_deg=0.0, map_origin_ned_m=(1.0, 1.0, 0.0),
                   beacons=((1, (0.0, 0.0, 1.0)), (2, (3.0, 0.0, 5.0))))
    # NED (4, -3, -1): 3 m north, 4 m west, 1 m up of the map origin -> map (3, 4, 1)
    dist, pos = _decode(rs.marvelmind_frames((4.0, -3.0, -1.0), room, 0))
    assert (pos.x, pos.y, pos.z) == (3000, 4000, 1000)
    # beacon 1: (3, 4, 0) away -> 5 m; beacon 2: (0, 4, -4) away -> 4 sqrt 2 = 5.65685 m -> 5657 mm
    assert dist.ranges == ((1, 5.0), (2, 5.657))


def test_range_noise_is_small_and_seeded():
    room = rs.make_room()
    p = (1.0, 2.0, -1.5)
    truth = dict(rs.hedgehog_ranges_m(p, room))
    a = _decode(rs.marvelmind_frames(p, room, 1, range_noise_m=0.01, rng=np.random.default_rng(3)))[0]
    b = _decode(rs.marvelmind_frames(p, room, 1, range_noise_m=0.01, rng=np.random.default_rng(3)))[0]
    assert a == b
    assert all(abs(r - truth[addr]) < 0.06 for addr, r in a.ranges)
    with pytest.raises(ValueError):
        rs.marvelmind_frames(p, room, 1, range_noise_m=0.01)


def test_timestamps_wrap_at_32_bits():
    dist, pos = _decode(rs.marvelmind_frames((0.0, 0.0, 0.0), rs.make_room(), (1 << 32) + 5))
    assert dist.timestamp == 5 and pos.timestamp == 5


def test_beacon_frame_decodes_to_the_room():
    room = rs.make_room()
    (frame,) = _decode(rs.beacon_frame(room))
    assert isinstance(frame, BeaconPositions)
    got = frame.positions_m
    for address, xyz in room.beacons:
        assert np.allclose(got[address], xyz, atol=5e-4)


def test_antenna_lever_arm_turns_with_the_vehicle():
    # heading 90 deg: body x (forward) points east
    p = rs.antenna_ned((1.0, 2.0, -1.0), 0.0, 0.0, math.radians(90.0), (0.2, 0.0, -0.1))
    assert np.allclose(p, (1.0, 2.2, -1.1))


def test_the_default_room_surrounds_the_square():
    room = rs.make_room(centre_ned=(2.0, 2.0, 0.0))
    # the hall centre is at map (7, 7, 0)
    assert np.allclose(room.to_map((2.0, 2.0, 0.0)), (7.0, 7.0, 0.0))
    assert all(room.contains(c) for c in rs.square_waypoints((0.0, 0.0), 4.0, 1.5))
    assert not room.contains((20.0, 0.0, 0.0))
    big = rs.make_room(centre_ned=(5.0, 5.0, 0.0), size_m=16.0)
    assert all(big.contains(c) for c in rs.square_waypoints((0.0, 0.0), 10.0, 1.5))


# --- magnetometer site --------------------------------------------------------------------------------


def test_mag_site_recovers_declination_intensity_and_inclination():
    dec, inc, f = math.radians(12.0), math.radians(-65.0), 58.0
    m_n = f * np.array([math.cos(inc) * math.cos(dec), math.cos(inc) * math.sin(dec), math.sin(inc)])
    samples = []
    for roll, pitch, yaw in ((0.02, -0.03, 1.0), (0.0, 0.01, -2.5), (-0.01, 0.0, 0.3)):
        m_b = dcm_from_euler(roll, pitch, yaw).T @ m_n
        samples.append((m_b, roll, pitch, yaw))
    site = rs.mag_site(samples)
    assert site.declination_deg == pytest.approx(12.0)
    assert site.inclination_deg == pytest.approx(-65.0)
    assert site.field_ut == pytest.approx(58.0)
    with pytest.raises(ValueError):
        rs.mag_site([])


# --- config, waypoints, EKF flags, messages ---------------------------------------------------------


def _config(tmp_path):
    room = rs.make_room()
    return rs.daemon_config(home=CMAC, room=room, hedgehog=tmp_path / "hedgehog", recordings=tmp_path / "rec",
                            mavlink_url="tcp:127.0.0.1:5763", mag=rs.MagSite(11.5, 57.2, -65.3)), room


def test_config_loads_with_quadlocd_and_matches_the_setup(tmp_path):
    cfg, room = _config(tmp_path)
    assert (cfg.origin.lat_deg, cfg.origin.lon_deg, cfg.origin.alt_m) == (-35.363261, 149.16523, 584.0)
    assert cfg.mavlink.url == "tcp:127.0.0.1:5763" and cfg.mavlink.system_id == 1
    assert cfg.marvelmind.enabled and cfg.marvelmind.port == str(tmp_path / "hedgehog")
    assert cfg.marvelmind.latency_ms == 40.0
    assert cfg.marvelmind.map_yaw_deg == room.map_yaw_deg
    assert cfg.marvelmind.map_origin_ned_m == room.map_origin_ned_m
    assert cfg.flow.enabled is False
    assert cfg.recording.directory == str(tmp_path / "rec")
    assert cfg.output.vision_rate_hz == 30.0
    assert (cfg.mag.declination_deg, cfg.mag.field_ut, cfg.mag.inclination_deg) == (11.5, 57.2, -65.3)
    # the file the script writes loads back equal
    path = tmp_path / "quadlocd-sitl.toml"
    path.write_text(dump_toml(cfg), encoding="utf-8")
    assert load_config(path) == cfg
    assert config_from_dict(rs.daemon_config_dict(home=CMAC, room=room, hedgehog=tmp_path / "h",
                                                  recordings=tmp_path, mavlink_url="tcp:127.0.0.1:5763",
                                                  mag=rs.MagSite(0.0, 0.0, 0.0))).flow.enabled is False


def test_square_waypoints():
    assert rs.square_waypoints((0.0, 0.0), 4.0, 1.5) == [(4.0, 0.0, -1.5), (4.0, 4.0, -1.5), (0.0, 4.0, -1.5),
                                                         (0.0, 0.0, -1.5)]
    wps = rs.square_waypoints((1.0, -2.0), 3.0, 2.0)
    assert wps[-1] == (1.0, -2.0, -2.0)
    loop = [(1.0, -2.0), *[(n, e) for n, e, _ in wps]]
    assert [math.dist(a, b) for a, b in itertools.pairwise(loop)] == [3.0] * 4


def test_ekf_flags():
    nav = 1 | 2 | 4 | 8 | 16 | 32  # attitude, velocities, relative + absolute horizontal, absolute vertical
    assert rs.ekf_uses_extnav(nav)
    assert not rs.ekf_uses_extnav(nav | 128)  # constant position mode
    assert not rs.ekf_uses_extnav(1 | 2 | 4 | 8)  # relative only
    assert not rs.ekf_uses_extnav(1024 | 16)  # uninitialised
    assert rs.ekf_flag_names(16 | 128) == "pos_horiz_abs, const_pos_mode"


def test_position_target_is_local_ned_position_only():
    # ignore vx vy vz (8 16 32), ax ay az (64 128 256), yaw (1024), yaw rate (2048)
    assert rs.TYPE_MASK_POSITION_ONLY == 3576
    msg = rs.position_target(1, 1, 1234, (4.0, 0.0, -1.5))
    packed = msg.pack(mavlink.new_mav(255, 190))
    back = mavlink.new_mav(0, 0).decode(bytearray(packed))
    assert back.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert back.coordinate_frame == mavlink2.MAV_FRAME_LOCAL_NED == 1
    assert back.type_mask == 3576
    assert (back.x, back.y, back.z) == (4.0, 0.0, -1.5)
    assert (back.target_system, back.target_component) == (1, 1)


def test_only_loopback_tcp():
    assert rs.loopback_tcp("tcp:127.0.0.1:5760") == ("127.0.0.1", 5760)
    for bad in ("tcp:192.168.1.2:5760", "udp:127.0.0.1:14550", "tcp:127.0.0.1:0", "tcp:127.0.0.1", "/dev/ttyS4"):
        with pytest.raises(ValueError):
            rs.loopback_tcp(bad)


def test_arguments(tmp_path):
    o = rs.parse_args(["--workdir", str(tmp_path)])
    assert (o.sitl, o.daemon_url) == ("tcp:127.0.0.1:5760", "tcp:127.0.0.1:5763")
    assert (o.square_m, o.height_m, o.home) == (4.0, 1.5, CMAC)
    assert rs.parse_args(["--home=51.0795,-114.1337,1100,90"]).home == rs.Home(51.0795, -114.1337, 1100.0)
    for bad in (["--sitl", "tcp:10.0.0.2:5760"], ["--daemon-url", "tcp:127.0.0.1:5760"], ["--square", "0"],
                ["--home", "1,2"], ["--height", "30"]):
        with pytest.raises(SystemExit) as e:
            rs.parse_args(bad)
        assert e.value.code == 2


# --- truth history and verdict ----------------------------------------------------------------------------


def test_truth_history_interpolates():
    h = rs.TruthHistory()
    assert h.latest is None and h.position_at(0.0) is None
    h.add(rs.TruthSample(10.0, np.array([0.0, 0.0, 0.0]), (0.0, 0.0, 0.0)))
    h.add(rs.TruthSample(10.1, np.array([1.0, 2.0, -1.0]), (0.0, 0.0, 0.0)))
    assert np.allclose(h.position_at(10.025), (0.25, 0.5, -0.25))
    assert h.position_at(9.9) is None and h.position_at(10.2) is None
    assert h.latest.t == 10.1


def test_judge():
    good = [rs.Corner((4.0, 0.0, -1.5), True, 0.1)] * 4
    stats = rs.ErrorStats()
    stats.add((0.0, 0.0, -1.5), (0.3, 0.0, -1.4))
    assert rs.judge(good, stats, 0.5, True) == []
    assert stats.describe().startswith("1 samples: horizontal RMS 0.300 m, max 0.300 m; vertical RMS 0.100 m")
    assert rs.judge(good, stats, 0.2, True) == ["ArduPilot's position was up to 0.30 m from the truth (> 0.2 m)"]
    assert rs.judge([*good[:3], rs.Corner((0.0, 0.0, -1.5), False)], stats, 0.5, False) == [
        "corner 4 not reached", "did not land and disarm"]
    assert rs.judge([rs.Corner((4.0, 0.0, -1.5), True, 0.7)], stats, 0.5, True) == [
        "corner 1: the vehicle was 0.70 m from it (> 0.5 m)"]
    assert rs.judge([], rs.ErrorStats(), 0.5, True) == ["no square flown", "no LOCAL_POSITION_NED during the square"]


# --- sitl/sitl.parm -----------------------------------------------------------------------------------

_PARM_LINE = re.compile(r"([A-Z][A-Z0-9_]*) (-?\d+(?:\.\d+)?)")


def _parm(path):
    """A .parm file read strictly: comment lines, blank lines and ``NAME VALUE`` lines only."""
    params = {}
    for number, line in enumerate(path.read_text(encoding="ascii").splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        match = _PARM_LINE.fullmatch(line)
        assert match, f"line {number} is not 'NAME VALUE' (comments go on their own line): {line!r}"
        name, value = match.groups()
        assert len(name) <= 16, f"line {number}: ArduPilot parameter names have at most 16 characters"
        assert name not in params, f"line {number}: {name} set twice"
        params[name] = float(value)
    return params


def test_sitl_parm_format_and_pymavlink_agree():
    theirs = mavparm.MAVParmDict()
    assert theirs.load(str(SITL_PARM))
    assert dict(theirs) == _parm(SITL_PARM)


def test_sitl_parm_links_gps_and_arming():
    p = _parm(SITL_PARM)
    # MAVLink 2 on SERIAL0 (script, tcp 5760), SERIAL1 (free, 5762), SERIAL2 (daemon, 5763)
    assert p["SERIAL0_PROTOCOL"] == p["SERIAL1_PROTOCOL"] == p["SERIAL2_PROTOCOL"] == 2
    assert p["SIM_GPS1_ENABLE"] == 0 and p["SIM_GPS_DISABLE"] == 1
    # 4.7 ARMING_SKIPCHK: skip GPS lock (bit 3) and GPS configuration (bit 12) only; visual odometry (bit 18) stays
    assert int(p["ARMING_SKIPCHK"]) == (1 << 3) | (1 << 12) == 4104
    # the same indoor speeds under the old (cm/s) and the 4.7 (m/s) names
    for old, new in (("WPNAV_SPEED", "WP_SPD"), ("WPNAV_ACCEL", "WP_ACC"), ("WPNAV_SPEED_UP", "WP_SPD_UP"),
                     ("WPNAV_SPEED_DN", "WP_SPD_DN"), ("LAND_SPEED", "LAND_SPD_MS")):
        assert p[old] == pytest.approx(100.0 * p[new])


def test_sitl_parm_on_top_of_the_base_file_keeps_external_navigation():
    if not BASE_PARM.exists():
        pytest.skip("configs/ardupilot-externalnav.parm not there")
    base = _parm(BASE_PARM)
    merged = {**base, **_parm(SITL_PARM)}  # sim_vehicle.py loads the later file over the earlier one
    # the daemon's link is the base file's TELEM2 (SERIAL2 = tcp 5763 in SITL, run_sitl.py's --daemon-url)
    assert base.get("SERIAL2_PROTOCOL") == 2
    assert rs.parse_args([]).daemon_url.endswith(":5763")
    assert merged["VISO_TYPE"] in (1, 3) and merged.get("VISO_QUAL_MIN", 0) <= 0
    for axis in ("POSXY", "VELXY", "YAW"):
        assert merged[f"EK3_SRC1_{axis}"] == 6
    assert merged["GPS1_TYPE"] == 0
    assert merged.get("COMPASS_ENABLE", 1) == 1  # the daemon's magnetometer comes from RAW_IMU


# --- the cases' options, the outage, the safety verdict ----------------------------------------------------


def test_case_options(tmp_path):
    o = rs.parse_args([])
    assert (o.speed_mps, o.outage, o.ekf_sources, o.wind_mps, o.flow_sim, o.flow_fail, o.reboot_first) == (
        None, None, "full", None, False, None, False)
    o = rs.parse_args(["--square", "6", "--speed", "1.5", "--outage-leg", "3", "--outage-s", "12", "--ekf-sources",
                       "position-only", "--flow", "sim", "--wind", "0.2", "--flow-fail", "stuck", "--flow-fail-at",
                       "2", "--reboot-first", "--samples", str(tmp_path / "s.csv"), "--json", "-"])
    assert (o.square_m, o.speed_mps, o.ekf_sources, o.wind_mps, o.flow_sim) == (6.0, 1.5, "position-only", 0.2, True)
    assert (o.outage.leg, o.outage.duration_s, o.outage.start) == (3, 12.0, None)
    assert (o.flow_fail, o.flow_fail_at_s, o.reboot_first) == ("stuck", 2.0, True)
    assert o.samples == tmp_path / "s.csv" and str(o.json_out) == "-"
    for bad in (["--outage-leg", "3"], ["--outage-s", "5"], ["--outage-leg", "5", "--outage-s", "5"],
                ["--outage-leg", "1", "--outage-s", "0"], ["--speed", "0"], ["--ekf-sources", "gps"],
                ["--flow-fail", "stuck", "--outage-leg", "1", "--outage-s", "5"],  # without --flow sim
                ["--flow", "sim", "--flow-fail", "dead"],  # without an outage
                ["--wind", "-1"]):
        with pytest.raises(SystemExit) as e:
            rs.parse_args(bad)
        assert e.value.code == 2


def test_outage_starts_1_s_into_its_leg():
    o = rs.Outage(leg=3, duration_s=12.0)
    o.begin_leg(2, 100.0)
    assert o.start is None and not o.active(100.0)
    o.begin_leg(3, 200.0)
    assert o.start == 201.0
    assert not o.active(200.9) and o.active(201.0) and o.active(212.9) and not o.active(213.0)
    o.begin_leg(3, 300.0)  # once only
    assert o.start == 201.0


def test_safety_problems():
    ok = {"confident_while_wrong": False}
    assert rs.safety_problems(ok, None) == []
    assert rs.safety_problems(ok, 12.5) == []
    assert rs.safety_problems(ok, 30.5) == ["back on external navigation 30.5 s after the reboot (> 30 s)"]
    assert rs.safety_problems(ok, math.inf) == ["back on external navigation inf s after the reboot (> 30 s)"]
    assert rs.safety_problems({"confident_while_wrong": True}, None) == [
        "EKF3 claimed an absolute horizontal position while more than 3 m from the truth"]


def test_config_with_the_simulated_flow_sensor_and_position_only(tmp_path):
    import sitl_flow

    cfg = rs.daemon_config(home=CMAC, room=rs.make_room(), hedgehog=tmp_path / "h", recordings=tmp_path,
                           mavlink_url="tcp:127.0.0.1:5763", mag=rs.MagSite(0.0, 50.0, -60.0),
                           flow=sitl_flow.flow_config(sitl_flow.SITL_FLOW_MODEL), speed_estimate=False)
    assert cfg.flow.enabled and cfg.flow.scale_factor == 1.1 and cfg.flow.axis_body == (1.0, 0.0, 0.0)
    assert cfg.output.speed_estimate is False  # VISION_POSITION_ESTIMATE only
    assert dict(rs.POSITION_ONLY_PARAMS) == {"EK3_SRC1_POSXY": 6, "EK3_SRC1_VELXY": 0, "EK3_SRC1_VELZ": 0,
                                             "EK3_SRC1_POSZ": 1, "EK3_SRC1_YAW": 1, "COMPASS_USE": 1}


def test_truth_carried_to_the_sample_time():
    s = rs.TruthSample(10.0, np.array([1.0, 2.0, -1.5]), (0.0, 0.0, 0.0), np.array([1.0, -2.0, 0.5]))
    assert np.allclose(s.position_at(10.1), (1.1, 1.8, -1.45))


def test_json_has_no_nan():
    assert rs._finite_or_none({"a": [math.nan, 1.0, (math.inf, 2)], "b": "x"}) == {"a": [None, 1.0, [None, 2]],
                                                                                 "b": "x"}
