"""The control core: one pure step for N cars.

``step(cfg, state, inputs, dt) -> (state, outputs)`` reads no clock, opens no socket and logs
nothing. It runs one compiled kernel (:func:`firmware_py.kernel.step_cars`) that calls each car's
laws in the paper's order (:func:`firmware_py.kernel.step_car`):

1. estimate the state from the raw sensors (:func:`firmware_py.estimator.estimate_car`);
2. advance the safety state machine (:func:`firmware_py.safety.safety_car`);
3. (cars that were just armed) start observer, shaper and CSI at the estimate;
4. distributed observer on neighbours' beacons and the reference, eq. 11-14
   (:func:`firmware_py.observers.observer_car`);
5. shape the desired signal (:func:`firmware_py.shaping.shape_car`);
6. causal steady-state inverse, eq. 5-7 (:func:`firmware_py.csi.csi_car`), then the full desired
   state X_d, eq. 3 (:func:`firmware_py.csi.desired_state`);
7. u = u_d + K (X_d - X) - k_i xi - k_u u_prev, eq. 10 (:mod:`firmware_py.tracking`), heading hold,
   split per wheel, saturate; zero unless BALANCING. The command acts from the next control period
   on (the real loop's sample delay), which the discrete LQR design includes
   (:func:`firmware_py.tracking.delayed_lqi_gain`).

Configuration, state, inputs and outputs are numpy structured arrays (:mod:`firmware_py.records`):
numba compiles a record to a C struct, so ``p.k_i`` or ``s.pitch_rad`` costs what an indexed column
did, the on-disk cache works (``cache=True``), and Python reads the same memory by field name without
a copy. A jitclass cannot be cached on disk: every process (each SITL firmware) would compile the
kernel at start, seconds where loading it from the cache takes a fraction of one. A structref needs
hand-written boxing for each type and a compiled call for every field read from Python. Records need
neither.
"""
from __future__ import annotations

from typing import Mapping
from dataclasses import dataclass, field, replace

import numpy as np

from base.car import CarModel
from base.errors import ConfigError
from base.config import Scenario
from base.fleet import Calibration
from firmware_py import csi, estimator, observers
from firmware_py.csi import CsiDesign, design_csi
from firmware_py.estimator import EstimatorParams
from firmware_py.kernel import step_cars
from firmware_py.model import LinearModel, model_from_params
from firmware_py.observers import Neighbours, ObserverGains, RefInput
from firmware_py.records import CONFIG, INPUT, OUTPUT, STATE
from firmware_py.safety import FaultCause, Mode
from firmware_py.tracking import delayed_lqi_gain, delayed_placement_gain


INTEGRATE_WITHIN_M = 0.1


@dataclass(frozen=True)
class CoreConfig:
    """Everything the step needs that does not change while running.

    ``params`` is the kernel's view of it, a (1,) :data:`records.CONFIG` array made from these fields
    (``replace(cfg, dt_s=...)`` makes the configuration of another step length).
    """

    model: LinearModel
    K: np.ndarray
    k_i: float
    k_u: float
    integral_limit_m_s: float
    csi: CsiDesign
    est: EstimatorParams
    observer: str
    gains: ObserverGains
    offsets_m: np.ndarray
    torque_max_nm: float
    v_max_m_s: float
    a_max_m_s2: float
    j_max_m_s3: float
    shaper_wn_rad_s: float
    heading_kp_nm_rad: float
    heading_kd_nm_s_rad: float
    feedforward: bool
    fault_pitch_rad: float
    sensor_timeout_periods: int
    dt_s: float = 0.005
    params: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "offsets_m", np.ascontiguousarray(self.offsets_m, dtype=np.float64))
        object.__setattr__(self, "params", _params(self))


