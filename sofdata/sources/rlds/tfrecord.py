"""TFRecord framing and ``tf.train.Example`` messages, without TensorFlow.

Framing of one record (TensorFlow's ``core/lib/io/record_writer``)::

    uint64  length                      little-endian
    uint32  masked_crc32c(length bytes) little-endian
    bytes   data[length]
    uint32  masked_crc32c(data)         little-endian

with ``masked(crc) = ((crc >> 15) | (crc << 17)) + 0xa282ead8`` (mod 2**32). Both CRCs are always
checked here. CRC-32C comes from ``google-crc32c`` (C implementation).

The payload of an RLDS record is a ``tf.train.Example``. Its schema (TensorFlow's public
``core/example/example.proto`` and ``feature.proto``) is built below as a protobuf descriptor in a
private descriptor pool, so it never clashes with TensorFlow's or another package's copy::

    message BytesList { repeated bytes value = 1; }
    message FloatList { repeated float value = 1 [packed = true]; }
    message Int64List { repeated int64 value = 1 [packed = true]; }
    message Feature   { oneof kind { BytesList bytes_list = 1; FloatList float_list = 2; Int64List int64_list = 3; } }
    message Features  { map<string, Feature> feature = 1; }
    message Example   { Features features = 1; }
"""

from __future__ import annotations

import os
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, BinaryIO

import google_crc32c
import numpy as np

from sofdata.errors import SourceError

HEADER = 12  # uint64 length + uint32 masked crc of it
FOOTER = 4  # uint32 masked crc of the data
_MASK_DELTA = 0xA282EAD8
_RESYNC_WINDOW = 1 << 20
RESYNC_LIMIT = 256 << 20  # bytes searched for the next intact header after damaged framing
MAX_RECORD = (2 << 30) - 1  # protobuf parses no message of 2 GiB or more: a larger record is refused unread


class RecordError(SourceError):
    """A TFRecord record is damaged (CRC mismatch, truncated) or not an Example."""


def masked_crc(data: bytes | memoryview) -> int:
    crc = google_crc32c.value(bytes(data))
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def _header_ok(header: bytes) -> bool:
    return len(header) == HEADER and masked_crc(header[:8]) == struct.unpack("<I", header[8:12])[0]


@dataclass(frozen=True)
class Framing:
    """Where a shard's records are: (offset, payload length) each, and what broke the framing, if anything.

    ``problems`` holds (record index, offset, reason) for every place the framing was damaged; the
    index is the record that could not be framed there (its bytes are skipped up to the next intact
    header, found by searching for a header whose length CRC holds)."""

    records: tuple[tuple[int, int], ...]
    problems: tuple[tuple[int, int, str], ...]
    size: int


def _resync(f: BinaryIO, start: int, size: int) -> int | None:
    """Offset of the next plausible intact header at or after ``start`` (length CRC holds, the record fits
    in the file), or None within RESYNC_LIMIT bytes."""
    pos = start
    stop = min(size - HEADER - FOOTER, start + RESYNC_LIMIT)
    while pos <= stop:
        f.seek(pos)
        buf = f.read(min(_RESYNC_WINDOW, stop - pos) + HEADER)
        if len(buf) < HEADER:
            return None
        arr = np.frombuffer(buf, np.uint8)
        n = len(buf) - HEADER + 1
        lengths = np.lib.stride_tricks.sliding_window_view(arr, 8)[:n].copy().view("<u8").reshape(-1)
        fits = (lengths > 0) & (lengths <= np.uint64(size) - np.uint64(HEADER + FOOTER) - (np.arange(n, dtype=np.uint64) + np.uint64(pos)))
        for k in np.flatnonzero(fits):
            if _header_ok(buf[k : k + HEADER]):
                return pos + int(k)
        pos += n
    return None


