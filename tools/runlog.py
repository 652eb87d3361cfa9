"""The run log: what ``sim`` writes into ``run.mcap``, and reading any ``run.mcap`` back.

Topics written here (the SITL recorder writes the same ones, and more):

- ``/plant/<id>/state``: ground truth at control rate (``dualbeacon.PlantState``);
- ``/robot/<id>/telemetry``: observer, CSI, desired state, torque, mode at telemetry rate;
- ``/formation/gaps``: x_A - x_B and its error for consecutive cars in scenario order (as the recorder);
- ``/viz/scene`` and ``/tf``: ``foxglove.SceneUpdate`` / ``foxglove.FrameTransforms`` at 20 Hz;
- ``/events``: ``foxglove.Log`` on every mode change and fall;
- metadata ``scenario``: the scenario file's text and the overrides, so a log explains itself.

In ``sim`` the log time is simulated time; in SITL it is the recorder's receive time. Either way
every message's ``timestamp_s`` is the plant's (simulated) time, and the reader uses that.
"""
from __future__ import annotations

import pathlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import yaml
from mcap.reader import make_reader

from firmware_py.safety import FaultCause, Mode
from tools import foxglove
from tools.claims import Series
from base.errors import LogError
from tools.mcaplog import McapLog
from tools.schemas import formation_gaps, formation_gaps_message
from base.config import Scenario, parse_scenario

SCENE_HZ = 20.0


def scenario_metadata(sc: Scenario) -> dict[str, str]:
    """MCAP metadata that lets a log be reported on without its scenario file."""
    try:
        text = pathlib.Path(sc.source).read_text()
    except OSError:
        text = ""
    return {"yaml": text, "source": sc.source, "name": sc.name, "duration_s": repr(sc.duration_s),
            "seed": str(sc.seed)}


def mode_name(mode: int) -> str:
    try:
        return Mode(int(mode)).name
    except ValueError:
        return f"MODE_{int(mode)}"


def cause_names(cause: int) -> str:
    return "|".join(c.name for c in FaultCause if c and int(cause) & c) or "NONE"


class RunLogWriter:
    """Writes a fleet's plant state, telemetry, scene and events.

    Parameters
    ----------
    log : McapLog or AsyncMcapLog
        Where to write (the caller owns and closes it).
    scenario : Scenario
    """

    def __init__(self, log: Any, scenario: Scenario) -> None:
        self.log = log
        self.sc = scenario
        self.ids = scenario.robot_ids
        self.offsets = {r.id: r.offset_m for r in scenario.robots}
        self.gaps = 1 < len(self.ids) <= 20   # /formation/gaps: consecutive cars, as the recorder writes it
        self.last_mode: dict[str, int] = {}
        self.fallen: set[str] = set()
        self.next_scene_s = 0.0
        log.metadata("scenario", scenario_metadata(scenario))
        if self.gaps:
            log.add_channel("/formation/gaps", *formation_gaps(self.ids))

    def plant(self, t_s: float, truth: dict[str, np.ndarray]) -> None:
        """Ground truth of every car (the dict of :meth:`sim_plant.plant.Plant.truth`)."""
        t_ns = int(round(t_s * 1e9))
        cols = {k: v.tolist() for k, v in truth.items()}
        for i, rid in enumerate(self.ids):
            msg = {"timestamp_s": t_s, **{k: v[i] for k, v in cols.items()}}
            self.log.write(f"/plant/{rid}/state", t_ns, msg)
            if msg["fallen"] and rid not in self.fallen:
                self.fallen.add(rid)
                self.event(t_s, "ERROR", f"car {rid} has fallen (pitch {msg['pitch_rad']:+.2f} rad)", rid)
        if self.gaps:
            self.log.write("/formation/gaps", t_ns,
                           formation_gaps_message(t_s, self.ids, dict(zip(self.ids, cols["x_m"])), self.offsets))
        if t_s + 1e-9 >= self.next_scene_s:
            self.next_scene_s = t_s + 1.0 / SCENE_HZ
            cars = [{"id": rid, "x_m": cols["x_m"][i], "pitch_rad": cols["pitch_rad"][i],
                     "yaw_rad": cols["yaw_rad"][i], "fallen": bool(cols["fallen"][i])} for i, rid in enumerate(self.ids)]
            self.log.write("/viz/scene", t_ns, foxglove.scene_update(t_ns, cars))
            self.log.write("/tf", t_ns, foxglove.frame_transforms(t_ns, cars))

    def telemetry(self, t_s: float, rid: str, fields: dict[str, Any]) -> None:
        """One car's telemetry; ``fields`` carries ``mode`` as an int code and ``fault_cause`` flags."""
        mode = int(fields.get("mode", 0))
        msg = {"timestamp_s": t_s, **fields, "mode": mode_name(mode), "mode_code": mode}
        self.log.write(f"/robot/{rid}/telemetry", int(round(t_s * 1e9)), msg)
        if self.last_mode.get(rid) != mode:
            level = "ERROR" if mode == Mode.FAULT else "INFO"
            cause = f" ({cause_names(int(fields.get('fault_cause', 0)))})" if mode == Mode.FAULT else ""
            self.event(t_s, level, f"car {rid}: {mode_name(self.last_mode.get(rid, 0))} -> {mode_name(mode)}{cause}",
                       rid)
            self.last_mode[rid] = mode

    def event(self, t_s: float, level: str, text: str, name: str) -> None:
        t_ns = int(round(t_s * 1e9))
        self.log.write("/events", t_ns, foxglove.log_event(t_ns, level, text, name))