def make_config(scenario: Scenario, car: CarModel, robot_ids: list[str] | None = None,
                calibration: Calibration | None = None) -> CoreConfig:
    """Build the core's configuration for some of a scenario's cars.

    Parameters
    ----------
    scenario : base.config.Scenario
    car : base.car.CarModel
        The controller's knowledge of the car: its nominal parameters.
    robot_ids : list of str, optional
        The cars this core runs (default: all, in scenario order).
    calibration : base.fleet.Calibration, optional
        The car file's calibration (gyro bias, IMU mounting pitch, per-wheel radius); None is none.
    """
    sc = scenario
    ids = robot_ids or [r.id for r in sc.robots]
    by_id = {r.id: r for r in sc.robots}
    m = model_from_params(car)
    ctl = sc.controller
    dt = 1.0 / sc.rates.control_hz
    k_i = k_u = 0.0
    if ctl.method == "place":  # on the sampled loop with its command delay, like the LQR
        K, k_u = delayed_placement_gain(m.A, m.B, ctl.poles, dt)
    else:  # discrete LQR with the loop's one-sample command delay (and the integral when weighted)
        K, k_i, k_u = delayed_lqi_gain(m.A, m.B, ctl.q, ctl.integral_weight, ctl.r, dt)
    g = sc.gains
    lim = sc.limits
    return CoreConfig(
        model=m, K=K, k_i=k_i, k_u=k_u, integral_limit_m_s=ctl.integral_limit_m_s, csi=design_csi(m.D, m.G, g.csi_poles),
        est=calibrated(EstimatorParams(car.wheel_radius_m, car.track_width_m, car.counts_per_rev), calibration),
        observer=sc.observer,
        gains=ObserverGains.from_attrs(g, stop_decel_m_s2=0.5 * lim.a_max_m_s2),
        offsets_m=np.array([by_id[i].offset_m for i in ids]),
        torque_max_nm=car.torque_max_nm,
        v_max_m_s=lim.v_max_m_s, a_max_m_s2=lim.a_max_m_s2, j_max_m_s3=lim.j_max_m_s3, shaper_wn_rad_s=lim.shaper_wn_rad_s,
        heading_kp_nm_rad=ctl.heading_kp_nm_rad, heading_kd_nm_s_rad=ctl.heading_kd_nm_s_rad,
        feedforward=ctl.feedforward, fault_pitch_rad=lim.fault_pitch_rad,
        sensor_timeout_periods=lim.sensor_timeout_periods, dt_s=dt)


@dataclass(frozen=True)
class FleetConfig:
    """The configuration of a core that runs cars of different models: one :class:`CoreConfig` per car.

    ``params`` is the kernel's view: one :data:`records.CONFIG` row per car (N,), each made by that
    car's own configuration, so every field of the record is per car; when all the cars are designed
    alike it is the single row (1,) that a uniform fleet's :class:`CoreConfig` has.
    ``replace(fleet, dt_s=...)`` makes every car's configuration of another step length.
    """

    cars: tuple[CoreConfig, ...]
    dt_s: float = 0.005
    offsets_m: np.ndarray = field(init=False, repr=False, compare=False)
    params: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.cars:
            raise ConfigError("<core configuration>", "cars", "one configuration per car, at least one", 0)
        cars = tuple(c if c.dt_s == self.dt_s else replace(c, dt_s=self.dt_s) for c in self.cars)
        rows = np.concatenate([c.params for c in cars])
        uniform = all(np.array_equal(rows[n][1:], np.broadcast_to(rows[n][:1], rows[n][1:].shape))
                      for n in rows.dtype.names)  # field by field: padding bytes are not copied alike
        object.__setattr__(self, "cars", cars)
        object.__setattr__(self, "offsets_m", np.concatenate([c.offsets_m for c in cars]))
        object.__setattr__(self, "params", rows[:1].copy() if uniform else rows)


def make_fleet_config(scenario: Scenario, robot_ids: list[str] | None = None,
                      calibrations: Mapping[str, Calibration] | None = None) -> FleetConfig:
    """Build the configuration of a core that runs some of a scenario's cars, each designed on the car
    its own firmware knows (``scenario.car_of(id)``), as each SITL firmware designs its own.

    Parameters
    ----------
    scenario : base.config.Scenario
    robot_ids : list of str, optional
        The cars this core runs (default: all, in scenario order).
    calibrations : mapping of str to Calibration, optional
        Each car's car-file calibration, by robot id (none: uncalibrated).
    """
    ids = robot_ids or [r.id for r in scenario.robots]
    by_id = {r.id: r for r in scenario.robots}
    designs: dict[tuple[CarModel, Calibration | None], CoreConfig] = {}    # one per distinct car and calibration
    cars = []
    for i in ids:
        key = (scenario.car_of(i), (calibrations or {}).get(i))
        if key not in designs:
            designs[key] = make_config(scenario, key[0], [i], key[1])
        cars.append(replace(designs[key], offsets_m=np.array([by_id[i].offset_m])))
    return FleetConfig(tuple(cars), dt_s=cars[0].dt_s)


def calibrated(e: EstimatorParams, cal: Calibration | None) -> EstimatorParams:
    """The estimator's parameters with a car file's calibration (``dualbeacon car calibrate-*``) applied."""
    if cal is None:
        return e
    return replace(e, gyro_bias_rad_s=cal.gyro_bias_rad_s, pitch_offset_rad=cal.pitch_offset_rad,
                   wheel_radius_left_m=cal.wheel_radius_left_m, wheel_radius_right_m=cal.wheel_radius_right_m)


