"""Frozen per-component configs and the one Settings object that builds them from file/env/CLI.

Units are in field names. Defaults are the simulated brain phantom of seed 001 and the
controller gains documented in docs/architecture.md ("Controller gains").
"""

from __future__ import annotations

import dataclasses
import math
import os
import secrets
from dataclasses import dataclass, field


class ConfigError(ValueError):
    """A configuration value is missing or out of range; the message names the field."""


def _require(cond: bool, name: str, why: str) -> None:
    if not cond:
        raise ConfigError(f"{name}: {why}")


@dataclass(frozen=True, slots=True)
class MembraneConfig:
    """A thin stiff layer inside the tissue (seed 001: silicone vessel-wall mimic)."""

    depth_m: float = 0.035  # from the tissue surface to the membrane's near face
    thickness_m: float = 0.0008
    stiffness_n_per_m: float = 250.0  # tenting stiffness felt at the tip before rupture
    rupture_force_n: float = 0.35  # tip force at which the membrane tears
    shaft_grip_n: float = 0.25  # extra shaft force once the torn membrane meets the outer needle

    def validate(self, name: str = "membrane") -> None:
        _require(self.depth_m > 0.0, f"{name}.depth_m", "must be > 0")
        _require(self.thickness_m > 0.0, f"{name}.thickness_m", "must be > 0")
        _require(self.stiffness_n_per_m > 0.0, f"{name}.stiffness_n_per_m", "must be > 0")
        _require(self.rupture_force_n > 0.0, f"{name}.rupture_force_n", "must be > 0")
        _require(self.shaft_grip_n >= 0.0, f"{name}.shaft_grip_n", "must be >= 0")


@dataclass(frozen=True, slots=True)
class TissueConfig:
    """Layered tissue block along the insertion axis (simple spine model; deepened in plant/)."""

    surface_pos_m: float = 0.020  # carriage position at which the tip touches the surface
    thickness_m: float = 0.080
    cutting_force_n: float = 0.12  # constant part of the tip force while cutting
    cutting_damping_n_s_per_m: float = 20.0  # seed 000 eq. 2: f_tip = s * xdot (+ constant)
    friction_n_per_m: float = 18.0  # shaft friction per metre of shaft in contact
    friction_slip_vel_mps: float = 0.0003  # velocity scale of the smooth stick/slip
    tip_to_shaft_m: float = 0.005  # inner tip sticks out 5 mm beyond the outer shaft
    membranes: tuple[MembraneConfig, ...] = (MembraneConfig(),)

    def validate(self) -> None:
        _require(self.thickness_m > 0.0, "tissue.thickness_m", "must be > 0")
        _require(self.surface_pos_m >= 0.0, "tissue.surface_pos_m", "must be >= 0")
        _require(self.cutting_force_n >= 0.0, "tissue.cutting_force_n", "must be >= 0")
        _require(self.friction_n_per_m >= 0.0, "tissue.friction_n_per_m", "must be >= 0")
        _require(self.friction_slip_vel_mps > 0.0, "tissue.friction_slip_vel_mps", "must be > 0")
        last_end = 0.0
        for i, m in enumerate(sorted(self.membranes, key=lambda m: m.depth_m)):
            m.validate(f"tissue.membranes[{i}]")
            _require(m.depth_m >= last_end, f"tissue.membranes[{i}].depth_m", "membranes overlap")
            _require(m.depth_m + m.thickness_m <= self.thickness_m, f"tissue.membranes[{i}].depth_m",
                     "membrane lies outside the tissue block")
            last_end = m.depth_m + m.thickness_m


