"""Checking a log's signed beacons and references against the run's keys (``dualbeacon replay --resim``).

The recorder logs each verified beacon and reference decoded, with the trailer its sender appended
(``signed_trailer_b64``: tag and signed head, :mod:`comms.auth`). Here the logged fields are encoded
again (every wire field is logged, as f64 or an exact integer), the trailer appended, and the result
verified with the run's keys on the key it was put on, in log order, with the recorder's receive time
as the clock: so a logged value that is not what its sender signed, or a message logged twice, fails.
"""
from __future__ import annotations

import base64
import json
import pathlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

from base.errors import BeaconRejected, ConfigError, LogError, ProtocolError
from comms import keystore
from comms import messages as zm

__all__ = ["TagCheck", "check_tags", "keys_dir_of"]


@dataclass
class TagCheck:
    """What :func:`check_tags` found.

    Attributes
    ----------
    keys : str
        The key directory used ("" when none was found: nothing verified).
    verified : int
        Logged beacons and references whose tag verifies.
    failed : dict of str to int
        Those that do not, by reason (:data:`comms.auth.AUTH_REJECT_REASONS`, ``malformed``).
    untagged : int
        Logged without a trailer (an unsecured run logs every one so).
    unchecked : int
        Logged with a trailer, not checked (no key directory).
    first_failure : str
        The first failure, for the report ("" for none).
    """

    keys: str
    verified: int = 0
    failed: dict[str, int] = field(default_factory=dict)
    untagged: int = 0
    unchecked: int = 0
    first_failure: str = ""

    def ok(self) -> bool:
        """No logged tag failed (a log without tags, or without keys to check them, fails nothing)."""
        return not self.failed

    def text(self) -> str:
        """One line for the resim report."""
        if not self.keys:
            return (f"  tags: not checked: {self.unchecked} signed beacon(s)/reference(s) logged, no key "
                    "directory (the run's OUT/keys, or --keys DIR)")
        if not self.verified and not self.failed:
            return f"  tags: none logged ({self.untagged} beacon(s)/reference(s) unsigned: an unsecured run)"
        line = f"  tags: {self.verified} verified with {self.keys}"
        if self.failed:
            line += f"; FAILED {sum(self.failed.values())} {dict(sorted(self.failed.items()))}: {self.first_failure}"
        if self.untagged:
            line += f"; {self.untagged} logged without a tag"
        return line


def _metadata(reader: Any, name: str) -> dict[str, str]:
    return next((dict(m.metadata) for m in reader.iter_metadata() if m.name == name), {})


def keys_dir_of(log_path: str, given: str | None = None) -> str:
    """The key directory to verify a log with: ``given``, else the one its ``security`` metadata names,
    else ``keys/`` beside the log (``dualbeacon sitl`` makes the run's keys there); "" for none.

    Raises
    ------
    ConfigError
        ``given`` is not a directory.
    """
    if given:
        if not pathlib.Path(given).is_dir():
            raise ConfigError(given, "--keys", "a key directory (dualbeacon keys init)", "not a directory")
        return given
    from tools.cmd_log import open_reader

    f, reader, _summary = open_reader(log_path)
    with f:
        named = _metadata(reader, "security").get("keys", "")
    for cand in (named, str(pathlib.Path(log_path).parent / "keys")):
        if cand and (pathlib.Path(cand) / keystore.CA_CERT).is_file():
            return cand
    return ""


def _encoded(topic: str, d: dict[str, Any]) -> bytes:
    """The wire bytes of a logged beacon (``/robot/<id>/beacon``) or reference."""
    if topic == "/reference":
        return zm.encode_reference(zm.Reference(float(d["timestamp_s"]), int(d["seq"]), float(d["x_m"]),
                                                float(d["v_m_s"]), float(d.get("a_m_s2", 0.0))))
    return zm.encode_beacon(zm.Beacon(float(d["timestamp_s"]), str(d["sender"]), int(d["seq"]), float(d["x_m"]),
                                      float(d["v_m_s"]), float(d["obs_x_m"]), float(d["obs_v_m_s"]),
                                      zm.SafetyMode[str(d["mode"]).upper()]))


def _signed_messages(log_path: str) -> Iterator[tuple[str, int, dict[str, Any]]]:
    from tools.cmd_log import open_reader

    f, reader, summary = open_reader(log_path)
    with f:
        topics = [ch.topic for ch in summary.channels.values()
                  if ch.topic == "/reference" or (ch.topic.startswith("/robot/") and ch.topic.endswith("/beacon"))]
        for _s, ch, msg in reader.iter_messages(topics=topics, log_time_order=False):
            yield ch.topic, msg.log_time, json.loads(msg.data)


def check_tags(log_path: str, keys_dir: str) -> TagCheck:
    """Verify every logged beacon's and reference's tag with ``keys_dir`` (:mod:`tools.resim.tags`).

    Parameters
    ----------
    log_path : str
        A recorder's MCAP file.
    keys_dir : str
        The run's key directory ("" counts the messages and verifies nothing).

    Raises
    ------
    LogError
        The log cannot be read.
    ConfigError
        A key file of the directory is bad (:func:`comms.keystore.verifier`).
    """
    from tools.cmd_log import open_reader

    f, reader, _summary = open_reader(log_path)
    with f:
        fleet = _metadata(reader, "recording").get("fleet") or "fleet0"
    check = TagCheck(keys_dir)
    verifier = None
    if keys_dir:
        root = pathlib.Path(keys_dir)
        members = [p.name for p in root.iterdir() if p.is_dir() and (p / keystore.CERT).is_file()]
        verifier = keystore.verifier(root, [m for m in members if m.startswith("car-") or m == "remote"])  # who signs
    try:
        for topic, t_ns, d in _signed_messages(log_path):
            trailer = d.get("signed_trailer_b64")
            if not trailer:
                check.untagged += 1
                continue
            if verifier is None:
                check.unchecked += 1
                continue
            key = zm.reference_key(fleet) if topic == "/reference" else zm.beacon_key(fleet, topic.split("/")[2])
            try:
                payload = _encoded(topic, d) + base64.b64decode(trailer, validate=True)
                verifier.verify(key, payload, t_ns // 1000)
                check.verified += 1
            except BeaconRejected as exc:
                check.failed[exc.reason] = check.failed.get(exc.reason, 0) + 1
                check.first_failure = check.first_failure or f"{topic} at {t_ns / 1e9:.3f}: {exc}"
            except (KeyError, ValueError, TypeError, ProtocolError) as exc:  # a field missing or null, bad base64
                check.failed["malformed"] = check.failed.get("malformed", 0) + 1
                check.first_failure = check.first_failure or f"{topic} at {t_ns / 1e9:.3f}: {exc!r}"
    except (LogError, ConfigError):
        raise
    except Exception as exc:  # noqa: BLE001 - a damaged file
        raise LogError(f"{log_path}: cannot read its beacons and references ({exc})") from None
    return check
