"""Builders for Foxglove's well-known messages, as plain dicts for JSON channels.

Every builder returns a dict that validates against Foxglove's own JSON Schema
(vendored from npm ``@foxglove/schemas``, see ``tools/foxglove_schemas/``);
``tests/test_foxglove.py`` checks this with :mod:`jsonschema`.

Geometry
--------
The track is the world ``x`` axis, ``z`` is up, frame ``world``. A car stands
on its wheel axle at ``(x_m, 0, WHEEL_RADIUS_M)``; its body is a box that
leans by ``pitch_rad`` about the axle (positive = leaning forward, towards
``+x``) and turns by ``yaw_rad`` about ``z``. Its formation slot is drawn as a
translucent upright ghost at ``slot_x_m``. Non-finite numbers (NaN from a
fallen or missing car) are drawn as 0 so messages stay schema-valid.
"""
from __future__ import annotations

import math
from typing import Any, Iterable, Mapping

__all__ = [
    "LOG_LEVELS",
    "UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL",
    "scene_update", "frame_transforms", "log_event", "timestamp", "quaternion",
    "WHEEL_RADIUS_M", "BODY_SIZE_M", "FLEET_FRAME",
]

#: foxglove.LogLevel values.
UNKNOWN, DEBUG, INFO, WARNING, ERROR, FATAL = 0, 1, 2, 3, 4, 5
LOG_LEVELS = {"UNKNOWN": UNKNOWN, "DEBUG": DEBUG, "INFO": INFO, "WARNING": WARNING, "WARN": WARNING,
              "ERROR": ERROR, "FATAL": FATAL}

#: Drawing dimensions, m (only for the picture, not the physics).
WHEEL_RADIUS_M = 0.065
WHEEL_WIDTH_M = 0.03
BODY_SIZE_M = (0.10, 0.16, 0.36)  # depth (x), width (y), height (z)

_PALETTE = [(0.12, 0.47, 0.71), (1.00, 0.50, 0.05), (0.17, 0.63, 0.17), (0.58, 0.40, 0.74),
            (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.50, 0.50, 0.50), (0.74, 0.74, 0.13)]
_RED = (0.84, 0.15, 0.16)
#: The frame at the fleet's centre that the layout's 3D panel follows (see :func:`frame_transforms`).
FLEET_FRAME = "fleet"


def _f(v: Any) -> float:
    x = _finite(v)
    return 0.0 if x is None else x


def _finite(v: Any) -> float | None:
    """``v`` as a finite float, or None."""
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def timestamp(t_ns: int) -> dict[str, int]:
    """A Foxglove ``time`` ``{sec, nsec}`` from ns (negative times clamp to 0)."""
    t = max(0, int(t_ns))
    return {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000}


def quaternion(yaw_rad: float = 0.0, pitch_rad: float = 0.0) -> dict[str, float]:
    """Rotation ``Rz(yaw) * Ry(pitch)`` as a Foxglove quaternion ``{x, y, z, w}``.

    Parameters
    ----------
    yaw_rad : float
        Heading about world ``z``, rad.
    pitch_rad : float
        Lean about the car's ``y`` (axle) axis, rad; positive tips ``+z`` towards ``+x``.
    """
    cz, sz = math.cos(_f(yaw_rad) / 2), math.sin(_f(yaw_rad) / 2)
    cy, sy = math.cos(_f(pitch_rad) / 2), math.sin(_f(pitch_rad) / 2)
    return {"x": -sz * sy, "y": cz * sy, "z": cy * sz, "w": cz * cy}


def _color(rgb: tuple[float, float, float], a: float = 1.0) -> dict[str, float]:
    return {"r": rgb[0], "g": rgb[1], "b": rgb[2], "a": a}


def _vec(x: float, y: float, z: float) -> dict[str, float]:
    return {"x": x, "y": y, "z": z}


def _pose(x: float, y: float, z: float, q: Mapping[str, float]) -> dict[str, Any]:
    return {"position": _vec(x, y, z), "orientation": dict(q)}


def _rot(yaw: float, pitch: float, v: tuple[float, float, float]) -> tuple[float, float, float]:
    """Apply Rz(yaw) Ry(pitch) to vector v."""
    x, y, z = v
    cp, sp = math.cos(pitch), math.sin(pitch)
    x, z = cp * x + sp * z, -sp * x + cp * z
    cy, sy = math.cos(yaw), math.sin(yaw)
    return cy * x - sy * y, sy * x + cy * y, z


