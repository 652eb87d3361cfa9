"""Foxglove builders validate against Foxglove's own JSON Schemas (vendored from @foxglove/schemas)."""
from __future__ import annotations

import json
import math
import time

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
    assert [t["child_frame_id"] for t in msg["transforms"]] == ["car_A", "car_B", "car_C", "car_D", "fleet"]
    # the fleet frame sits at the mean of the finite positions (C's NaN is left out), unrotated
    fleet = msg["transforms"][-1]
    assert fleet["translation"] == {"x": pytest.approx((0.0 - 1.2 + 5) / 3), "y": 0.0, "z": 0.0}
    assert fleet["rotation"] == {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    assert fx.frame_transforms(0, [{"id": "A", "x_m": float("nan")}])["transforms"][-1]["translation"]["x"] == 0.0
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


def _mosaic_leaves(tree, share=1.0, direction=None):
    """(panel id, share of the window along each direction) for a react-mosaic tree."""
    if isinstance(tree, str):
        return [(tree, share)]
    p = tree["splitPercentage"] / 100.0
    return _mosaic_leaves(tree["first"], share * p) + _mosaic_leaves(tree["second"], share * (1 - p))


def test_studio1_layout_is_the_same_panels_in_the_old_format():
    import pathlib

    from tools.layout_studio1 import studio1_layout

    root = pathlib.Path(__file__).resolve().parent.parent
    sdk = json.loads((root / "docs" / "foxglove_layout.json").read_text())
    committed = json.loads((root / "docs" / "foxglove_layout_studio1.json").read_text())
    assert studio1_layout(sdk) == committed
    leaves = _mosaic_leaves(committed["layout"])
    assert sorted(pid for pid, _ in leaves) == sorted(committed["configById"])
    titles = [committed["configById"][pid]["foxglovePanelTitle"] for pid, _ in leaves]
    assert titles == ["fleet", "events", "formation gaps [m]", "speed [m/s]", "pitch [rad]", "wheel torque [N m]",
                      "firmware mode"]
    assert [pid.split("!")[0] for pid, _ in leaves] == ["3D", "RosOut", "Plot", "Plot", "Plot", "Plot",
                                                        "StateTransitions"]
    # an n-way split keeps its proportions: the right column is (1, 1, 1, 1, 1.2) of 1/2.2 of the width
    shares = dict(leaves)
    assert shares["3D!0"] == pytest.approx(1.2 / 2.2 * 2 / 3)
    assert shares["StateTransitions!6"] == pytest.approx(1.0 / 2.2 * 1.2 / 5.2)
    three_d = committed["configById"]["3D!0"]
    assert three_d["followTf"] == fx.FLEET_FRAME and three_d["followMode"] == "follow-position"
    assert fx.FLEET_FRAME in [t["child_frame_id"] for t in fx.frame_transforms(0, CARS)["transforms"]]


def test_studio1_layout_rejects_an_unknown_panel():
    from base.errors import LogError
    from tools.layout_studio1 import studio1_layout

    with pytest.raises(LogError, match="'Teleop' has no Studio 1.x equivalent"):
        studio1_layout({"content": {"type": "panel", "panelType": "Teleop"}})
    with pytest.raises(LogError, match="no items"):
        studio1_layout({"content": {"type": "split", "direction": "row", "items": []}})


# ----------------------------------------------------------------- live view (foxglove-sdk WebSocket server)
def _ws_connect(port):
    import base64
    import os as _os
    import socket

    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    key = base64.b64encode(_os.urandom(16)).decode()
    s.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
               f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
               f"Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n").encode())
    head = b""
    while b"\r\n\r\n" not in head:
        head += s.recv(1)
    assert b" 101 " in head.split(b"\r\n")[0], head
    return s


def _ws_recv(s):
    def exact(n):
        b = b""
        while len(b) < n:
            chunk = s.recv(n - len(b))
            assert chunk, "connection closed"
            b += chunk
        return b

    b0, b1 = exact(2)
    n = b1 & 0x7F
    if n == 126:
        n = int.from_bytes(exact(2), "big")
    elif n == 127:
        n = int.from_bytes(exact(8), "big")
    return b0 & 0x0F, exact(n)

def _advertised(port: int, n: int, timeout_s: float = 5.0) -> tuple:
    """A websocket client of the live view and the first ``n`` channels it advertises, by topic."""
    s = _ws_connect(port)
    adverts: dict = {}
    deadline = time.monotonic() + timeout_s
    while len(adverts) < n and time.monotonic() < deadline:
        op, payload = _ws_recv(s)
        if op == 1:
            m = json.loads(payload)
            if m.get("op") == "advertise":
                adverts.update({c["topic"]: c for c in m["channels"]})
    return s, adverts

