"""In-process simulation speed: ours against ``scipy.integrate.solve_ivp`` on the same closed loop.

Figures (all measured in this run; see docs/benchmarks.md):

- ``sim 3 cars 40 s``: ``tools.simulate.run_simulation(sc, record=False)`` of
  ``scenarios/paper/first_order_undirected.yaml`` (noise on), as a multiple of real time;
  best of 3 after a 2 s warm-up run that loads the numba cache.
- ``sim 3 mixed cars 40 s``: the same with three different cars, each designed on its own (the
  kernel reads one CONFIG row per car), against the 3-car figure above.
- ``ours vs solve_ivp``: the same closed loop, noise off (``noise: false``), timed once
  with our plant (fixed-step RK4 at 1 kHz, numba) and once with the plant's ``advance``
  replaced by ``solve_ivp`` over each 5 ms control interval. Everything else is the same
  code: ``run_simulation`` itself runs, with ``tools.simulate.Plant`` swapped for a subclass
  in this process only, so the controller, the DBC quantisation, the zero-order hold at
  200 Hz and the one-sample command delay are identical. The solve_ivp right-hand side
  calls the plant's own numba-compiled derivative (``sim_plant.physics._deriv`` ->
  ``_accels``) once per car per evaluation; the motor lag is integrated as two more ODE
  states (our RK4 uses its exact solution).
- "the same accuracy": along one reference closed-loop trajectory (RK4 at 64 kHz), every
  5 ms interval is also integrated from the same start state and command by (a) our RK4
  at 1 kHz and (b) solve_ivp at a given tolerance; the max per-interval state error
  against the 64 kHz result is each method's error. The tolerance of the timed solve_ivp
  run is the loosest on a ladder whose error is <= our RK4's (checked on the first 2 s; the
  errors over the full timed run are printed too, as are the closed-loop trajectory errors).
- ``sim N cars 10 s`` for a generated ring of 100 and 1000 cars, x real time, and the cost
  per car-second relative to the 3-car run.
"""
from __future__ import annotations

import copy
import math
import pathlib
import sys
import time

import numpy as np
import yaml

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from scipy.integrate import solve_ivp  # noqa: E402

from sim_plant import physics  # noqa: E402
from sim_plant.plant import Plant  # noqa: E402
from tools import simulate  # noqa: E402
from tools.bench import Figure  # noqa: E402
from base.config import parse_scenario  # noqa: E402

SCENARIO = ROOT / "scenarios" / "paper" / "first_order_undirected.yaml"
REF_PLANT_HZ = 64_000.0          # reference: RK4 with 64x finer steps (320 per 5 ms interval)
CALIB_S = 2.0                    # tolerance calibration window
LADDER = [("RK45", r) for r in (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8)] + [("DOP853", r) for r in (1e-2, 1e-3, 1e-4, 1e-5, 1e-6)]


#: first_order_undirected's robots, each with its own car (mass, COM height, wheel radius, torque limit)
MIXED_ROBOTS = [
    {"id": "A", "offset": 0.0, "x0": 0.0},
    {"id": "B", "offset": 4.0, "x0": 0.5, "car": {"body_mass_kg": 1.15, "com_height_m": 0.085,
                                                   "wheel_radius_m": 0.0345, "motor": {"torque_max_nm": 0.35}}},
    {"id": "C", "offset": 2.0, "x0": 1.0, "car": {"body_mass_kg": 0.70, "com_height_m": 0.060,
                                                   "wheel_radius_m": 0.0320, "motor": {"torque_max_nm": 0.50}}},
]


def _doc() -> dict:
    return yaml.safe_load(SCENARIO.read_text())


def _scenario(**changes: object):
    d = _doc()
    for k, v in changes.items():
        if k == "plant_hz":
            d.setdefault("rates", {})["plant_hz"] = v
        else:
            d[k] = v
    return parse_scenario(d, str(SCENARIO))


CPU_S: dict[int, float] = {}   # id(scenario) -> best CPU time of the timed runs


def _timed(sc) -> float:
    """Wall time of one run (the CPU time of the best run is kept in CPU_S)."""
    c0, t0 = time.process_time(), time.perf_counter()
    res = simulate.run_simulation(sc, record=False)
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    assert not res["fallen"].any(), "a car fell in the bench run"
    CPU_S[id(sc)] = min(CPU_S.get(id(sc), math.inf), dc)
    return dt


