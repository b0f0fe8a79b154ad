"""Wiring shared by the composition roots (replay, daemon, benchmark): config -> estimator parts."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from quadlocd.config import Config
from quadlocd.core.events import SensorEvent
from quadlocd.core.outputs import AidStatus, NavSolution
from quadlocd.core.units import G0
from quadlocd.estimation.filter import Estimator
from quadlocd.estimation.params import EstimatorParams, HeadingSource, PositionSource, Strategy
from quadlocd.estimation.process import ProcessNoise
from quadlocd.estimation.qc import QcParams
from quadlocd.estimation.strapdown import InsParams
from quadlocd.evaluation.outages import OutageSchedule
from quadlocd.pipeline.decode import DecoderSettings, RecordingDecoder
from quadlocd.pipeline.merge import ReorderBuffer
from quadlocd.pipeline.run import Pipeline


def estimator_params(cfg: Config, strategy: str | None = None) -> EstimatorParams:
    """The estimator's frozen parameters from a validated config (``strategy`` overrides the config's)."""
    est = cfg.estimator
    qc = QcParams(
        n_bs=est.smoother_taps, window_s=est.height_window_s,
        t_hc1_m=est.height_change_m[0], t_hc2_m=est.height_change_m[1],
        sigma_vv_mps=est.vertical_sigma_mps, sigma_vmax_mps=est.max_sigma_mps,
        t_theta1_rad=math.radians(est.pitch_deg[0]), t_theta2_rad=math.radians(est.pitch_deg[1]),
        sigma_vf_mps=est.forward_sigma_mps,
    )
    noise = ProcessNoise(
        gyro_noise_density_radps_rthz=math.radians(est.gyro_noise_dps_rthz),
        accel_noise_density_mps2_rthz=est.accel_noise_ug_rthz * 1e-6 * G0,
        gyro_bias_sigma_radps=math.radians(est.gyro_bias_dps), gyro_bias_tau_s=est.bias_tau_s,
        accel_bias_sigma_mps2=est.accel_bias_mg * 1e-3 * G0, accel_bias_tau_s=est.bias_tau_s,
    )
    mm, flow, mag = cfg.marvelmind, cfg.flow, cfg.mag
    return EstimatorParams(
        ins=InsParams(lat_rad=math.radians(cfg.origin.lat_deg), alt_m=cfg.origin.alt_m),
        noise=noise,
        strategy=Strategy(strategy or est.strategy),
        antenna_body_m=np.array(mm.antenna_body_m),
        map_yaw_deg=mm.map_yaw_deg,
        map_origin_ned_m=np.array(mm.map_origin_ned_m),
        flow_enabled=flow.enabled,
        flow_axis_body=np.array(flow.axis_body),
        flow_lever_body_m=np.array(flow.lever_body_m),
        mps_per_slm=flow.mps_per_slm,
        flow_bias_mps=flow.bias_mps,
        flow_scale_factor=flow.scale_factor,
        online_flow_calibration=est.online_flow_calibration,
        drag_aiding=est.drag_aiding,
        dead_reckoning_zeros=est.dead_reckoning_zeros,
        hard_iron_ut=np.array(mag.hard_iron_ut),
        soft_iron=np.array(mag.soft_iron),
        declination_rad=math.radians(mag.declination_deg),
        field_ut=mag.field_ut,
        inclination_rad=math.radians(mag.inclination_deg),
        heading_source=HeadingSource(est.heading_source),
        heading_sigma_rad=math.radians(est.heading_sigma_deg),
        heading_update_hz=est.heading_update_hz,
        heading_floor_rad=math.radians(est.heading_floor_deg),
        mag_norm_tolerance=est.mag_norm_tolerance,
        mag_dip_tolerance_rad=math.radians(est.mag_dip_tolerance_deg),
        velocity_update_hz=est.velocity_update_hz,
        sigma_lateral_mps=est.lateral_sigma_mps,
        velocity_gate_sigma=est.velocity_gate_sigma,
        qc=qc,
        expect_position=mm.enabled,
        position_source=PositionSource(est.position_source),
        range_sigma_m=est.range_sigma_m,
        position_update_hz=est.position_update_hz,
        position_sigma_m=est.position_sigma_m,
        gate_probability=est.gate_probability,
        dead_reckoning_timeout_s=est.dead_reckoning_timeout_s,
        dead_reckoning_velocity_error_mps=est.dead_reckoning_velocity_error_mps,
        imu_gap_bridge_s=est.imu_gap_bridge_s,
        zupt=est.zupt,
    )


def decoder_settings(cfg: Config) -> DecoderSettings:
    """How recorded or live traffic is decoded into events, from the config."""
    return DecoderSettings(
        system_id=cfg.mavlink.system_id,
        component_id=cfg.mavlink.component_id,
        marvelmind_latency_s=cfg.marvelmind.latency_ms * 1e-3,
        flow_offset=float(cfg.flow.offset),
        flow_scale=cfg.flow.scale,
        hedge_positions=cfg.estimator.position_source == "hedgehog",
    )


def pipeline(
    cfg: Config,
    strategy: str | None = None,
    outages: OutageSchedule | None = None,
    *,
    on_solution: Callable[[NavSolution, bool], None] | None = None,
    on_status: Callable[[AidStatus], None] | None = None,
    on_event: Callable[[SensorEvent], None] | None = None,
) -> Pipeline:
    """The shared pipeline for ``cfg`` (``strategy`` overrides the config's), callbacks as in :class:`Pipeline`."""
    return Pipeline(
        RecordingDecoder(decoder_settings(cfg)),
        ReorderBuffer(cfg.estimator.fusion_horizon_ms * 1e-3),
        Estimator(estimator_params(cfg, strategy)),
        outages,
        on_solution=on_solution, on_status=on_status, on_event=on_event,
    )
