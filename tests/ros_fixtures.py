"""ROS 1/2 bags and MCAP files written with the formats' own writers (rosbags, mcap, mcap_ros2)."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import cv2
import numpy as np
from rosbags.typesys import Stores, get_typestore

TS1 = get_typestore(Stores.ROS1_NOETIC)
TS2 = get_typestore(Stores.ROS2_HUMBLE)


def smooth_rgb(i: int, h: int = 24, w: int = 32) -> np.ndarray:
    """A smooth RGB frame that encodes its index (JPEG-friendly)."""
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = 200
    img[..., 1] = (xx * 4 + i * 3) % 256
    img[..., 2] = (yy * 4) % 256
    return img


RED = np.zeros((24, 32, 3), np.uint8)
RED[..., 0] = 255


def _header(ts, t: float, seq: int | None = None):
    Time = ts.types["builtin_interfaces/msg/Time"]
    Header = ts.types["std_msgs/msg/Header"]
    stamp = Time(sec=int(t), nanosec=int(round((t - int(t)) * 1e9)))
    if seq is not None:
        return Header(seq=seq, stamp=stamp, frame_id="cam")
    return Header(stamp=stamp, frame_id="cam")


def image_msg(ts, img: np.ndarray, t: float, encoding: str = "rgb8", pad: int = 0, seq: int | None = None):
    Image = ts.types["sensor_msgs/msg/Image"]
    h, w = img.shape[:2]
    if encoding == "bgr8":
        body = img[..., ::-1]
    elif encoding == "mono8":
        body = img[..., :1]
    elif encoding == "rgba8":
        body = np.concatenate([img, np.full((h, w, 1), 255, np.uint8)], 2)
    else:
        body = img
    ch = body.shape[2]
    rows = np.zeros((h, w * ch + pad), np.uint8)
    rows[:, : w * ch] = body.reshape(h, -1)
    return Image(header=_header(ts, t, seq), height=h, width=w, encoding=encoding, is_bigendian=0,
                 step=w * ch + pad, data=rows.reshape(-1))


def compressed_msg(ts, img: np.ndarray, t: float, fmt: str = "jpeg", seq: int | None = None, corrupt: bool = False):
    Compressed = ts.types["sensor_msgs/msg/CompressedImage"]
    ext = ".png" if "png" in fmt else ".jpg"
    ok, buf = cv2.imencode(ext, img[..., ::-1])
    data = np.frombuffer(buf.tobytes() if not corrupt else b"\xff\xd8garbage" * 10, np.uint8)
    return Compressed(header=_header(ts, t, seq), format=fmt, data=data)


def twist_msg(ts, vx: float):
    Twist, Vector3 = ts.types["geometry_msgs/msg/Twist"], ts.types["geometry_msgs/msg/Vector3"]
    return Twist(linear=Vector3(x=vx, y=0.0, z=0.0), angular=Vector3(x=0.0, y=0.0, z=-vx))


def write_ros1(path: Path, times: list[float], encoding: str = "bgr8", pad: int = 0, action_times: list[float] | None = None):
    from rosbags.rosbag1 import Writer

    with Writer(path) as w:
        conn = w.add_connection("/cam/image", "sensor_msgs/msg/Image", typestore=TS1)
        for i, t in enumerate(times):
            msg = image_msg(TS1, smooth_rgb(i), t, encoding, pad, seq=i)
            w.write(conn, int(t * 1e9), TS1.serialize_ros1(msg, "sensor_msgs/msg/Image"))
        if action_times:
            aconn = w.add_connection("/cmd_vel", "geometry_msgs/msg/Twist", typestore=TS1)
            for j, t in enumerate(action_times):
                w.write(aconn, int(t * 1e9), TS1.serialize_ros1(twist_msg(TS1, float(j)), "geometry_msgs/msg/Twist"))


def write_ros2(path: Path, times: list[float], storage: str = "sqlite3", compressed: bool = False,
               corrupt_index: int | None = None, red: bool = False, extra_image_topic: bool = False):
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
    with Writer(path, version=9, storage_plugin=plugin) as w:
        kind = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
        conn = w.add_connection("/cam", kind, typestore=TS2)
        other = w.add_connection("/cam2", "sensor_msgs/msg/Image", typestore=TS2) if extra_image_topic else None
        for i, t in enumerate(times):
            img = RED if red else smooth_rgb(i)
            if compressed:
                msg = compressed_msg(TS2, img, t, "png" if red else "jpeg", corrupt=i == corrupt_index)
            else:
                msg = image_msg(TS2, img, t, "rgb8")
            w.write(conn, int(t * 1e9), TS2.serialize_cdr(msg, kind))
            if other is not None:
                w.write(other, int(t * 1e9), TS2.serialize_cdr(image_msg(TS2, img, t), "sensor_msgs/msg/Image"))


def write_mcap_ros2(path: Path, times: list[float], encoding: str = "bgr8", pad: int = 0, png: bool = False):
    """ROS 2 channels through mcap_ros2.writer: a raw Image topic (padded step) and a CompressedImage one."""
    from mcap_ros2.writer import Writer

    with open(path, "wb") as f:
        w = Writer(output=f)
        img_schema = w.register_msgdef("sensor_msgs/msg/Image", TS2.generate_msgdef("sensor_msgs/msg/Image", ros_version=2)[0])
        cmp_schema = w.register_msgdef("sensor_msgs/msg/CompressedImage",
                                       TS2.generate_msgdef("sensor_msgs/msg/CompressedImage", ros_version=2)[0])
        for i, t in enumerate(times):
            img = RED if png else smooth_rgb(i)
            h, wd = img.shape[:2]
            body = img[..., ::-1] if encoding == "bgr8" else img
            rows = np.zeros((h, wd * 3 + pad), np.uint8)
            rows[:, : wd * 3] = body.reshape(h, -1)
            stamp = {"sec": int(t), "nanosec": int(round((t - int(t)) * 1e9))}
            w.write_message(topic="/raw", schema=img_schema, message={
                "header": {"stamp": stamp, "frame_id": "cam"}, "height": h, "width": wd, "encoding": encoding,
                "is_bigendian": 0, "step": wd * 3 + pad, "data": rows.tobytes()}, log_time=int(t * 1e9),
                publish_time=int(t * 1e9), sequence=i)
            ok, buf = cv2.imencode(".png" if png else ".jpg", img[..., ::-1])
            w.write_message(topic="/compressed", schema=cmp_schema, message={
                "header": {"stamp": stamp, "frame_id": "cam"}, "format": "png" if png else "rgb8; jpeg compressed bgr8",
                "data": buf.tobytes()}, log_time=int(t * 1e9), publish_time=int(t * 1e9), sequence=i)
        w.finish()


def write_mcap_foxglove_json(path: Path, times: list[float], raw: bool = False):
    from mcap.well_known import MessageEncoding, SchemaEncoding
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="sofdata-tests")
        name = "foxglove.RawImage" if raw else "foxglove.CompressedImage"
        sid = w.register_schema(name, SchemaEncoding.JSONSchema, json.dumps({"type": "object"}).encode())
        cid = w.register_channel("/fox", MessageEncoding.JSON, sid)
        for i, t in enumerate(times):
            img = smooth_rgb(i)
            ts = {"sec": int(t), "nsec": int(round((t - int(t)) * 1e9))}
            if raw:
                msg = {"timestamp": ts, "frame_id": "cam", "width": 32, "height": 24, "encoding": "rgb8", "step": 96,
                       "data": base64.b64encode(img.tobytes()).decode()}
            else:
                ok, buf = cv2.imencode(".png", img[..., ::-1])
                msg = {"timestamp": ts, "frame_id": "cam", "format": "png", "data": base64.b64encode(buf.tobytes()).decode()}
            w.add_message(cid, log_time=int(t * 1e9), data=json.dumps(msg).encode(), publish_time=int(t * 1e9), sequence=i)
        w.finish()


def write_mcap_foxglove_protobuf(path: Path, times: list[float]):
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from mcap_protobuf.writer import Writer

    with open(path, "wb") as f, Writer(f) as w:
        for i, t in enumerate(times):
            ok, buf = cv2.imencode(".png", smooth_rgb(i)[..., ::-1])
            msg = CompressedImage(frame_id="cam", format="png", data=buf.tobytes())
            msg.timestamp.seconds, msg.timestamp.nanos = int(t), int(round((t - int(t)) * 1e9))
            w.write_message("/fox_pb", msg, log_time=int(t * 1e9), publish_time=int(t * 1e9))