def _params(cfg: CoreConfig) -> np.ndarray:
    """The (1,) :data:`records.CONFIG` array of a configuration."""
    a = np.zeros(1, CONFIG)
    p, m = a[0], cfg.model
    p["dt_s"] = cfg.dt_s
    estimator.write_params(p, cfg.est)
    p["fault_pitch_rad"], p["sensor_timeout_periods"] = cfg.fault_pitch_rad, cfg.sensor_timeout_periods
    observers.write_params(p, cfg.observer, cfg.gains)
    p["v_max_m_s"], p["a_max_m_s2"], p["j_max_m_s3"] = cfg.v_max_m_s, cfg.a_max_m_s2, cfg.j_max_m_s3
    p["shaper_wn_rad_s"] = cfg.shaper_wn_rad_s
    csi.write_params(p, cfg.csi, cfg.dt_s)
    p["a2"], p["b1"], p["b2"] = m.a2, m.b1, m.b2
    p["K"], p["k_i"], p["k_u"], p["integral_limit_m_s"] = cfg.K, cfg.k_i, cfg.k_u, cfg.integral_limit_m_s
    p["integrate_within_m"], p["torque_max_nm"] = INTEGRATE_WITHIN_M, cfg.torque_max_nm
    p["heading_kp_nm_rad"], p["heading_kd_nm_s_rad"] = cfg.heading_kp_nm_rad, cfg.heading_kd_nm_s_rad
    p["feedforward"] = cfg.feedforward
    return a


class _Fields:
    """Named (N,) views of a structured array's fields: ``x.pitch_rad`` is ``x.a["pitch_rad"]``."""

    __slots__ = ("a",)

    def __init__(self, a: np.ndarray) -> None:
        self.a = a

    def __len__(self) -> int:
        return len(self.a)

    def __getattr__(self, name: str) -> np.ndarray:
        if name == "a":     # not set yet (copy, unpickle): no field lookup through it
            raise AttributeError(name)
        try:
            return self.a[name]
        except (ValueError, KeyError):
            raise AttributeError(f"{type(self).__name__} has no field {name!r}; "
                                 f"fields: {', '.join(self.a.dtype.names)}") from None


class CoreState(_Fields):
    """State of N cars' cores: a (N,) :data:`records.STATE` array ``a``; each field reads as an (N,)
    view (``state.mode``, ``state.x_m``, ``state.obs_x_m``, ``state.csi_w`` (N, 4), ...)."""


class CoreOutputs(_Fields):
    """One control period's outputs for N cars: a (N,) :data:`records.OUTPUT` array ``a``, read by field
    (``torque_left_nm``, ``enable``, ``mode``, ``desired`` (N, 4): x_d, v_d, psi_d, psi_dot_d, ...)."""


def init_state(x0_m: np.ndarray) -> CoreState:
    """Cores in STANDBY at known start positions x0_m (N,) [m]; the first encoder reading is the zero."""
    x0 = np.asarray(x0_m, dtype=float)
    a = np.zeros(len(x0), STATE)
    a["P00"], a["P11"] = 1e-2, 1e-3
    a["x_m"] = a["x0_m"] = a["obs_x_m"] = a["shp_x_m"] = x0
    a["mode"] = Mode.STANDBY
    return CoreState(a)


