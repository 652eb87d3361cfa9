"""A log that also serves every message live to Foxglove (``dualbeacon record --foxglove-ws``)."""
from __future__ import annotations

from typing import Any, Mapping

from tools import schemas
from tools.mcaplog import AsyncMcapLog, encode_json

__all__ = ["TeeLog"]


class TeeLog:
    """Write to an :class:`AsyncMcapLog` and publish the same bytes on a :class:`tools.foxglove.LiveView`.

    Has the parts of the log API the recorder uses (``add_channel``, ``write``,
    ``metadata``, ``attachment``, ``dropped``, ``close``).
    """

    def __init__(self, log: AsyncMcapLog, live: Any) -> None:
        self.log, self.live = log, live
        self.path = log.path
        self._live_topics: set[str] = set()  # registered with the live view

    @property
    def dropped(self) -> int:
        return self.log.dropped

    @property
    def message_count(self) -> int:
        return self.log.message_count

    def add_channel(self, topic: str, schema_name: str, json_schema: Any, metadata: Any = None) -> int:
        self.live.add_channel(topic, schema_name, json_schema)
        self._live_topics.add(topic)
        return self.log.add_channel(topic, schema_name, json_schema, metadata)

    def write(self, topic: str, log_time_ns: int, message: Mapping[str, Any], publish_time_ns: int | None = None) -> bool:
        data = encode_json(message)
        if topic not in self._live_topics:
            self.live.add_channel(topic, *schemas.schema_for_topic(topic))
            self._live_topics.add(topic)
        self.live.publish(topic, log_time_ns, data)
        return self.log.write_encoded(topic, log_time_ns, data, publish_time_ns)

    def metadata(self, name: str, data: Mapping[str, Any]) -> None:
        self.log.metadata(name, data)

    def attachment(self, *a: Any, **kw: Any) -> None:
        self.log.attachment(*a, **kw)

    def close(self) -> None:
        try:
            self.live.close()
        finally:
            self.log.close()
