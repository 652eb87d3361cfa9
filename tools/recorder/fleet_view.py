"""The fleet as the recorder's 3D view draws it: each car's latest truth, beacon and telemetry."""
from __future__ import annotations

from typing import Any, Mapping

__all__ = ["FleetView"]


class FleetView:
    """The latest plant truth, beacon and telemetry of each car (not thread safe: one writer per source).

    Parameters
    ----------
    order : list of str, optional
        Robot order of the view and of ``/formation/gaps`` (cars first seen later go after it).
    offsets_m : mapping of str to float, optional
        Robot id -> formation offset, m (for ``error_<A>_<B>_m`` in ``/formation/gaps``).
    """

    def __init__(self, order: list[str] | None = None, offsets_m: Mapping[str, float] | None = None) -> None:
        self.order = list(order or [])
        self.offsets_m = dict(offsets_m or {})
        self.plant: dict[str, dict[str, Any]] = {}
        self.beacon: dict[str, dict[str, Any]] = {}
        self.telemetry: dict[str, dict[str, Any]] = {}

    def cars(self) -> list[dict[str, Any]]:
        """Each car to draw: plant truth when known, else its beacon and telemetry.

        Returns
        -------
        list of dict
            ``id``, ``x_m`` [m], ``pitch_rad``, ``yaw_rad`` [rad], ``fallen``, ``slot_x_m`` [m or None],
            in :attr:`order`; cars with neither truth nor beacon are left out.
        """
        ids = list(self.order)
        for src in (self.plant, self.beacon):
            ids += [r for r in src if r not in ids]
        out = []
        for r in ids:
            p, b, t = self.plant.get(r), self.beacon.get(r), self.telemetry.get(r, {})
            if p is not None:
                x, pitch, yaw, fallen = p.get("x_m"), p.get("pitch_rad"), p.get("yaw_rad", 0.0), p.get("fallen")
            elif b is not None:
                x, pitch, yaw, fallen = b.get("x_m"), t.get("est_pitch_rad", t.get("pitch_rad", 0.0)), 0.0, False
            else:
                continue
            out.append({"id": r, "x_m": x, "pitch_rad": pitch, "yaw_rad": yaw, "fallen": bool(fallen),
                        "slot_x_m": t.get("desired_x_m")})
        return out
