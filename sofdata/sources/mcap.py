"""MCAP files through the ``mcap`` library: ROS 2 (CDR) channels and Foxglove image channels.

Foxglove ``CompressedImage`` / ``RawImage`` come in JSON (``data`` base64,
``timestamp`` {sec, nsec}) or protobuf; ROS 2 channels carry
``sensor_msgs/msg/Image`` or ``CompressedImage``. Messages are read raw with
``iter_messages`` and decoded per channel (``iter_decoded_messages`` cannot
decode JSON channels), one at a time.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from sofdata.errors import SourceError
from sofdata.sources.base import EpisodeRecord, FileSource, Unit, expand_paths, file_unit, register
from sofdata.sources.images import (
    check_policy,
    compressed_to_rgb,
    is_image_type,
    raw_to_rgb,
    ros_compressed_bytes,
    ros_message_to_rgb,
)
from sofdata.sources.recording import ActionSample, ImageMessage, recording_records
from sofdata.sources.rosbag import action_vector, stamp_seconds


def _field(msg: Any, name: str, default: Any = None) -> Any:
    return msg.get(name, default) if isinstance(msg, dict) else getattr(msg, name, default)


def _foxglove_time(msg: Any) -> float | None:
    ts = _field(msg, "timestamp")
    if ts is None:
        return None
    sec = _field(ts, "sec", _field(ts, "seconds", 0)) or 0
    nsec = _field(ts, "nsec", _field(ts, "nanos", 0)) or 0
    t = float(sec) + float(nsec) * 1e-9
    return t if t > 0 else None


def _bytes(data: Any) -> bytes:
    return base64.b64decode(data) if isinstance(data, str) else bytes(data)


def foxglove_to_rgb(schema_name: str, msg: Any) -> np.ndarray:
    if schema_name.endswith("CompressedImage"):
        return compressed_to_rgb(_bytes(_field(msg, "data")), str(_field(msg, "format", "")))
    return raw_to_rgb(_bytes(_field(msg, "data")), int(_field(msg, "height")), int(_field(msg, "width")),
                      str(_field(msg, "encoding")), int(_field(msg, "step", 0) or 0))


class McapSource(FileSource):
    name = "mcap"

    def __init__(self, image_topic: str | None = None, action_topic: str | None = None, language: str = "",
                 fps: float | None = None, split_gap_s: float | None = None, on_corrupt_frame: str = "fail") -> None:
        self.on_corrupt_frame = check_policy(on_corrupt_frame)
        self.image_topic, self.action_topic = image_topic, action_topic
        self.language, self.fps, self.split_gap_s = language, fps, split_gap_s

    def units(self, paths: list[Path]) -> list[Unit]:
        return [file_unit(self.name, p) for p in expand_paths(paths, (".mcap",))]

    def _decoder(self, schema, channel) -> Callable[[bytes], Any]:
        enc = channel.message_encoding
        if enc == "json":
            return lambda data: json.loads(data)
        if enc == "cdr":
            from mcap_ros2.decoder import DecoderFactory
        elif enc == "protobuf":
            from mcap_protobuf.decoder import DecoderFactory
        else:
            raise SourceError(f"channel {channel.topic}: unsupported message encoding {enc!r}")
        decoder = DecoderFactory().decoder_for(enc, schema)
        if decoder is None:
            raise SourceError(f"channel {channel.topic}: no decoder for schema {schema.name if schema else None}")
        return decoder

    def _to_rgb(self, schema_name: str, msg: Any) -> np.ndarray:
        if schema_name.startswith("foxglove"):
            return foxglove_to_rgb(schema_name, msg)
        return ros_message_to_rgb(schema_name, msg)

    def _open(self, path: Path):
        from mcap.reader import make_reader

        try:
            f = open(path, "rb")
        except OSError as err:
            raise SourceError(f"cannot open ({err})") from err
        try:
            reader = make_reader(f)
            summary = reader.get_summary()
        except Exception as err:  # mcap raises several error types for damaged files
            f.close()
            raise SourceError(f"not a readable MCAP file ({type(err).__name__}: {err})") from err
        return f, reader, summary

    def _channels(self, summary) -> list[tuple[str, str, int]]:
        if summary is None:
            return []
        counts = summary.statistics.channel_message_counts if summary.statistics else {}
        out = []
        for cid, ch in summary.channels.items():
            schema = summary.schemas.get(ch.schema_id)
            name = schema.name if schema else ""
            if is_image_type(name):
                out.append((ch.topic, name, counts.get(cid, 0)))
        return sorted(out)

    def _pick_topic(self, summary) -> str:
        topics = self._channels(summary)
        if summary is None and self.image_topic:
            return self.image_topic  # no summary section (streamed file): trust the user
        names = [t for t, _, _ in topics]
        listed = "; ".join(f"{t} ({s}, {n} msgs)" for t, s, n in topics) or "none"
        if self.image_topic:
            if self.image_topic not in names:
                raise SourceError(f"no image topic {self.image_topic!r} (image topics: {listed})")
            return self.image_topic
        if len(names) == 1:
            return names[0]
        if not names:
            raise SourceError("no image channels in this file (or no summary: pass --image-topic)")
        raise SourceError(f"several image topics: {listed}. Pass --image-topic TOPIC")

    def _messages(self, reader, topic: str) -> Iterator[ImageMessage]:
        decoders: dict[int, Callable[[bytes], Any]] = {}
        index = 0
        try:
            for schema, channel, message in reader.iter_messages(topics=[topic], log_time_order=True):
                if channel.id not in decoders:
                    decoders[channel.id] = self._decoder(schema, channel)
                decode_raw, name = decoders[channel.id], schema.name if schema else ""
                msg = decode_raw(message.data)
                stamp = _foxglove_time(msg) if name.startswith("foxglove") else stamp_seconds(msg)

                def decode(msg=msg, name=name) -> np.ndarray:
                    return self._to_rgb(name, msg)

                def encoded(msg=msg, name=name) -> bytes | None:
                    if name.startswith("foxglove"):
                        return _bytes(_field(msg, "data")) if name.endswith("CompressedImage") else None
                    return ros_compressed_bytes(name, msg)

                yield ImageMessage(stamp if stamp is not None else message.log_time * 1e-9,
                                   "header" if stamp is not None else "log", index, decode, encoded)
                index += 1
        except SourceError:
            raise
        except Exception as err:  # truncated chunk, bad CRC, ...
            raise SourceError(f"unreadable after message {index} of {topic} ({type(err).__name__}: {err})") from err

    def _actions(self, path: Path) -> list[ActionSample]:
        f, reader, _ = self._open(path)
        out = []
        with f:
            for schema, channel, message in reader.iter_messages(topics=[self.action_topic], log_time_order=True):
                msg = self._decoder(schema, channel)(message.data)
                stamp = stamp_seconds(msg)
                name = schema.name if schema else ""
                values = np.asarray(_field(msg, "data"), dtype=np.float64) if channel.message_encoding == "json" \
                    else action_vector(name, msg)
                out.append(ActionSample(stamp if stamp is not None else message.log_time * 1e-9, values))
        return out

    def read(self, unit: Unit) -> Iterator[EpisodeRecord]:
        path = Path(unit.path)
        f, reader, summary = self._open(path)
        with f:
            topic = self._pick_topic(summary)
            if self.action_topic and summary is not None and \
                    self.action_topic not in {c.topic for c in summary.channels.values()}:
                topics = sorted({c.topic for c in summary.channels.values()})
                raise SourceError(f"no action topic {self.action_topic!r} (topics: {', '.join(topics)})")
            count = 0
            for record in recording_records(
                self._messages(reader, topic), fps=self.fps, split_gap_s=self.split_gap_s, language=self.language,
                actions=(lambda: self._actions(path)) if self.action_topic else None, camera=topic,
                on_corrupt_frame=self.on_corrupt_frame,
                extra={"topic": topic, "format": "mcap"},
            ):
                count += 1
                yield record
            if count == 0:
                raise SourceError(f"empty recording: no messages on {topic}")


register("mcap")(McapSource)