@dataclass(frozen=True, slots=True)
class DeviceConfig:
    """1-DOF cable-driven carriage of seed 001 (limits are the device's, never exceeded)."""

    carriage_mass_kg: float = 0.25
    carriage_damping_n_s_per_m: float = 15.0  # geared DC motor back-EMF + guide friction
    max_force_n: float = 10.0
    max_vel_mps: float = 0.010
    stroke_m: float = 0.130
    encoder_resolution_m: float = 1e-5  # 0.01 mm optical encoder
    # Calibration noise RMSE of the four force sensors (seed 001 §II-A).
    tip_noise_n: float = 0.0042
    shaft_noise_n: float = 0.030
    hand_noise_n: float = 0.072
    actuator_noise_n: float = 0.133
    tip_full_scale_n: float = 10.0
    other_full_scale_n: float = 40.0

    def validate(self) -> None:
        _require(self.carriage_mass_kg > 0.0, "device.carriage_mass_kg", "must be > 0")
        _require(0.0 < self.max_force_n <= 10.0, "device.max_force_n", "must be in (0, 10] N")
        _require(0.0 < self.max_vel_mps <= 0.010, "device.max_vel_mps", "must be in (0, 0.010] m/s")
        _require(0.0 < self.stroke_m <= 0.130, "device.stroke_m", "must be in (0, 0.130] m")


@dataclass(frozen=True, slots=True)
class HandConfig:
    """Operator hand as mass-spring-damper around an intended trajectory.

    Values within the ranges reported for human hand/arm impedance in haptics (effective
    mass 0.1-1 kg, stiffness 100-1000 N/m, damping 2-10 N s/m; Hajian & Howe 1997,
    Kuchenbecker et al. 2003).
    """

    mass_kg: float = 0.30
    stiffness_n_per_m: float = 300.0
    damping_n_s_per_m: float = 6.0


@dataclass(frozen=True, slots=True)
class OperatorConfig:
    """Virtual operator for the live demo: advance, pause, retract, repeat."""

    speed_mps: float = 0.002
    retract_speed_mps: float = 0.005
    target_pos_m: float = 0.090  # carriage position to advance to (70 mm deep)
    pause_s: float = 1.5
    start_pos_m: float = 0.005

    def validate(self) -> None:
        _require(0.0 < self.speed_mps <= 0.010, "operator.speed_mps", "must be in (0, 0.010] m/s")
        _require(0.0 < self.retract_speed_mps <= 0.010, "operator.retract_speed_mps", "must be in (0, 0.010] m/s")
        _require(self.start_pos_m < self.target_pos_m, "operator.target_pos_m", "must exceed start_pos_m")


@dataclass(frozen=True, slots=True)
class ControllerConfig:
    """Admittance controller of seed 001 eq. (1)-(2). Units: k_if m/(N s), k_pf m/N, k_a N/m."""

    mode: str = "tip"
    alpha: float = 6.0
    k_if_m_per_n_s: float = 0.02
    k_pf_m_per_n: float = 1.0e-4
    k_a_n_per_m: float = 2000.0

    def validate(self) -> None:
        _require(self.mode in ("tip", "tip+shaft"), "controller.mode", "must be 'tip' or 'tip+shaft'")
        _require(math.isfinite(self.alpha) and 1.0 <= self.alpha <= 40.0, "controller.alpha", "must be in [1, 40]")
        _require(self.k_if_m_per_n_s > 0.0, "controller.k_if_m_per_n_s", "must be > 0")
        _require(self.k_pf_m_per_n >= 0.0, "controller.k_pf_m_per_n", "must be >= 0")
        _require(self.k_a_n_per_m > 0.0, "controller.k_a_n_per_m", "must be > 0")


@dataclass(frozen=True, slots=True)
class SafetyConfig:
    """Limits and fault thresholds of the safety supervisor."""

    max_force_n: float = 10.0
    max_vel_mps: float = 0.010
    stroke_min_m: float = 0.0
    stroke_max_m: float = 0.130
    soft_margin_m: float = 0.003  # soft limits sit this far inside the stroke
    brake_damping_n_s_per_m: float = 400.0  # category-1 controlled stop
    stop_vel_mps: float = 0.0002  # below this a controlled stop is complete
    stop_timeout_s: float = 0.5  # ... or after this long braking (the hand may keep pushing)
    overrun_lag_s: float = 0.002
    overrun_streak_limit: int = 100  # consecutive late steps (20 ms at 5 kHz) -> fault

    def validate(self) -> None:
        _require(0.0 < self.max_force_n <= 10.0, "safety.max_force_n", "must be in (0, 10] N")
        _require(0.0 < self.max_vel_mps <= 0.010, "safety.max_vel_mps", "must be in (0, 0.010] m/s")
        _require(0.0 <= self.stroke_min_m < self.stroke_max_m <= 0.130, "safety.stroke_max_m",
                 "stroke must lie within 0-0.130 m")