@dataclass(frozen=True)
class RunData:
    """A run read back from its MCAP: the scenario it came from and its ground truth.

    Attributes
    ----------
    mode : str
        How it was stepped: ``sim``, or the SITL recorder's ``realtime`` / ``lockstep`` (``unknown``).
    fell_at_s : dict of str to float
        Plant time at which each car that fell first lay fallen, s.
    imu_rx_s : numpy.ndarray
        Receive timestamps of the first car's IMU frames, s (the CAN interface's clock, epoch based;
        SITL only, empty for ``sim``). The plant sends them every control period, so in real time
        a gap here is a pause of the plant process (or of the machine).
    cmd_rx_s : dict of str to numpy.ndarray
        Receive timestamps of each car's MotorCommand frames, s (as ``imu_rx_s``): a gap there
        is a pause of that car's firmware.
    """

    scenario: Scenario
    series: Series
    telemetry: dict[str, dict[str, np.ndarray]]
    mode: str = "sim"
    fell_at_s: dict[str, float] = field(default_factory=dict)
    imu_rx_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cmd_rx_s: dict[str, np.ndarray] = field(default_factory=dict)


def read_run(path: str | pathlib.Path) -> RunData:
    """Read a ``run.mcap`` (from ``sim`` or ``sitl``).

    Raises
    ------
    LogError
        When the file is missing or unreadable, or carries no scenario or no plant state.
    """
    import json

    p = pathlib.Path(path)
    if p.is_dir():
        p = p / "run.mcap"
    try:
        f = p.open("rb")
    except OSError as exc:
        raise LogError(f"{p}: cannot open run log: {exc.strerror}") from None
    with f:
        reader = make_reader(f)
        meta = None
        mode = "sim"
        try:
            for m in reader.iter_metadata():
                if m.name == "scenario":
                    meta = dict(m.metadata)
                elif m.name == "recording":
                    mode = dict(m.metadata).get("mode", "unknown")
        except Exception as exc:
            raise LogError(f"{p}: cannot read MCAP metadata ({exc}); try `dualbeacon log recover`") from None
        if not meta or not meta.get("yaml"):
            raise LogError(f"{p}: no 'scenario' metadata: not a dualbeacon run log")
        sc = parse_scenario(yaml.safe_load(meta["yaml"]), meta.get("source", str(p))).with_overrides(
            float(meta["duration_s"]), int(meta["seed"]))
        ids = sc.robot_ids
        pos = {r: i for i, r in enumerate(ids)}
        rows: dict[int, dict[str, list[float]]] = {}
        telem: dict[str, dict[str, list[Any]]] = {r: {} for r in ids}
        imu_topic = f"/robot/{ids[0]}/imu" if ids else ""
        imu_rx: list[float] = []
        cmd_topics = {f"/robot/{r}/motor_cmd": r for r in ids}
        cmd_rx: dict[str, list[float]] = {r: [] for r in ids}
        try:
            for _schema, channel, message in reader.iter_messages(topics=None):
                topic = channel.topic
                if topic.startswith("/plant/") and topic.endswith("/state"):
                    rid = topic.split("/")[2]
                    if rid not in pos:
                        continue
                    d = json.loads(message.data)
                    # the message's own timestamp is plant (simulated) time in sim and SITL alike
                    row = rows.setdefault(int(round(float(d.get("timestamp_s", message.log_time * 1e-9)) * 1e9)), {})
                    for k in ("x_m", "v_m_s", "pitch_rad", "fallen"):
                        row.setdefault(k, [np.nan] * len(ids))[pos[rid]] = float(d[k])
                elif topic == imu_topic:  # decoded CAN (SITL): timestamp_s is the receive time
                    imu_rx.append(float(json.loads(message.data)["timestamp_s"]))
                elif topic in cmd_topics:
                    cmd_rx[cmd_topics[topic]].append(float(json.loads(message.data)["timestamp_s"]))
                elif topic.startswith("/robot/") and topic.endswith("/telemetry"):
                    rid = topic.split("/")[2]
                    if rid in telem:
                        d = json.loads(message.data)
                        for k, v in d.items():
                            if isinstance(v, (int, float)) and not isinstance(v, bool) or isinstance(v, bool):
                                telem[rid].setdefault(k, []).append(float(v))
        except Exception as exc:
            raise LogError(f"{p}: log is damaged ({exc}); try `dualbeacon log recover`") from None
    if not rows:
        raise LogError(f"{p}: no /plant/<id>/state messages")
    times = sorted(rows)
    full = [t for t in times if not np.isnan(rows[t]["x_m"]).any()]
    arr = {k: np.array([rows[t][k] for t in full]) for k in ("x_m", "v_m_s", "pitch_rad", "fallen")}
    tel = {r: {k: np.array(v) for k, v in d.items()} for r, d in telem.items()}
    sat = np.array([tel[r]["saturated_steps"][-1] / max(tel[r]["steps"][-1], 1)
                    if "saturated_steps" in tel[r] and len(tel[r]["saturated_steps"]) else 0.0 for r in ids])
    series = Series(np.array(full) * 1e-9, arr["x_m"], arr["v_m_s"], arr["pitch_rad"],
                    arr["fallen"].max(axis=0) > 0, sat)
    fell = {r: float(series.t_s[int(np.argmax(arr["fallen"][:, i] > 0))])
            for i, r in enumerate(ids) if series.fallen[i]}
    return RunData(sc, series, tel, mode, fell, np.sort(np.array(imu_rx, dtype=float)),
                   {r: np.sort(np.array(v, dtype=float)) for r, v in cmd_rx.items() if v})