def scan(path: Path) -> Framing:
    """Frame a shard by reading only its 12-byte headers (the payloads are seeked over, not read)."""
    size = os.path.getsize(path)
    records: list[tuple[int, int]] = []
    problems: list[tuple[int, int, str]] = []
    with open(path, "rb") as f:
        pos = 0
        while pos < size:
            f.seek(pos)
            header = f.read(HEADER)
            index = len(records) + len(problems)
            if len(header) < HEADER:
                problems.append((index, pos, (f"truncated shard: {size - pos} byte(s) at the end, less than a "
                                             "record header")))
                break
            (length,) = struct.unpack("<Q", header[:8])
            if not _header_ok(header):
                reason = "length CRC mismatch (damaged record header)"
            elif length > size - pos - HEADER - FOOTER:
                reason = (f"truncated shard: the record claims {length} bytes, {max(0, size - pos - HEADER - FOOTER)} "
                          "are left")
            else:
                records.append((pos, int(length)))
                pos += HEADER + int(length) + FOOTER
                continue
            nxt = _resync(f, pos + 1, size)
            if nxt is None:
                problems.append((index, pos, f"{reason}; no intact record after it ({size - pos} bytes lost)"))
                break
            problems.append((index, pos, f"{reason}; {nxt - pos} bytes skipped to the next intact record"))
            pos = nxt
    return Framing(tuple(records), tuple(problems), size)


def _record_length(f: BinaryIO, offset: int, size: int) -> int:
    """The payload length in the header at ``offset``, its CRC checked and its claim held to the file's size."""
    f.seek(offset)
    header = f.read(HEADER)
    if len(header) < HEADER:
        raise RecordError(f"truncated shard: no record header at offset {offset}")
    if not _header_ok(header):
        raise RecordError(f"length CRC mismatch at offset {offset} (damaged record header)")
    (length,) = struct.unpack("<Q", header[:8])
    if length > size - offset - HEADER - FOOTER:
        raise RecordError(f"truncated shard: the record at offset {offset} claims {length} bytes, "
                          f"{max(0, size - offset - HEADER - FOOTER)} are left")
    return int(length)


def read_record(f: BinaryIO, offset: int, size: int, check: Callable[[int], None] | None = None) -> bytes:
    """The payload of the record at ``offset``, both CRCs verified; ``check(length)`` may refuse it unread."""
    length = _record_length(f, offset, size)
    if check is not None:
        check(int(length))
    if length > MAX_RECORD:
        raise RecordError(f"the record at offset {offset} claims {length} bytes, more than a tf.train.Example can "
                          f"hold ({MAX_RECORD} bytes); not read")
    data = f.read(length)
    footer = f.read(FOOTER)
    if len(data) < length or len(footer) < FOOTER:
        raise RecordError(f"truncated shard: the record at offset {offset} is cut")
    if masked_crc(data) != struct.unpack("<I", footer)[0]:
        raise RecordError(f"data CRC mismatch (damaged record of {length} bytes at offset {offset})")
    return data


def record_stamp(f: BinaryIO, offset: int, size: int) -> str:
    """A cheap content stamp of the record at ``offset``: its length and stored data CRC (16 bytes read)."""
    length = _record_length(f, offset, size)
    f.seek(offset + HEADER + length)
    return f"{length}:{f.read(FOOTER).hex()}"


def iter_records(path: Path) -> Iterator[bytes]:
    """Every intact record of a shard, in order, both CRCs verified (the bare loop of the benchmark)."""
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        pos = 0
        while pos + HEADER + FOOTER <= size:
            data = read_record(f, pos, size)
            yield data
            pos += HEADER + len(data) + FOOTER


# --- tf.train.Example ------------------------------------------------------------------------------------