# ---------------------------------------------------------------- solve_ivp plant
def _rhs_factory(pp: np.ndarray, n: int):
    """The plant's derivative of every car for solve_ivp; ``pp`` holds a parameter row per car."""
    deriv = physics._deriv

    def rhs(_t: float, y: np.ndarray, tl: np.ndarray, tr: np.ndarray) -> np.ndarray:
        s = y.reshape(n, physics.NSTATE)
        out = np.empty_like(s)
        for i in range(n):
            deriv(s[i], tl[i], tr[i], pp[i], out[i])
        return out.reshape(-1)

    return rhs


def _targets(pp: np.ndarray, cmd_l: np.ndarray, cmd_r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    tmax = pp[:, physics.P_TMAX]   # as rk4_advance, per car: gain mismatch, then the torque limit
    return (np.clip(cmd_l * pp[:, physics.P_GL], -tmax, tmax), np.clip(cmd_r * pp[:, physics.P_GR], -tmax, tmax))


def _ivp_interval(rhs, state: np.ndarray, tl: np.ndarray, tr: np.ndarray, T: float, method: str,
                  rtol: float) -> tuple[np.ndarray, int]:
    sol = solve_ivp(rhs, (0.0, T), state.reshape(-1), method=method, rtol=rtol, atol=rtol * 1e-2,
                    args=(tl, tr), t_eval=None, dense_output=False)
    assert sol.success, sol.message
    return sol.y[:, -1].reshape(state.shape), sol.nfev


class IvpPlant(Plant):
    """The plant with :meth:`advance` done by solve_ivp over the control interval (noise-free runs only)."""

    method = "RK45"
    rtol = 1e-6

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self._rhs = _rhs_factory(self.pp, self.n)
        self.nfev = 0

    def advance(self, torque_left_nm: np.ndarray, torque_right_nm: np.ndarray) -> None:
        tl, tr = _targets(self.pp, np.asarray(torque_left_nm, float), np.asarray(torque_right_nm, float))
        T = self.nsub * self.dt_plant
        new, nfev = _ivp_interval(self._rhs, self.state, tl, tr, T, self.method, self.rtol)
        self.nfev += nfev
        self.state[:] = new
        if (np.abs(self.state[:, 2]) > self.pp[:, physics.P_FALL]).any():
            raise RuntimeError("a car fell in the solve_ivp run (not modelled here)")
        self.steps += 1


class RefPlant(Plant):
    """Reference plant (fine RK4) that, at every interval, also integrates the same start state and
    command with our 1 kHz RK4 and with each solve_ivp setting, and keeps each one's error."""

    settings: list[tuple[str, float]] = []
    t_end_s = math.inf

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self._rhs = _rhs_factory(self.pp, self.n)
        self.err_rk4 = 0.0
        self.err_ivp = {s: 0.0 for s in self.settings}
        self.nfev = {s: 0 for s in self.settings}
        self.intervals = 0

    def advance(self, torque_left_nm: np.ndarray, torque_right_nm: np.ndarray) -> None:
        cl = np.ascontiguousarray(torque_left_nm, dtype=np.float64)
        cr = np.ascontiguousarray(torque_right_nm, dtype=np.float64)
        start = self.state.copy()
        super().advance(cl, cr)
        if self.t_s > self.t_end_s + 1e-9:
            return
        T = self.nsub * self.dt_plant
        ours = start.copy()
        physics.rk4_advance(ours, np.zeros(self.n, dtype=np.bool_), cl, cr, self.pp, T / round(T * 1000.0),
                            int(round(T * 1000.0)))
        self.err_rk4 = max(self.err_rk4, float(np.abs(ours - self.state).max()))
        tl, tr = _targets(self.pp, cl, cr)
        for s in self.settings:
            y, nfev = _ivp_interval(self._rhs, start, tl, tr, T, *s)
            self.err_ivp[s] = max(self.err_ivp[s], float(np.abs(y - self.state).max()))
            self.nfev[s] += nfev
        self.intervals += 1


def _with_plant(cls, sc, record: bool = True):
    saved = simulate.Plant
    simulate.Plant = cls
    try:
        return simulate.run_simulation(sc, record=record)
    finally:
        simulate.Plant = saved


def _ring(n: int, duration_s: float = 10.0):
    ids = [f"R{i}" for i in range(n)]
    spacing = 0.5
    doc = {
        "name": f"ring_{n}", "duration": duration_s, "seed": 1,
        "rates": {"control_hz": 200, "plant_hz": 1000, "beacon_hz": 50},
        "observer": "first_order", "gains": {"k": 1.0, "k_bx": 1.0, "k_bv": 1.0},
        "topology": {"directed": False, "edges": [[ids[i], ids[(i + 1) % n]] for i in range(n)],
                     "reference_to": ids},
        "robots": [{"id": r, "offset": -spacing * i, "x0": spacing * i + 0.05 * ((i * 7) % 3)}
                   for i, r in enumerate(ids)],
        "reference": {"x0": 0.05, "velocity": [[0.0, 0.5], [5.0, -0.5]]},
    }
    return parse_scenario(doc, f"<bench ring {n}>")


def run() -> list[Figure]:
    figs: list[Figure] = []
    # ---- 1. the headline: 3 cars, 40 s, noise on
    sc = _scenario()
    simulate.run_simulation(sc.with_overrides(2.0), record=False)   # warm-up: numba cache, imports
    best3 = min(_timed(sc) for _ in range(3))
    xrt3 = sc.duration_s / best3
    figs.append(Figure("sim 3 cars 40 s (first_order_undirected, noise on, best of 3)", xrt3, "x real time",
                       target=">= 50", ok=xrt3 >= 50))
    figs.append(Figure("  same, by process CPU time (what a free core would give)", sc.duration_s / CPU_S[id(sc)],
                       "x real time", "wall-clock figure above", xrt3))
    # ---- 1b. the same fleet of three different cars: one CONFIG row per car in the kernel
    msc = _scenario(robots=MIXED_ROBOTS)
    best_m = min(_timed(msc) for _ in range(3))
    figs.append(Figure("sim 3 mixed cars 40 s (a CONFIG row per car, best of 3)", msc.duration_s / best_m,
                       "x real time", "3 alike (above)", xrt3, "ratio >= 0.85", best_m <= best3 / 0.85))

    # ---- 2. accuracy calibration on a noise-free closed loop
    sc_nf = _scenario(noise=False)
    RefPlant.settings, RefPlant.t_end_s = LADDER, CALIB_S
    ref_sc = _scenario(noise=False, plant_hz=REF_PLANT_HZ, duration=CALIB_S)
    # the plant instance is not returned by run_simulation: capture it via a subclass
    captured: list[RefPlant] = []

    class _Cap(RefPlant):
        def __init__(self, *a, **kw) -> None:
            super().__init__(*a, **kw)
            captured.append(self)

    _with_plant(_Cap, ref_sc, record=False)
    calib = captured[-1]
    err_rk4_cal = calib.err_rk4
    ok_settings = [s for s in LADDER if calib.err_ivp[s] <= err_rk4_cal]
    # loosest tolerance meeting our error; of RK45 / DOP853 the one with fewer evaluations per interval
    choice = None
    for m in ("RK45", "DOP853"):
        cands = [s for s in ok_settings if s[0] == m]
        if cands:
            s = max(cands, key=lambda s: s[1])
            if choice is None or calib.nfev[s] < calib.nfev[choice]:
                choice = s
    if choice is None:
        choice = min(LADDER, key=lambda s: calib.err_ivp[s])
    method, rtol = choice

    # ---- 3. timed: ours vs solve_ivp, same noise-free closed loop, 40 s
    simulate.run_simulation(sc_nf.with_overrides(2.0), record=False)
    ours_nf = min(_timed(sc_nf) for _ in range(3))
    IvpPlant.method, IvpPlant.rtol = method, rtol
    ivp_caps: list[IvpPlant] = []

    class _IvpCap(IvpPlant):
        def __init__(self, *a, **kw) -> None:
            super().__init__(*a, **kw)
            ivp_caps.append(self)

    c0, t0 = time.process_time(), time.perf_counter()
    res_ivp = _with_plant(_IvpCap, sc_nf, record=True)
    ivp_s, ivp_cpu = time.perf_counter() - t0, time.process_time() - c0
    nfev_per_interval = ivp_caps[-1].nfev / max(ivp_caps[-1].steps, 1)

    # errors over the whole 40 s run, per interval, for the chosen setting (and the closed-loop trajectories)
    captured.clear()
    RefPlant.settings, RefPlant.t_end_s = [choice], math.inf
    ref_full = _with_plant(_Cap, _scenario(noise=False, plant_hz=REF_PLANT_HZ), record=True)
    full = captured[-1]
    ours_traj = simulate.run_simulation(sc_nf, record=True)
    traj_err_ours = float(np.abs(ours_traj["x_m"] - ref_full["x_m"]).max())
    traj_err_ivp = float(np.abs(res_ivp["x_m"] - ref_full["x_m"]).max())
    pitch_err_ours = float(np.abs(ours_traj["pitch_rad"] - ref_full["pitch_rad"]).max())
    pitch_err_ivp = float(np.abs(res_ivp["pitch_rad"] - ref_full["pitch_rad"]).max())

    xrt_ours, xrt_ivp = sc_nf.duration_s / ours_nf, sc_nf.duration_s / ivp_s
    figs.append(Figure(f"sim 3 cars 40 s noise-free, ours (RK4 1 kHz, best of 3)", xrt_ours, "x real time",
                       f"solve_ivp {method} rtol={rtol:g} atol={rtol * 1e-2:g} per 5 ms (1 run)", xrt_ivp,
                       "ratio >= 5", xrt_ours / xrt_ivp >= 5))
    figs.append(Figure("  same, by process CPU time: ours", sc_nf.duration_s / CPU_S[id(sc_nf)], "x real time",
                       f"solve_ivp {method} rtol={rtol:g}", sc_nf.duration_s / ivp_cpu, "ratio >= 5",
                       ivp_cpu / CPU_S[id(sc_nf)] >= 5))
    figs.append(Figure("max per-interval state error vs 64 kHz RK4: ours RK4 1 kHz (40 s)", full.err_rk4, "state units",
                       f"solve_ivp {method} rtol={rtol:g} (40 s)", full.err_ivp[choice]))
    figs.append(Figure(f"  same, calibration window {CALIB_S:g} s: ours", err_rk4_cal, "state units",
                       f"solve_ivp {method} rtol={rtol:g}", calib.err_ivp[choice]))
    looser = [s for s in LADDER if s[0] == method and s[1] > rtol]
    if looser:
        lo = min(looser, key=lambda s: s[1])
        figs.append(Figure(f"  next looser solve_ivp {method} rtol={lo[1]:g}: error (calib)", calib.err_ivp[lo],
                           "state units", "ours RK4 1 kHz", err_rk4_cal))
    figs.append(Figure("solve_ivp RHS evaluations per 5 ms interval (3 cars)", nfev_per_interval, "evals",
                       "ours: RK4 stages per interval", 20.0))
    figs.append(Figure("closed-loop max |x - x_ref| over 40 s: ours", traj_err_ours, "m",
                       f"solve_ivp {method} rtol={rtol:g}", traj_err_ivp))
    figs.append(Figure("closed-loop max |pitch - pitch_ref| over 40 s: ours", pitch_err_ours, "rad",
                       f"solve_ivp {method} rtol={rtol:g}", pitch_err_ivp))

    # ---- 4. fleets
    per3 = best3 / (3 * sc.duration_s)
    per3_cpu = CPU_S[id(sc)] / (3 * sc.duration_s)
    for n in (100, 1000):
        rsc = _ring(n)
        CPU_S.pop(id(rsc), None)
        simulate.run_simulation(rsc.with_overrides(0.5), record=False)
        reps = 3 if n <= 100 else 1
        wall = min(_timed(rsc) for _ in range(reps))
        xrt = rsc.duration_s / wall
        per = wall / (n * rsc.duration_s)
        per_cpu = CPU_S[id(rsc)] / (n * rsc.duration_s)
        figs.append(Figure(f"sim {n} cars 10 s (ring, first_order, {'best of 3' if reps > 1 else '1 run'})", xrt,
                           "x real time", "same, by process CPU time", rsc.duration_s / CPU_S[id(rsc)]))
        figs.append(Figure(f"  cost per car-second, {n} cars", per * 1e6, "us wall/car-s",
                           "3 cars (40 s run above)", per3 * 1e6, f"ratio << 1 (N cars << N x 1 car)", per < per3))
        figs.append(Figure(f"  CPU per car-second, {n} cars", per_cpu * 1e6, "us CPU/car-s",
                           "3 cars (40 s run above)", per3_cpu * 1e6, "ratio << 1", per_cpu < 0.5 * per3_cpu))
    return figs


if __name__ == "__main__":
    from tools.bench import print_table

    print_table(run())