def _entity(t_ns: int, eid: str, **prims: list[dict[str, Any]]) -> dict[str, Any]:
    ent: dict[str, Any] = {
        "timestamp": timestamp(t_ns), "frame_id": "world", "id": eid,
        "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False, "metadata": [],
    }
    for k in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        ent[k] = prims.get(k, [])
    return ent


def scene_update(t_ns: int, cars: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """A ``foxglove.SceneUpdate`` with every car and its formation slot.

    Parameters
    ----------
    t_ns : int
        Message time, ns.
    cars : iterable of mapping
        One per car: ``id`` (str), ``x_m`` (m), ``pitch_rad`` (rad),
        ``yaw_rad`` (rad, optional), ``slot_x_m`` (m, optional: no ghost when
        absent or None), ``fallen`` (bool, optional: drawn red).

    Returns
    -------
    dict
        Entities ``car_<id>`` (body cube, two wheel cylinders, id label) and
        ``slot_<id>`` (translucent ghost), all in frame ``world``.
    """
    entities = []
    dx, dy, dz = BODY_SIZE_M
    r = WHEEL_RADIUS_M
    for i, car in enumerate(cars):
        cid = str(car["id"])
        x = _f(car.get("x_m"))
        pitch = _f(car.get("pitch_rad"))
        yaw = _f(car.get("yaw_rad", 0.0))
        fallen = bool(car.get("fallen", False))
        rgb = _RED if fallen else _PALETTE[i % len(_PALETTE)]
        q = quaternion(yaw, pitch)
        ox, oy, oz = _rot(yaw, pitch, (0.0, 0.0, dz / 2))
        body = {"pose": _pose(x + ox, oy, r + oz, q), "size": _vec(dx, dy, dz), "color": _color(rgb)}
        wheel_q = _quat_mul(quaternion(yaw, 0.0), {"x": math.sin(math.pi / 4), "y": 0.0, "z": 0.0,
                                                   "w": math.cos(math.pi / 4)})  # cylinder axis z -> y
        wheels = []
        for side in (-1.0, 1.0):
            wx, wy, _ = _rot(yaw, 0.0, (0.0, side * (dy / 2 + WHEEL_WIDTH_M / 2), 0.0))
            wheels.append({"pose": _pose(x + wx, wy, r, wheel_q), "size": _vec(2 * r, 2 * r, WHEEL_WIDTH_M),
                           "bottom_scale": 1.0, "top_scale": 1.0, "color": _color((0.15, 0.15, 0.15))})
        label = {"pose": _pose(x, 0.0, r + dz + 0.12, quaternion()), "billboard": True, "font_size": 16.0,
                 "scale_invariant": True, "color": _color((1.0, 1.0, 1.0)),
                 "text": f"{cid} (fallen)" if fallen else cid}
        entities.append(_entity(t_ns, f"car_{cid}", cubes=[body], cylinders=wheels, texts=[label]))
        slot = car.get("slot_x_m")
        if slot is not None and math.isfinite(float(slot)):
            ghost = {"pose": _pose(float(slot), 0.0, r + dz / 2, quaternion()), "size": _vec(dx, dy, dz),
                     "color": _color(_PALETTE[i % len(_PALETTE)], 0.25)}
            entities.append(_entity(t_ns, f"slot_{cid}", cubes=[ghost]))
    return {"deletions": [], "entities": entities}


def _quat_mul(a: Mapping[str, float], b: Mapping[str, float]) -> dict[str, float]:
    ax, ay, az, aw = a["x"], a["y"], a["z"], a["w"]
    bx, by, bz, bw = b["x"], b["y"], b["z"], b["w"]
    return {"x": aw * bx + ax * bw + ay * bz - az * by,
            "y": aw * by - ax * bz + ay * bw + az * bx,
            "z": aw * bz + ax * by - ay * bx + az * bw,
            "w": aw * bw - ax * bx - ay * by - az * bz}


def frame_transforms(t_ns: int, cars: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """A ``foxglove.FrameTransforms``: ``world`` -> ``car_<id>`` for every car, and ``world`` -> ``fleet``.

    Parameters
    ----------
    t_ns : int
        Message time, ns.
    cars : iterable of mapping
        ``id``, ``x_m`` (m), ``pitch_rad`` (rad), ``yaw_rad`` (rad, optional).

    Returns
    -------
    dict
        A car frame's origin is its wheel axle centre, ``(x_m, 0, WHEEL_RADIUS_M)``,
        rotated by ``Rz(yaw) Ry(pitch)``. ``fleet`` (last) is unrotated, at the mean
        ``x_m`` of the cars with a finite position (0 when none): the 3D panel of
        ``docs/foxglove_layout.json`` follows it, so the whole fleet stays in view.
    """
    ts = timestamp(t_ns)
    cars = list(cars)
    transforms = [
        {"timestamp": ts, "parent_frame_id": "world", "child_frame_id": f"car_{car['id']}",
         "translation": _vec(_f(car.get("x_m")), 0.0, WHEEL_RADIUS_M),
         "rotation": quaternion(car.get("yaw_rad", 0.0), car.get("pitch_rad", 0.0))}
        for car in cars
    ]
    xs = [x for x in (_finite(c.get("x_m")) for c in cars) if x is not None]
    transforms.append({"timestamp": ts, "parent_frame_id": "world", "child_frame_id": FLEET_FRAME,
                       "translation": _vec(sum(xs) / len(xs) if xs else 0.0, 0.0, 0.0),
                       "rotation": quaternion()})
    return {"transforms": transforms}


def log_event(t_ns: int, level: int | str, message: str, name: str, file: str = "", line: int = 0) -> dict[str, Any]:
    """A ``foxglove.Log`` message.

    Parameters
    ----------
    t_ns : int
        Event time, ns.
    level : int or str
        0..5 (UNKNOWN, DEBUG, INFO, WARNING, ERROR, FATAL) or one of those names.
    message : str
        The text.
    name : str
        Who says it, e.g. ``robot/B`` or ``recorder``.
    file, line : str, int, optional
        Source location (Foxglove requires both; default ``""`` and 0).
    """
    lvl = LOG_LEVELS.get(level.upper(), UNKNOWN) if isinstance(level, str) else int(level)
    if not 0 <= lvl <= 5:
        lvl = UNKNOWN
    return {"timestamp": timestamp(t_ns), "level": lvl, "message": str(message), "name": str(name),
            "file": str(file), "line": max(0, int(line))}


# --------------------------------------------------------------------------- layout
def fleet_layout(cars: Iterable[str] = ("A", "B", "C")) -> str:
    """The Foxglove layout of ``docs/foxglove_layout.json``, built with foxglove-sdk's layout API.

    3D view of the fleet (``/viz/scene`` + ``/tf``, following the ``fleet`` frame) with
    the ``/events`` log under it; plots of formation gaps and gap errors
    (``/formation/gaps``), speeds, pitch and wheel torques (``/plant/<id>/state``)
    and the firmware modes (``/robot/<id>/telemetry.mode``).

    Parameters
    ----------
    cars : iterable of str
        Robot ids, in formation order.

    Returns
    -------
    str
        The layout JSON.

    Raises
    ------
    ImportError
        Without ``foxglove-sdk`` (``pip install -e '.[live]'``).
    """
    import foxglove.layouts as fl

    ids = list(cars)
    pairs = list(zip(ids, ids[1:]))

    def plot(title: str, series: list[tuple[str, str]], ylabel: str) -> Any:
        return fl.PlotPanel(title=title, config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=v, label=lab, enabled=True, timestamp_method="receiveTime")
                   for v, lab in series],
            show_legend=True, legend_display="floating", show_x_axis_labels=True, show_y_axis_labels=True,
            is_synced=True, x_axis_val="timestamp", y_axis_label=ylabel))

    gaps = plot("formation gaps [m]", [(f"/formation/gaps.gap_{a}_{b}_m", f"x{a} - x{b}") for a, b in pairs]
                + [(f"/formation/gaps.error_{a}_{b}_m", f"error {a}-{b}") for a, b in pairs], "m")
    speeds = plot("speed [m/s]", [(f"/plant/{c}/state.v_m_s", c) for c in ids], "m/s")
    pitch = plot("pitch [rad]", [(f"/plant/{c}/state.pitch_rad", c) for c in ids], "rad")
    torque = plot("wheel torque [N m]", [(f"/plant/{c}/state.torque_left_nm", f"{c} left") for c in ids]
                  + [(f"/plant/{c}/state.torque_right_nm", f"{c} right") for c in ids], "N m")
    modes = fl.StateTransitionsPanel(title="firmware mode", config=fl.StateTransitionsConfig(
        paths=[fl.StateTransitionsSeries(value=f"/robot/{c}/telemetry.mode", label=c, timestamp_method="receiveTime")
               for c in ids], is_synced=True))
    # Side view along +y (x to the right), following the fleet's centre frame; frame labels off
    # (each car carries its own id label).
    three_d = fl.ThreeDeePanel(title="fleet", config=fl.ThreeDeeConfig(
        follow_tf=FLEET_FRAME, follow_mode="follow-position",
        camera_state=fl.ThreeDeeCameraState(distance=5.0, perspective=True, phi=70.0, theta_offset=0.0,
                                            target_offset=(0.0, 0.0, 0.0), fovy=45.0, near=0.01, far=5000.0),
        scene=fl.BaseRendererSceneSettings(transforms=fl.BaseRendererTransforms(show_label=False)),
        # no axes or parent lines for world and fleet (the lines from world's origin look like a track)
        transforms={f"frame:{f}": fl.BaseRendererLayerSettingsTransform(visible=False) for f in ("world", FLEET_FRAME)},
        topics={"/viz/scene": fl.BaseRendererSceneUpdateTopicSettings(visible=True)}))
    log_panel = fl.LogPanel(title="events", config=fl.LogConfig(topic_to_render="/events", min_log_level=1))
    col = lambda *items: fl.SplitContainer(direction="column",  # noqa: E731
                                           items=[fl.SplitItem(proportion=p, content=c) for p, c in items])
    layout = fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=1.2, content=col((2.0, three_d), (1.0, log_panel))),
        fl.SplitItem(proportion=1.0, content=col((1.0, gaps), (1.0, speeds), (1.0, pitch), (1.0, torque),
                                                 (1.2, modes))),
    ]))
    return layout.to_json()


