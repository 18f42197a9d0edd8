"""Open one deployment's bag with the project's storage options and write serialized messages.

Shared by the logger node (bytes straight from `raw=True` subscriptions) and by the fast path
that writes generated deployment arrays. rosbag2 metadata v9, mcap storage, zstd chunks.
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from cospa_ros.contract import FORMAT_VERSION, META_FORMAT_VERSION, TOPIC_TYPES

TYPESTORE: Typestore = get_typestore(Stores.ROS2_JAZZY)


class DeploymentBagWriter:
    """A bag directory for one deployment, with a connection per contract topic."""

    def __init__(self, path: Path | str, topics: Mapping[str, str] = TOPIC_TYPES,
                 compress: bool = True) -> None:
        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(f'{self.path}: a bag is already there; choose a new directory')
        self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        if compress:
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self._writer.open()
        self._connections = {topic: self._writer.add_connection(topic, msgtype, typestore=TYPESTORE)
                             for topic, msgtype in topics.items()}
        self._writer.set_custom_data(META_FORMAT_VERSION, FORMAT_VERSION)
        self.counts = dict.fromkeys(topics, 0)
        self.closed = False

    def write(self, topic: str, time_ns: int, data: bytes) -> None:
        """Write one CDR-serialized message received (or stamped) at `time_ns`."""
        self._writer.write(self._connections[topic], time_ns, data)
        self.counts[topic] += 1

    def set_metadata(self, key: str, value: str) -> None:
        self._writer.set_custom_data(key, value)

    def close(self) -> None:
        """Flush and write metadata.yaml; safe to call twice."""
        if not self.closed:
            self._writer.close()
            self.closed = True

    def __enter__(self) -> DeploymentBagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
