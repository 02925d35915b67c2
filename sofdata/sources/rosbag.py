"""ROS 1 ``.bag`` files, ROS 2 bag folders (sqlite3 or mcap storage) and bare ``.mcap`` files,
read through ``rosbags.highlevel.AnyReader`` (streamed: one message at a time)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from sofdata.errors import SourceError
from sofdata.sources.base import EpisodeRecord, FileSource, Unit, file_unit, register
from sofdata.sources.images import (
    check_policy,
    is_image_type,
    ros_compressed_bytes,
    ros_message_to_rgb,
)
from sofdata.sources.recording import ActionSample, ImageMessage, recording_records


def find_recordings(paths: list[Path]) -> list[Path]:
    """Bag files, ROS 2 bag folders (with metadata.yaml) and .mcap files under the given paths."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir() and (p / "metadata.yaml").exists():
            out.append(p)
        elif p.is_dir():
            for q in sorted(p.rglob("*")):
                if q.is_dir() and (q / "metadata.yaml").exists():
                    out.append(q)
                elif q.is_file() and q.suffix in (".bag", ".mcap") and not (q.parent / "metadata.yaml").exists():
                    out.append(q)
        else:
            out.append(p)
    return out


def stamp_seconds(msg: Any) -> float | None:
    header = getattr(msg, "header", None)
    stamp = getattr(header, "stamp", None)
    if stamp is None:
        return None
    sec = getattr(stamp, "sec", getattr(stamp, "secs", 0))
    nsec = getattr(stamp, "nanosec", getattr(stamp, "nsecs", 0))
    t = float(sec) + float(nsec) * 1e-9
    return t if t > 0 else None


def action_vector(msgtype: str, msg: Any) -> np.ndarray:
    t = msgtype.replace("/msg/", "/")
    if t in ("geometry_msgs/TwistStamped",):
        msg, t = msg.twist, "geometry_msgs/Twist"
    if t == "geometry_msgs/Twist":
        return np.array([msg.linear.x, msg.linear.y, msg.linear.z, msg.angular.x, msg.angular.y, msg.angular.z])
    if t == "sensor_msgs/JointState":
        return np.asarray(msg.position, dtype=np.float64)
    if t.startswith("std_msgs/") and t.endswith("MultiArray"):
        return np.asarray(msg.data, dtype=np.float64)
    raise SourceError(f"unsupported action message type {msgtype} (supported: Twist, TwistStamped, "
                      "JointState, Float32/Float64MultiArray)")