@dataclass(frozen=True, slots=True)
class LoopConfig:
    """Real-time loop: fixed step, catch-up pacing, ring sizes."""

    rate_hz: float = 5000.0
    wake_period_s: float = 0.001
    ring_samples: int = 1 << 16  # 13 s at 5 kHz
    ring_events: int = 4096
    stats_window_steps: int = 10000
    seed: int = 1

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz

    def validate(self) -> None:
        _require(100.0 <= self.rate_hz <= 20000.0, "loop.rate_hz", "must be in [100, 20000]")
        _require(self.ring_samples >= 4096, "loop.ring_samples", "must be >= 4096")


@dataclass(frozen=True, slots=True)
class ApiConfig:
    """Web side: bind address, ports, tokens, stream rates."""

    host: str = "127.0.0.1"
    api_port: int = 8000
    console_port: int = 8080
    supervisor_token: str = ""
    operator_token: str = ""
    frame_rate_hz: float = 30.0
    bucket_samples: int = 25  # 5 ms min/max buckets at 5 kHz
    static_dir: str = ""

    def validate(self) -> None:
        _require(0 < self.frame_rate_hz <= 60.0, "api.frame_rate_hz", "must be in (0, 60] Hz")
        _require(self.bucket_samples >= 1, "api.bucket_samples", "must be >= 1")
        _require(len(self.supervisor_token) >= 16, "api.supervisor_token", "must be at least 16 characters")
        _require(len(self.operator_token) >= 16, "api.operator_token", "must be at least 16 characters")


def is_loopback(host: str) -> bool:
    return host in ("127.0.0.1", "localhost", "::1") or host.startswith("127.")


@dataclass(frozen=True, slots=True)
class Settings:
    """Everything a process needs, built once and passed down; no module-level state."""

    tissue: TissueConfig = field(default_factory=TissueConfig)
    device: DeviceConfig = field(default_factory=DeviceConfig)
    hand: HandConfig = field(default_factory=HandConfig)
    operator: OperatorConfig = field(default_factory=OperatorConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    api: ApiConfig = field(default_factory=ApiConfig)
    plant: str = "sim"

    def validate(self) -> "Settings":
        self.tissue.validate()
        self.device.validate()
        self.operator.validate()
        self.controller.validate()
        self.safety.validate()
        self.loop.validate()
        self.api.validate()
        return self

    @classmethod
    def build(
        cls,
        *,
        env: dict[str, str] | None = None,
        host: str | None = None,
        api_port: int | None = None,
        console_port: int | None = None,
        plant: str | None = None,
    ) -> "Settings":
        """Environment, then CLI overrides, into one validated Settings.

        Binding beyond loopback requires NEEDLE_CONSOLE_TOKEN to be set explicitly, so a
        server reachable from the network never runs on a token nobody chose.
        """
        env = dict(os.environ if env is None else env)
        host = host or env.get("NEEDLE_CONSOLE_HOST", "127.0.0.1")
        sup = env.get("NEEDLE_CONSOLE_TOKEN", "")
        if not sup and not is_loopback(host):
            raise ConfigError(f"api.supervisor_token: binding to {host} requires NEEDLE_CONSOLE_TOKEN")
        api = ApiConfig(
            host=host,
            api_port=int(api_port if api_port is not None else env.get("NEEDLE_CONSOLE_API_PORT", 8000)),
            console_port=int(console_port if console_port is not None else env.get("NEEDLE_CONSOLE_PORT", 8080)),
            supervisor_token=sup or secrets.token_urlsafe(24),
            operator_token=env.get("NEEDLE_CONSOLE_OPERATOR_TOKEN", "") or secrets.token_urlsafe(24),
        )
        return cls(api=api, plant=plant or env.get("NEEDLE_CONSOLE_PLANT", "sim")).validate()

    def replace(self, **changes) -> "Settings":
        return dataclasses.replace(self, **changes).validate()
