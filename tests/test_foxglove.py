"""Foxglove builders validate against Foxglove's own JSON Schemas (vendored from @foxglove/schemas)."""
from __future__ import annotations

import json
import math

import jsonschema
import pytest
from mcap.reader import make_reader

from tools import foxglove as fx
from tools import schemas
from tools.mcaplog import McapLog


def _validator(name: str) -> jsonschema.protocols.Validator:
    schema = json.loads(schemas.foxglove_schema(name))
    cls = jsonschema.validators.validator_for(schema, default=jsonschema.Draft202012Validator)
    cls.check_schema(schema)
    return cls(schema)


CARS = [
    {"id": "A", "x_m": 0.0, "pitch_rad": 0.0, "yaw_rad": 0.0, "slot_x_m": 0.0, "fallen": False},
    {"id": "B", "x_m": -1.2, "pitch_rad": 0.3, "yaw_rad": 0.1, "slot_x_m": -1.0, "fallen": False},
    {"id": "C", "x_m": float("nan"), "pitch_rad": float("inf"), "slot_x_m": None, "fallen": True},
    {"id": "D", "x_m": 5, "pitch_rad": -1.5},
]


def test_vendored_schemas_are_foxglove_ones():
    for name in ("foxglove.SceneUpdate", "foxglove.FrameTransforms", "foxglove.Log"):
        s = json.loads(schemas.foxglove_schema(name))
        assert s["title"] == name
        assert "foxglove-sdk" in s["$comment"]


def test_scene_update_validates():
    v = _validator("foxglove.SceneUpdate")
    msg = fx.scene_update(1_500_000_123, CARS)
    v.validate(msg)
    ids = [e["id"] for e in msg["entities"]]
    assert ids == ["car_A", "slot_A", "car_B", "slot_B", "car_C", "car_D"]
    car_b = msg["entities"][2]
    assert len(car_b["cubes"]) == 1 and len(car_b["cylinders"]) == 2 and car_b["texts"][0]["text"] == "B"
    assert all(e["frame_id"] == "world" for e in msg["entities"])
    assert msg["entities"][0]["timestamp"] == {"sec": 1, "nsec": 500_000_123}
    # JSON round trip (what the log stores) still validates
    v.validate(json.loads(json.dumps(msg, allow_nan=False)))
    v.validate(fx.scene_update(0, []))


def test_body_leans_forward_with_positive_pitch():
    msg = fx.scene_update(0, [{"id": "A", "x_m": 1.0, "pitch_rad": 0.2}])
    body = msg["entities"][0]["cubes"][0]["pose"]["position"]
    assert body["x"] > 1.0  # leaning towards +x
    up = fx.scene_update(0, [{"id": "A", "x_m": 1.0, "pitch_rad": 0.0}])["entities"][0]["cubes"][0]["pose"]["position"]
    assert up["x"] == pytest.approx(1.0) and up["z"] > body["z"]


def test_frame_transforms_validates():
    v = _validator("foxglove.FrameTransforms")
    msg = fx.frame_transforms(2_000_000_000, CARS)
    v.validate(msg)
    assert [t["child_frame_id"] for t in msg["transforms"]] == ["car_A", "car_B", "car_C", "car_D"]
    for t in msg["transforms"]:
        q = t["rotation"]
        assert math.isclose(q["x"] ** 2 + q["y"] ** 2 + q["z"] ** 2 + q["w"] ** 2, 1.0, rel_tol=1e-12)
        assert t["parent_frame_id"] == "world"


def test_quaternion_matches_rotation():
    # Rz(yaw) Ry(pitch) applied to +z, through the quaternion, equals the explicit rotation
    for yaw, pitch in [(0.0, 0.3), (0.7, 0.0), (1.1, -0.4)]:
        q = fx.quaternion(yaw, pitch)
        x, y, z, w = q["x"], q["y"], q["z"], q["w"]
        # third column of the rotation matrix
        col = (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))
        expect = fx._rot(yaw, pitch, (0.0, 0.0, 1.0))
        assert col == pytest.approx(expect, abs=1e-12)


@pytest.mark.parametrize("level,expect", [(0, 0), (2, 2), (5, 5), ("warning", 3), ("ERROR", 4), (9, 0), ("bogus", 0)])
def test_log_event_validates(level, expect):
    v = _validator("foxglove.Log")
    msg = fx.log_event(3_000_000_001, level, "B: mode balance -> formation", "robot/B")
    v.validate(msg)
    assert msg["level"] == expect
    assert msg["timestamp"] == {"sec": 3, "nsec": 1}


def test_foxglove_channels_in_mcap_carry_exact_schema_text(tmp_path):
    path = tmp_path / "fx.mcap"
    with McapLog(path) as log:
        log.add_channel("/viz/scene", *schemas.scene_update())
        log.add_channel("/tf", *schemas.frame_transforms())
        log.add_channel("/events", *schemas.log())
        log.write("/viz/scene", 1, fx.scene_update(1, CARS))
        log.write("/tf", 1, fx.frame_transforms(1, CARS))
        log.write("/events", 1, fx.log_event(1, fx.INFO, "hello", "test"))
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        by_name = {s.name: s for s in summary.schemas.values()}
        for name in ("foxglove.SceneUpdate", "foxglove.FrameTransforms", "foxglove.Log"):
            assert by_name[name].encoding == "jsonschema"
            assert by_name[name].data == schemas.foxglove_schema(name)
        n = 0
        for schema, channel, message in reader.iter_messages():
            _validator(schema.name).validate(json.loads(message.data))
            assert channel.message_encoding == "json"
            n += 1
        assert n == 3


def test_layout_file_is_generated_and_names_real_topics():
    import pathlib
    import re

    root = pathlib.Path(__file__).resolve().parent.parent
    committed = json.loads((root / "docs" / "foxglove_layout.json").read_text())
    text = json.dumps(committed)
    assert '"panelType": "ThreeDee"' in text and '"panelType": "Log"' in text and '"panelType": "Plot"' in text
    for path in re.findall(r'"value": "([^"]+)"', text):
        topic = path.split(".")[0]
        schemas.schema_for_topic(topic)  # every plotted topic is a project channel
        field = path.split(".", 1)[1]
        name, schema = schemas.schema_for_topic(topic)
        s = json.loads(schema) if isinstance(schema, bytes) else schema
        assert field in s["properties"] or any(re.match(p, field) for p in s.get("patternProperties", {})), path
    pytest.importorskip("foxglove.layouts", reason="foxglove-sdk (the 'live' extra) is not installed")
    assert json.loads(fx.fleet_layout(("A", "B", "C"))) == committed