@dataclass(frozen=True)
class CoreInputs:
    """One control period's inputs for N cars.

    Attributes
    ----------
    gyro_pitch_rad_s, gyro_yaw_rad_s, accel_x_m_s2, accel_z_m_s2 : ndarray
        (N,) decoded IMU values [rad/s, m/s^2].
    enc_counts : ndarray
        (N, 2) decoded (wrapping) encoder counts.
    sensors_valid : ndarray
        (N,) bool: a complete, valid sensor set arrived this period.
    neighbours : Neighbours
        Beacons from step k-1 or earlier.
    reference : RefInput
    bus_off, driver_fault, arm, disarm : ndarray
        (N,) bool events.
    sensor_age_s : ndarray or None
        (N,) how long before the step's time the sensors were sampled [s]; None: 0 (lockstep, sim).
    stop, kill : ndarray or None
        (N,) bool: the remote's STOP and KILL this period (:mod:`firmware_py.safety`); None: none.
    """

    gyro_pitch_rad_s: np.ndarray
    gyro_yaw_rad_s: np.ndarray
    accel_x_m_s2: np.ndarray
    accel_z_m_s2: np.ndarray
    enc_counts: np.ndarray
    sensors_valid: np.ndarray
    neighbours: Neighbours
    reference: RefInput
    bus_off: np.ndarray
    driver_fault: np.ndarray
    arm: np.ndarray
    disarm: np.ndarray
    sensor_age_s: np.ndarray | None = None
    stop: np.ndarray | None = None
    kill: np.ndarray | None = None

    def packed(self) -> np.ndarray:
        """The (N,) :data:`records.INPUT` array the kernel reads."""
        a = np.empty(len(self.gyro_pitch_rad_s), INPUT)
        a["gyro_pitch_rad_s"], a["gyro_yaw_rad_s"] = self.gyro_pitch_rad_s, self.gyro_yaw_rad_s
        a["accel_x_m_s2"], a["accel_z_m_s2"] = self.accel_x_m_s2, self.accel_z_m_s2
        a["sensors_valid"], a["bus_off"], a["driver_fault"] = self.sensors_valid, self.bus_off, self.driver_fault
        a["arm"], a["disarm"] = self.arm, self.disarm
        a["stop"] = False if self.stop is None else self.stop
        a["kill"] = False if self.kill is None else self.kill
        r = self.reference
        a["ref_x_m"], a["ref_v_m_s"], a["ref_weight"] = r.x_m, r.v_m_s, r.weight
        a["sensor_age_s"] = 0.0 if self.sensor_age_s is None else self.sensor_age_s
        return a


def new_inputs(n: int) -> np.ndarray:
    """(N,) :data:`records.INPUT` for cars at rest: no events, gravity on the z accelerometer."""
    a = np.zeros(n, INPUT)
    a["accel_z_m_s2"] = 9.81
    return a


def step(cfg: CoreConfig | FleetConfig, s: CoreState, inp: CoreInputs, dt: float) -> tuple[CoreState, CoreOutputs]:
    """Advance N cars' control cores by one control period.

    Parameters
    ----------
    cfg : CoreConfig or FleetConfig
        One design for all the cars, or one per car.
    s : CoreState
    inp : CoreInputs
    dt : float
        Time since the previous step [s]: the control period, or a multiple of it after skipped
        cycles. The CSI is discretised for ``cfg.dt_s``; for another ``dt`` a configuration is made
        (pass one made for it, ``replace(cfg, dt_s=dt)``, to save that work every step).

    Returns
    -------
    (CoreState, CoreOutputs)
        New state and outputs; ``s`` is not modified.
    """
    nb = inp.neighbours
    fl = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
    return step_packed(cfg, s, inp.packed(), np.ascontiguousarray(inp.enc_counts, np.int64), fl(nb.x_m),
                       fl(nb.v_m_s), fl(nb.offset_m), fl(nb.weight), dt)


def step_packed(cfg: CoreConfig | FleetConfig, s: CoreState, inp: np.ndarray, enc: np.ndarray, nb_x: np.ndarray,
                nb_v: np.ndarray, nb_off: np.ndarray, nb_w: np.ndarray, dt: float) -> tuple[CoreState, CoreOutputs]:
    """:func:`step` on inputs already in the kernel's layout (the firmware fills these arrays in place).

    Parameters
    ----------
    inp : ndarray
        (N,) :data:`records.INPUT` (see :func:`new_inputs`).
    enc : ndarray
        (N, 2) int64 encoder counts.
    nb_x, nb_v, nb_off, nb_w : ndarray
        (N, M) float64 neighbour observer states [m, m/s], offsets [m] and weights (see :class:`Neighbours`).
    """
    if dt != cfg.dt_s:
        cfg = replace(cfg, dt_s=float(dt))
    if len(cfg.params) != 1 and len(cfg.params) != len(s.a):
        raise ConfigError("<core configuration>", "params", f"1 or {len(s.a)} CONFIG rows (one per car)",
                          len(cfg.params))
    a, o = step_cars(cfg.params, cfg.offsets_m, s.a, inp, enc, (nb_x, nb_v, nb_off, nb_w))
    return CoreState(a), CoreOutputs(o)


__all__ = ["CoreConfig", "FleetConfig", "make_fleet_config", "CoreState", "CoreInputs", "CoreOutputs", "make_config",
           "init_state", "new_inputs", "step", "step_packed", "Mode", "FaultCause", "Neighbours", "RefInput", "replace",
           "CONFIG", "STATE", "INPUT", "OUTPUT"]
