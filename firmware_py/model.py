"""The controller's view of one car: the linearised two-wheeled inverted pendulum.

State X = (x, x_dot, psi, psi_dot) [m, m/s, rad, rad/s]; input u = total wheel
torque [N m]. psi > 0 leans the body forward (+x); u > 0 drives the wheels forward
and, by reaction, pitches the body back. See ``docs/paper.md`` for the derivation.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from base.car import CarModel


@dataclass(frozen=True)
class LinearModel:
    """Linearised model and its internal dynamics (paper eq. 3-4).

    Attributes
    ----------
    A, B : ndarray
        ``X_dot = A X + B u``; shapes (4, 4) and (4, 1).
    D, G : ndarray
        Internal dynamics ``eta_dot = D eta + G xi`` with ``eta = (psi, b2 x_dot - b1 psi_dot)``,
        ``xi = (x, x_dot)``; shapes (2, 2).
    a1, b1, a2, b2 : float
        ``x_ddot = a1 psi + b1 u`` [m/s^2/rad, m/s^2/(N m)], ``psi_ddot = a2 psi + b2 u``.
    zero_dynamics_pole_rad_s : float
        The positive zero-dynamics pole sqrt(d / (c + b r)) [rad/s].
    """

    A: np.ndarray
    B: np.ndarray
    D: np.ndarray
    G: np.ndarray
    a1: float
    b1: float
    a2: float
    b2: float
    zero_dynamics_pole_rad_s: float

    @property
    def non_minimum_phase(self) -> bool:
        """True when the internal dynamics (output y = x) have a pole in the right half-plane."""
        return bool(np.max(np.linalg.eigvals(self.D).real) > 0)


def linear_model(body_mass_kg: float, wheel_mass_kg: float, wheel_radius_m: float, wheel_inertia_kg_m2: float,
                 com_height_m: float, body_inertia_kg_m2: float, gravity_m_s2: float = 9.81) -> LinearModel:
    """Linearise the car about upright.

    Parameters
    ----------
    body_mass_kg : float
        Body mass M [kg].
    wheel_mass_kg : float
        Mass of one wheel m_w [kg].
    wheel_radius_m : float
        Wheel radius r [m].
    wheel_inertia_kg_m2 : float
        Inertia of one wheel about its axle I_w [kg m^2].
    com_height_m : float
        Body COM above the axle l [m].
    body_inertia_kg_m2 : float
        Body pitch inertia about its COM I_b [kg m^2].
    gravity_m_s2 : float
        g [m/s^2].

    Returns
    -------
    LinearModel
    """
    r, l, M = wheel_radius_m, com_height_m, body_mass_kg
    a = M + 2 * wheel_mass_kg + 2 * wheel_inertia_kg_m2 / r**2
    b = M * l
    c = body_inertia_kg_m2 + M * l**2
    d = M * gravity_m_s2 * l
    det = a * c - b**2
    a1, b1 = -b * d / det, (c / r + b) / det
    a2, b2 = a * d / det, -(a + b / r) / det
    A = np.array([[0, 1, 0, 0], [0, 0, a1, 0], [0, 0, 0, 1], [0, 0, a2, 0]], dtype=float)
    B = np.array([[0], [b1], [0], [b2]], dtype=float)
    D = np.array([[0, -1 / b1], [b2 * a1 - b1 * a2, 0]], dtype=float)
    G = np.array([[0, b2 / b1], [0, 0]], dtype=float)
    return LinearModel(A, B, D, G, a1, b1, a2, b2, float(np.sqrt(d / (c + b * r))))


def model_from_params(p: CarModel) -> LinearModel:
    """:func:`linear_model` from a car's nominal parameters."""
    return linear_model(p.body_mass_kg, p.wheel_mass_kg, p.wheel_radius_m, p.wheel_inertia_kg_m2,
                        p.com_height_m, p.body_inertia_kg_m2, p.gravity_m_s2)