class RosbagSource(FileSource):
    name = "rosbag"

    def __init__(self, image_topic: str | None = None, action_topic: str | None = None, language: str = "",
                 fps: float | None = None, split_gap_s: float | None = None, on_corrupt_frame: str = "fail") -> None:
        self.on_corrupt_frame = check_policy(on_corrupt_frame)
        if fps is not None and fps <= 0:
            raise SourceError(f"--fps must be positive, got {fps}")
        self.image_topic, self.action_topic = image_topic, action_topic
        self.language, self.fps, self.split_gap_s = language, fps, split_gap_s

    def units(self, paths: list[Path]) -> list[Unit]:
        return [file_unit(self.name, p) for p in find_recordings(paths)]

    def _reader(self, path: Path):
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        store = Stores.ROS1_NOETIC if path.suffix == ".bag" else Stores.ROS2_HUMBLE
        try:
            reader = AnyReader([path], default_typestore=get_typestore(store))
            reader.open()
        except Exception as err:  # rosbags raises its own error types for every broken bag
            raise SourceError(f"cannot open as a bag ({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})") from err
        return reader

    def image_topics(self, reader) -> list[tuple[str, str, int]]:
        counts: dict[tuple[str, str], int] = {}
        for conn in reader.connections:
            if is_image_type(conn.msgtype):
                counts[(conn.topic, conn.msgtype)] = counts.get((conn.topic, conn.msgtype), 0) + conn.msgcount
        return [(t, m, n) for (t, m), n in sorted(counts.items())]

    def _pick_topic(self, reader) -> str:
        topics = self.image_topics(reader)
        if self.image_topic:
            if self.image_topic not in [t for t, _, _ in topics]:
                listed = ", ".join(f"{t} ({m}, {n} msgs)" for t, m, n in topics) or "none"
                raise SourceError(f"no image topic {self.image_topic!r} (image topics: {listed})")
            return self.image_topic
        if len(topics) == 1:
            return topics[0][0]
        if not topics:
            raise SourceError("no image topics in this recording")
        listed = "; ".join(f"{t} ({m}, {n} msgs, {self._resolution(reader, t)})" for t, m, n in topics)
        raise SourceError(f"several image topics: {listed}. Pass --image-topic TOPIC")

    def _resolution(self, reader, topic: str) -> str:
        conns = [c for c in reader.connections if c.topic == topic]
        for conn, _t, raw in reader.messages(connections=conns):
            try:
                h, w = ros_message_to_rgb(conn.msgtype, reader.deserialize(raw, conn.msgtype)).shape[:2]
                return f"{h}x{w}"
            except SourceError:
                return "?"
        return "empty"

    def _messages(self, reader, topic: str) -> Iterator[ImageMessage]:
        conns = [c for c in reader.connections if c.topic == topic]
        index = 0
        try:
            for conn, log_ns, raw in reader.messages(connections=conns):
                msg = reader.deserialize(raw, conn.msgtype)
                stamp = stamp_seconds(msg)

                def decode(msg=msg, msgtype=conn.msgtype) -> np.ndarray:
                    return ros_message_to_rgb(msgtype, msg)

                def encoded(msg=msg, msgtype=conn.msgtype) -> bytes | None:
                    return ros_compressed_bytes(msgtype, msg)

                yield ImageMessage(stamp if stamp is not None else log_ns * 1e-9,
                                   "header" if stamp is not None else "log", index, decode, encoded)
                index += 1
        except SourceError:
            raise
        except Exception as err:  # a truncated or corrupt bag fails inside the reader
            raise SourceError(f"unreadable after message {index} of {topic} ({type(err).__name__}: {err})") from err

    def _actions(self, path: Path) -> list[ActionSample]:
        reader = self._reader(path)
        try:
            conns = [c for c in reader.connections if c.topic == self.action_topic]
            if not conns:
                topics = sorted({c.topic for c in reader.connections})
                raise SourceError(f"no action topic {self.action_topic!r} (topics: {', '.join(topics)})")
            out = []
            for conn, log_ns, raw in reader.messages(connections=conns):
                msg = reader.deserialize(raw, conn.msgtype)
                stamp = stamp_seconds(msg)
                out.append(ActionSample(stamp if stamp is not None else log_ns * 1e-9, action_vector(conn.msgtype, msg)))
            return out
        finally:
            reader.close()

    def read(self, unit: Unit) -> Iterator[EpisodeRecord]:
        path = Path(unit.path)
        reader = self._reader(path)
        try:
            topic = self._pick_topic(reader)
            if self.action_topic and self.action_topic not in {c.topic for c in reader.connections}:
                topics = sorted({c.topic for c in reader.connections})
                raise SourceError(f"no action topic {self.action_topic!r} (topics: {', '.join(topics)})")
            count = 0
            for record in recording_records(
                self._messages(reader, topic), fps=self.fps, split_gap_s=self.split_gap_s, language=self.language,
                actions=(lambda: self._actions(path)) if self.action_topic else None, camera=topic,
                on_corrupt_frame=self.on_corrupt_frame,
                extra={"topic": topic, "format": "ros1" if path.suffix == ".bag" else "ros2"},
            ):
                count += 1
                yield record
            if count == 0:
                raise SourceError(f"empty recording: no messages on {topic}")
        finally:
            reader.close()


register("rosbag")(RosbagSource)