def _first_message_data(s, send, timeout_s: float = 5.0):
    """Call ``send()`` every 0.2 s until the websocket ``s`` gets a binary MessageData; that payload, or None."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        send()
        s.settimeout(0.2)
        try:
            while True:
                op, payload = _ws_recv(s)
                if op == 2 and payload[0] == 0x01:  # binary MessageData
                    return payload
        except OSError:
            pass
    return None




def _ws_send_text(s, text):
    import os as _os

    data = text.encode()
    mask = _os.urandom(4)
    hdr = bytes([0x81]) + (bytes([0x80 | len(data)]) if len(data) < 126 else bytes([0x80 | 126]) + len(data).to_bytes(2, "big"))
    s.sendall(hdr + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))


def test_live_view_serves_the_same_messages():
    pytest.importorskip("foxglove", reason="foxglove-sdk (the 'live' extra) is not installed")
    from tools.foxglove import LiveView
    from tools.mcaplog import encode_json

    live = LiveView(port=0)
    try:
        live.add_channel("/viz/scene", *schemas.scene_update())
        live.add_channel("/plant/A/state", *schemas.plant_state())
        s, adverts = _advertised(live.port, 2)
        scene = adverts["/viz/scene"]
        assert scene["schemaName"] == "foxglove.SceneUpdate" and scene["encoding"] == "json"
        assert scene["schemaEncoding"] == "jsonschema"
        assert json.loads(scene["schema"]) == json.loads(schemas.foxglove_schema("foxglove.SceneUpdate"))
        _ws_send_text(s, json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": scene["id"]}]}))
        msg = encode_json(fx.scene_update(5, CARS))
        got = _first_message_data(s, lambda: live.publish("/viz/scene", 5, msg))
        assert got is not None
        assert int.from_bytes(got[1:5], "little") == 7 and int.from_bytes(got[5:13], "little") == 5
        assert got[13:] == msg
        s.close()
    finally:
        live.close()
        live.close()


def test_live_view_refuses_non_loopback():
    pytest.importorskip("foxglove", reason="foxglove-sdk (the 'live' extra) is not installed")
    from base.errors import ConfigError
    from tools.foxglove import LiveView

    with pytest.raises(ConfigError, match="loopback"):
        LiveView(port=0, host="0.0.0.0")


def test_tee_log_serves_live_the_bytes_it_writes(tmp_path):
    """``dualbeacon record --foxglove-ws``: each message goes to the file and to the live view, the same bytes;
    a topic the recorder never registered is advertised live from tools.schemas."""
    pytest.importorskip("foxglove", reason="foxglove-sdk (the 'live' extra) is not installed")
    from mcap.reader import make_reader

    from tools.foxglove import LiveView
    from tools.mcaplog import AsyncMcapLog, encode_json
    from tools.recorder import TeeLog

    live = LiveView(port=0)
    tee = TeeLog(AsyncMcapLog(tmp_path / "tee.mcap"), live)
    try:
        tee.add_channel("/viz/scene", *schemas.scene_update())
        state = {"timestamp_s": 0.5, "x_m": 1.25, "pitch_rad": 0.0, "fallen": False}
        tee.write("/plant/A/state", 7, state)  # not registered: both get it from schema_for_topic
        s, adverts = _advertised(live.port, 2)
        assert set(adverts) == {"/viz/scene", "/plant/A/state"}
        assert adverts["/plant/A/state"]["schemaName"] == schemas.schema_for_topic("/plant/A/state")[0]
        ch = adverts["/plant/A/state"]["id"]
        _ws_send_text(s, json.dumps({"op": "subscribe", "subscriptions": [{"id": 3, "channelId": ch}]}))
        stamps = iter(range(8, 10**6))
        got = _first_message_data(s, lambda: tee.write("/plant/A/state", next(stamps), state))
        k = next(stamps)   # one past the last stamp written
        assert got is not None and int.from_bytes(got[1:5], "little") == 3
        assert got[13:] == encode_json(state)
        s.close()
    finally:
        tee.close()
    with open(tmp_path / "tee.mcap", "rb") as f:
        msgs = [(c.topic, m.log_time, m.data) for _s, c, m in make_reader(f).iter_messages()]
    assert msgs[0] == ("/plant/A/state", 7, encode_json(state)) and len(msgs) == k - 7
    assert {t for t, _, _ in msgs} == {"/plant/A/state"}
