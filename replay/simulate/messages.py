"""The ROS messages of a simulated session, built as rosbags message objects of a ROS 1 or ROS 2 typestore (their
field names differ: ``K`` / ``k``, the header's ``seq``) and serialized for the log writer."""

from __future__ import annotations

import struct
from typing import Any

import numpy as np
import numpy.typing as npt

from calibration.transforms import RigidTransform
from replay.simulate.config import F64
from virdo_est.render import CameraIntrinsics


def _stamp(ts: Any, t_ns: int) -> Any:
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)


def encode_compressed_depth(
    data: npt.NDArray[Any], encoding: str, *, depth_max_m: float = 10.0, quantisation: float = 100.0
) -> tuple[str, bytes]:
    """(format, data) of a ``sensor_msgs/CompressedImage`` as ``compressed_depth_image_transport`` writes it:
    a header of int32 format and two float32 parameters (A, B), then a 16-bit PNG. 16UC1: the millimetres, values
    above ``depth_max_m`` set to 0; 32FC1: q = A / depth + B truncated to uint16 with A = quantisation ·
    (quantisation + 1), B = 1 − A / depth_max_m, and 0 for no depth or beyond ``depth_max_m``."""
    import cv2

    if encoding == "32FC1":
        a = np.float32(quantisation * (quantisation + 1.0))
        b = np.float32(1.0 - a / np.float32(depth_max_m))
        d = np.asarray(data, dtype=np.float32)
        valid = np.isfinite(d) & (d < np.float32(depth_max_m)) & (d > 0)
        q = np.zeros(d.shape, dtype=np.uint16)
        q[valid] = (a / d[valid] + b).astype(np.uint16)
        header = struct.pack("<iff", 0, float(a), float(b))
    else:
        q = np.asarray(data, dtype=np.uint16).copy()
        q[q > np.uint16(min(depth_max_m * 1000.0, 65535))] = 0
        header = struct.pack("<iff", 0, 0.0, 0.0)
    ok, png = cv2.imencode(".png", q)
    if not ok:
        raise RuntimeError("cv2.imencode failed on a depth image")
    return f"{encoding}; compressedDepth png", header + png.tobytes()


class RosMessages:
    """Builds rosbags message objects for one typestore (ROS 1 or ROS 2 field names)."""

    def __init__(self, ros1: bool) -> None:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        self.ros1 = ros1
        if ros1:
            self.ts = get_typestore(Stores.ROS1_NOETIC)
            if "tf2_msgs/msg/TFMessage" not in self.ts.types:
                self.ts.register(
                    get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage")
                )
        else:
            self.ts = get_typestore(Stores.ROS2_HUMBLE)
        self._seq: dict[str, int] = {}
        T = self.ts.types
        self.Header, self.Image, self.CameraInfo = (
            T["std_msgs/msg/Header"],
            T["sensor_msgs/msg/Image"],
            T["sensor_msgs/msg/CameraInfo"],
        )
        self.Wrench, self.WrenchStamped, self.Vector3 = (
            T["geometry_msgs/msg/Wrench"],
            T["geometry_msgs/msg/WrenchStamped"],
            T["geometry_msgs/msg/Vector3"],
        )
        self.TF, self.TransformStamped, self.Transform = (
            T["tf2_msgs/msg/TFMessage"],
            T["geometry_msgs/msg/TransformStamped"],
            T["geometry_msgs/msg/Transform"],
        )
        self.Quaternion, self.ROI = T["geometry_msgs/msg/Quaternion"], T["sensor_msgs/msg/RegionOfInterest"]
        self.CompressedImage = T["sensor_msgs/msg/CompressedImage"]

    def header(self, key: str, stamp_ns: int, frame_id: str) -> Any:
        if self.ros1:
            seq = self._seq.get(key, 0)
            self._seq[key] = seq + 1
            return self.Header(seq=seq, stamp=_stamp(self.ts, stamp_ns), frame_id=frame_id)
        return self.Header(stamp=_stamp(self.ts, stamp_ns), frame_id=frame_id)

    def image(self, key: str, stamp_ns: int, frame_id: str, data: npt.NDArray[Any], encoding: str) -> Any:
        h, w = data.shape[:2]
        raw = np.ascontiguousarray(data)
        step = raw.strides[0]
        return self.Image(
            header=self.header(key, stamp_ns, frame_id),
            height=h,
            width=w,
            encoding=encoding,
            is_bigendian=0,
            step=step,
            data=raw.view(np.uint8).reshape(-1),
        )

    def compressed_depth(self, key: str, stamp_ns: int, frame_id: str, data: npt.NDArray[Any], encoding: str) -> Any:
        """A ``sensor_msgs/CompressedImage`` as ``compressed_depth_image_transport`` publishes a depth image."""
        fmt, payload = encode_compressed_depth(data, encoding)
        return self.CompressedImage(header=self.header(key, stamp_ns, frame_id), format=fmt,
                                    data=np.frombuffer(payload, dtype=np.uint8))

    def camera_info(self, key: str, stamp_ns: int, frame_id: str, K: CameraIntrinsics) -> Any:
        k = K.K.reshape(-1)
        P = np.zeros((3, 4))
        P[:, :3] = K.K
        kw: dict[str, Any] = {
            "header": self.header(key, stamp_ns, frame_id),
            "height": K.height,
            "width": K.width,
            "distortion_model": "plumb_bob",
            "binning_x": 0,
            "binning_y": 0,
            "roi": self.ROI(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
        }
        arrays = {"d": np.zeros(5), "k": k, "r": np.eye(3).reshape(-1), "p": P.reshape(-1)}
        for name, arr in arrays.items():
            kw[name.upper() if self.ros1 else name] = np.asarray(arr, dtype=np.float64)
        return self.CameraInfo(**kw)

    def wrench(self, key: str, stamp_ns: int, frame_id: str, w: F64) -> Any:
        V = self.Vector3
        return self.WrenchStamped(
            header=self.header(key, stamp_ns, frame_id),
            wrench=self.Wrench(
                force=V(x=float(w[0]), y=float(w[1]), z=float(w[2])),
                torque=V(x=float(w[3]), y=float(w[4]), z=float(w[5])),
            ),
        )

    def transform(self, key: str, stamp_ns: int, parent: str, child: str, T: F64) -> Any:
        pose = RigidTransform.from_matrix(T)
        q, t = pose.quaternion_xyzw, pose.translation
        return self.TransformStamped(
            header=self.header(key, stamp_ns, parent),
            child_frame_id=child,
            transform=self.Transform(
                translation=self.Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                rotation=self.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
            ),
        )

    def tf(self, transforms: list[Any]) -> Any:
        return self.TF(transforms=transforms)

    def joint_state(self, key: str, stamp_ns: int, q: F64) -> Any:
        names = [f"joint_{i + 1}" for i in range(len(q))]
        return self.ts.types["sensor_msgs/msg/JointState"](
            header=self.header(key, stamp_ns, ""),
            name=names,
            position=np.asarray(q, dtype=np.float64),
            velocity=np.zeros(len(q)),
            effort=np.zeros(len(q)),
        )

    def string(self, text: str) -> Any:
        return self.ts.types["std_msgs/msg/String"](data=text)

    def serialize(self, msg: Any, msgtype: str) -> bytes:
        if self.ros1:
            return bytes(self.ts.serialize_ros1(msg, msgtype))
        return bytes(self.ts.serialize_cdr(msg, msgtype))