# --------------------------------------------------------------------------- live view
_LOOPBACK = ("127.", "localhost", "::1")


class LiveView:
    """A Foxglove WebSocket server (``foxglove-sdk``) that publishes the same messages as the log.

    Open Foxglove, **Open connection**, ``ws://127.0.0.1:<port>``. Channels are
    JSON with the same schema names and schema text as the MCAP file.

    Parameters
    ----------
    port : int, optional
        TCP port (0 picks a free one; see :attr:`port`).
    host : str, optional
        Bind address; only loopback is accepted (the project never leaves it).
    name : str, optional
        Server name shown in Foxglove.

    Raises
    ------
    base.errors.ConfigError
        For a non-loopback host.
    ImportError
        Without ``foxglove-sdk`` (``pip install -e '.[live]'``).
    """

    def __init__(self, port: int = 8765, host: str = "127.0.0.1", name: str = "dualbeacon") -> None:
        from base.errors import ConfigError

        if not host.startswith(_LOOPBACK):
            raise ConfigError("--foxglove-ws", "host", "a loopback address (127.0.0.1, localhost, ::1)", host)
        import foxglove
        from foxglove import Channel, Context, Schema

        self._Channel, self._Schema = Channel, Schema
        self._ctx = Context()
        self._server = foxglove.start_server(name=name, host=host, port=port, context=self._ctx)
        self._channels: dict[str, Any] = {}
        self.host = host

    @property
    def port(self) -> int:
        """The port the server listens on."""
        return int(self._server.port)

    def add_channel(self, topic: str, schema_name: str, json_schema: Any) -> None:
        """Advertise a JSON channel (idempotent per topic)."""
        if topic in self._channels:
            return
        import json as _json

        data = json_schema if isinstance(json_schema, bytes) else (
            json_schema.encode() if isinstance(json_schema, str) else _json.dumps(json_schema).encode())
        self._channels[topic] = self._Channel(topic, schema=self._Schema(name=schema_name, encoding="jsonschema",
                                                                          data=data),
                                              message_encoding="json", context=self._ctx)

    def publish(self, topic: str, log_time_ns: int, data: bytes) -> None:
        """Send one encoded JSON message on a channel added before (others are ignored)."""
        ch = self._channels.get(topic)
        if ch is not None:
            ch.log(data, log_time=int(log_time_ns))

    def close(self) -> None:
        """Stop the server. Safe to call twice."""
        if self._server is not None:
            self._server.stop()
            self._server = None


if __name__ == "__main__":
    import json as _json
    import sys as _sys

    _args = _sys.argv[1:]
    if _args[:1] == ["layout"]:
        _studio1 = "--studio1" in _args
        _ids = [a for a in _args[1:] if a != "--studio1"] or ["A", "B", "C"]
        _layout = _json.loads(fleet_layout(_ids))
        if _studio1:
            from tools.layout_studio1 import studio1_layout
            _layout = studio1_layout(_layout)
        print(_json.dumps(_layout, indent=2))
    else:
        print("usage: python -m tools.foxglove layout [--studio1] [ID ...]  > docs/foxglove_layout.json\n"
              "       (--studio1: the format of Foxglove Studio 1.x and Lichtblick)", file=_sys.stderr)
        _sys.exit(2)
