"""The paper's claims, measured on a run.

Works on plain arrays, so the same code measures a live ``sim`` run and any
``run.mcap`` (``dualbeacon report``). Formation error over a set of cars is the
largest pairwise error |(x_i - x_j) - (Delta_i - Delta_j)|, which equals
max(x - Delta) - min(x - Delta), so it costs O(N) for any fleet size.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from base.config import Scenario

PITCH_LIMIT_RAD = 0.35
SATURATION_LIMIT = 0.05


@dataclass(frozen=True)
class Claim:
    """One claim: what the paper says, what was measured, and whether it holds."""

    key: str
    paper: str
    measured: float
    limit: float | None
    unit: str
    ok: bool | None

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


@dataclass(frozen=True)
class Series:
    """A run's ground truth: t_s (T,), x_m / v_m_s / pitch_rad (T, N); per car fallen and saturation share."""

    t_s: np.ndarray
    x_m: np.ndarray
    v_m_s: np.ndarray
    pitch_rad: np.ndarray
    fallen: np.ndarray
    saturated_fraction: np.ndarray


def _window(t: np.ndarray, t0: float, t1: float) -> np.ndarray:
    sel = (t >= t0 - 1e-9) & (t <= t1 + 1e-9)
    if not sel.any():
        sel = np.zeros_like(t, dtype=bool)
        sel[int(np.argmin(np.abs(t - t1)))] = True
    return sel


def formation_error(x: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Largest pairwise formation error at each time, (T,) [m]."""
    rel = x - offsets[None, :]
    return rel.max(axis=1) - rel.min(axis=1)


def reference_windows(sc: Scenario, t_end: float) -> list[tuple[str, float, float, float]]:
    """(label, t0, t1, v_r) for the 1 s before every reference change after t = 1 s, and the last 1 s."""
    prof = list(sc.reference.velocity)
    out = []
    for i, (tc, _) in enumerate(prof):
        if tc > 1.0 and tc < t_end:
            out.append((f"before t={tc:g} s", tc - 1.0, tc, prof[i - 1][1] if i > 0 else 0.0))
    v_last = [v for tc, v in prof if tc <= t_end][-1] if any(tc <= t_end for tc, _ in prof) else 0.0
    out.append(("last 1 s", t_end - 1.0, t_end, v_last))
    return out


def evaluate(sc: Scenario, s: Series) -> list[Claim]:
    """Every claim of the paper that applies to this scenario's observer and graph."""
    off = np.array([r.offset_m for r in sc.robots])
    t = s.t_s
    t_end = float(t[-1]) + 1.0 / sc.rates.control_hz if len(t) else 0.0
    fe = formation_error(s.x_m, off)
    vspread = s.v_m_s.max(axis=1) - s.v_m_s.min(axis=1)
    claims: list[Claim] = []
    kind, directed = sc.observer, sc.topology.directed
    if kind == "position_sync":
        w = _window(t, t_end - 2.0, t_end)
        claims += [Claim("position_error_last_2s", "car B tracks car A's position; the position error converges to zero",
                         float(fe[w].max()), 0.01, "m", bool(fe[w].max() <= 0.01)),
                   Claim("speed_error_last_2s", "the speed error of the two cars converges to zero",
                         float(vspread[w].max()), 0.01, "m/s", bool(vspread[w].max() <= 0.01))]
    elif kind == "speed_sync":
        w = _window(t, t_end - 2.0, t_end)
        claims += [Claim("speed_error_last_2s", "car B tracks car A's speed; the speed error converges to zero",
                         float(vspread[w].max()), 0.01, "m/s", bool(vspread[w].max() <= 0.01)),
                   Claim("position_error_end", "the position error converges to zero",
                         float(fe[-1]), 0.02, "m", bool(fe[-1] <= 0.02))]
    else:
        windows = reference_windows(sc, t_end)
        if not directed:
            extra = [("at t=6 s", 6.0, 6.0, None)] if kind == "second_order" and t_end > 6.0 else []
            for label, t0, t1, vr in windows + extra:
                w = _window(t, t0, t1)
                claims.append(Claim(f"formation_error_{label.replace(' ', '_')}",
                                    "the cars hold the formation (B 2 m ahead of C, C 2 m ahead of A)",
                                    float(fe[w].max()), 0.05, "m", bool(fe[w].max() <= 0.05)))
                if vr is None:
                    vr = [v for tc, v in sc.reference.velocity if tc <= 6.0][-1]
                ve = float(np.abs(s.v_m_s[w] - vr).max())
                # at t = 6 s the paper claims the formation only; the speed is shown, not judged
                at6 = label == "at t=6 s"
                claims.append(Claim(f"speed_error_{label.replace(' ', '_')}",
                                    f"every speed converges to the reference ({vr:+g} m/s)"
                                    + (" (shown only: the paper claims the formation at 6 s)" if at6 else ""),
                                    ve, None if at6 else 0.02, "m/s", None if at6 else bool(ve <= 0.02)))
        else:
            label, t0, t1, vr = windows[-1]
            w = _window(t, t0, t1)
            ve = float(np.abs(s.v_m_s[w] - vr).max())
            claims.append(Claim("final_speed_error", "with a directed graph the speeds still converge "
                                f"to the reference ({vr:+g} m/s)", ve, 0.02, "m/s", bool(ve <= 0.02)))
        for label, t0, t1, _ in windows:
            w = _window(t, t0, t1)
            claims.append(Claim(f"formation_error_mean_{label.replace(' ', '_')}",
                                "formation error (for comparing graphs and observers)", float(fe[w].mean()), None,
                                "m", None))
    maxp = float(np.abs(s.pitch_rad).max()) if s.pitch_rad.size else 0.0
    claims.append(Claim("max_pitch", "the body inclination converges (no car tilts past 0.35 rad)", maxp,
                        PITCH_LIMIT_RAD, "rad", bool(maxp <= PITCH_LIMIT_RAD)))
    nf = int(np.sum(s.fallen))
    claims.append(Claim("fallen_cars", "no car falls", float(nf), 0.0, "cars", nf == 0))
    sat = float(np.max(s.saturated_fraction)) if s.saturated_fraction.size else 0.0
    claims.append(Claim("torque_saturated_share", "torque saturated at most 5 % of the time", sat, SATURATION_LIMIT,
                        "share", bool(sat <= SATURATION_LIMIT)))
    return claims


def compare(runs: dict[str, tuple[Scenario, Series]]) -> list[Claim]:
    """Claims that compare runs by scenario name (directed vs undirected, first vs second order)."""
    fe: dict[str, float] = {}
    for name, (sc, s) in runs.items():
        off = np.array([r.offset_m for r in sc.robots])
        t_end = float(s.t_s[-1]) + 1.0 / sc.rates.control_hz
        vals = [formation_error(s.x_m, off)[_window(s.t_s, t0, t1)].mean() for _, t0, t1, _ in
                reference_windows(sc, t_end)]
        fe[name] = float(np.mean(vals))
    out = []
    if "first_order_directed" in fe and "first_order_undirected" in fe:
        d, u = fe["first_order_directed"], fe["first_order_undirected"]
        out.append(Claim("first_order_directed_worse", "first order: the directed graph holds the formation worse "
                         "than the undirected one", d - u, 0.0, "m (directed - undirected)", bool(d > u)))
    if "second_order_directed" in fe and "first_order_directed" in fe:
        s2, s1 = fe["second_order_directed"], fe["first_order_directed"]
        out.append(Claim("second_order_directed_better", "with the directed graph, second order stays closer to "
                         "the formation than first order", s1 - s2, 0.0, "m (first - second)", bool(s2 < s1)))
    return out