@lru_cache(maxsize=1)
def example_class() -> Any:
    """The ``tensorflow.Example`` message class, built from the schema above in a private pool."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fd = descriptor_pb2.FileDescriptorProto(name="sofdata/tf_example.proto", package="tensorflow", syntax="proto3")
    F = descriptor_pb2.FieldDescriptorProto

    def field(msg, name, number, ftype, label=F.LABEL_OPTIONAL, type_name="", oneof=None, packed=False):
        f = msg.field.add(name=name, number=number, type=ftype, label=label)
        if type_name:
            f.type_name = type_name
        if oneof is not None:
            f.oneof_index = oneof
        if packed:
            f.options.packed = True
        return f

    for name, ftype, packed in (("BytesList", F.TYPE_BYTES, False), ("FloatList", F.TYPE_FLOAT, True),
                                ("Int64List", F.TYPE_INT64, True)):
        field(fd.message_type.add(name=name), "value", 1, ftype, F.LABEL_REPEATED, packed=packed)
    feature = fd.message_type.add(name="Feature")
    feature.oneof_decl.add(name="kind")
    for number, (fname, tname) in enumerate((("bytes_list", "BytesList"), ("float_list", "FloatList"),
                                             ("int64_list", "Int64List")), start=1):
        field(feature, fname, number, F.TYPE_MESSAGE, type_name=f".tensorflow.{tname}", oneof=0)
    features = fd.message_type.add(name="Features")
    entry = features.nested_type.add(name="FeatureEntry")
    entry.options.map_entry = True
    field(entry, "key", 1, F.TYPE_STRING)
    field(entry, "value", 2, F.TYPE_MESSAGE, type_name=".tensorflow.Feature")
    field(features, "feature", 1, F.TYPE_MESSAGE, F.LABEL_REPEATED, type_name=".tensorflow.Features.FeatureEntry")
    field(fd.message_type.add(name="Example"), "features", 1, F.TYPE_MESSAGE, type_name=".tensorflow.Features")
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("tensorflow.Example"))


def parse_example(data: bytes) -> dict[str, tuple[str, Any]]:
    """Example bytes -> {feature key: (kind, values)}; kind is ``bytes`` (list of bytes), ``float``
    (float32 array) or ``int`` (int64 array). A feature with no kind set holds no values."""
    from google.protobuf.message import DecodeError

    msg = example_class()()
    try:
        msg.ParseFromString(data)
    except (DecodeError, ValueError, RuntimeError) as err:
        raise RecordError(f"not a tf.train.Example ({type(err).__name__}: {str(err)[:120]})") from None
    out: dict[str, tuple[str, Any]] = {}
    for key, feat in msg.features.feature.items():
        kind = feat.WhichOneof("kind")
        if kind == "bytes_list":
            out[key] = ("bytes", list(feat.bytes_list.value))
        elif kind == "float_list":
            out[key] = ("float", np.array(feat.float_list.value, dtype=np.float32))
        elif kind == "int64_list":
            out[key] = ("int", np.array(feat.int64_list.value, dtype=np.int64))
        else:
            out[key] = ("empty", [])
    return out


def serialize_example(features: dict[str, tuple[str, Any]]) -> bytes:
    """{key: (kind, values)} -> Example bytes, kind ``bytes`` | ``float`` | ``int`` (tests and tools)."""
    msg = example_class()()
    for key, (kind, values) in features.items():
        feat = msg.features.feature[key]
        if kind == "bytes":
            feat.bytes_list.value.extend(values)
        elif kind == "float":
            feat.float_list.value.extend(np.asarray(values, np.float32).reshape(-1).tolist())
        elif kind == "int":
            feat.int64_list.value.extend(np.asarray(values, np.int64).reshape(-1).tolist())
        else:
            raise ValueError(f"unknown feature kind {kind!r}")
    return msg.SerializeToString()


def frame_record(data: bytes) -> bytes:
    """One record's bytes with its TFRecord framing (what a TFRecord writer appends for ``data``)."""
    length = struct.pack("<Q", len(data))
    return length + struct.pack("<I", masked_crc(length)) + data + struct.pack("<I", masked_crc(data))
