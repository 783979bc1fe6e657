"""ROS 2 over Zenoh without ROS: rmw_zenoh's wire format, for the few messages the robot speaks.

rmw_zenoh (ros2/rmw_zenoh docs/design.md; Jazzy >= 0.2.4, Kilted, Rolling >= 0.6) maps a ROS 2 topic
onto plain Zenoh, so any Zenoh session that follows these rules is a ROS 2 node to the ROS graph:

- a topic's samples travel on ``<domain_id>/<fully qualified name>/<DDS type name>/<type hash>``,
  e.g. ``0/robot1/chatter/std_msgs::msg::dds_::String_/RIHS01_df66...`` (``topic_key``); the type hash
  is REP-2016's RIHS01 of the type description (``TYPE_HASHES``, checked against ``rosbags`` in the
  tests), so a type that differs by one field never matches;
- each sample carries a 33-byte attachment: int64 sequence number, int64 source timestamp (ns since
  the epoch), one byte GID length (16), the 16-byte publisher GID, little-endian (``Attachment``);
- the payload is CDR, little-endian, after the 4-byte encapsulation header ``00 01 00 00``;
- every node and entity declares a liveliness token under the hermetic ``@ros2_lv`` prefix:
  ``@ros2_lv/<domain>/<session id>/<node id>/<entity id>/<NN|MP|MS|SS|SC>/<enclave>/<namespace>/
  <node>[/<topic>/<type>/<hash>/<qos>]``, names mangled with ``/`` -> ``%`` and ``%`` for an empty one
  (``node_token``, ``entity_token``); ``ros2 topic list`` finds the robot's topics through them.

The CDR here is written by hand for the fixed shapes of geometry_msgs/msg/Twist, nav_msgs/msg/Odometry
and diagnostic_msgs/msg/DiagnosticStatus (``CdrWriter``: align each primitive to its size from the
start of the body; a string is a uint32 length counting its NUL, its bytes and the NUL), a few
microseconds each; the tests hold every encoding byte-equal to ``rosbags.serialize_cdr`` and decode
what rosbags writes. No I/O here and no clock: ``wmr_hil.nodes.ros2_bridge`` does those.
"""

from __future__ import annotations

import math
import struct
from typing import NamedTuple

from wmr_hil.errors import MessageError

#: CDR little-endian encapsulation (representation id CDR_LE, options 0).
CDR_LE_HEADER = b"\x00\x01\x00\x00"

#: RIHS01 type hashes (REP-2016) of the types spoken here, identical in Jazzy, Kilted and Rolling;
#: tests/nodes/test_ros2_bridge.py recomputes each with rosbags' typestores.
TYPE_HASHES = {
    "geometry_msgs/msg/Twist": "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
    "nav_msgs/msg/Odometry": "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "diagnostic_msgs/msg/DiagnosticStatus": "RIHS01_b0e3e692ea2d54a8af2f4ef1930e81556a2db55216b771f8a7d2724ed47bf0e4",
    "std_msgs/msg/String": "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
}

#: Liveliness entity kinds.
NODE, PUBLISHER, SUBSCRIPTION = "NN", "MP", "MS"

#: diagnostic_msgs/msg/DiagnosticStatus levels.
DIAG_OK, DIAG_WARN, DIAG_ERROR, DIAG_STALE = 0, 1, 2, 3


def dds_type_name(ros_type: str) -> str:
    """``geometry_msgs/msg/Twist`` -> ``geometry_msgs::msg::dds_::Twist_``: the name rmw_zenoh puts in keys."""
    package, kind, name = ros_type.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def type_hash(ros_type: str) -> str:
    try:
        return TYPE_HASHES[ros_type]
    except KeyError as err:
        raise MessageError(f"no type hash for {ros_type}: only {sorted(TYPE_HASHES)}") from err


def fully_qualified(namespace: str, topic: str) -> str:
    """The topic's fully qualified name: ``/ns/topic`` (a topic starting with ``/`` is absolute)."""
    if topic.startswith("/"):
        return topic
    ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
    return f"{ns}/{topic}"


def topic_key(domain_id: int, fq_name: str, ros_type: str, hash_: str | None = None) -> str:
    """The data key expression of a topic: ``<domain>/<fq name without leading />/<DDS type>/<hash>``."""
    return f"{domain_id}/{fq_name.strip('/')}/{dds_type_name(ros_type)}/{hash_ or type_hash(ros_type)}"


def mangle(name: str) -> str:
    """A name inside a liveliness token: every ``/`` as ``%``; an empty name is ``%``."""
    return name.replace("/", "%") if name else "%"


def qos_keyexpr(depth: int = 10, best_effort: bool = False) -> str:
    """rmw_zenoh's compact QoS (``qos_to_keyexpr``): ``reliability:durability:history,depth:deadline:
    lifespan:liveliness``, each left empty at its default; RELIABLE, VOLATILE, KEEP_LAST(depth)."""
    return f"{'2' if best_effort else ''}::,{depth}:,:,:,,"


def node_token(domain_id: int, session_id: str, node_id: int, namespace: str, node: str, enclave: str = "") -> str:
    """A node's liveliness token: ``@ros2_lv/<domain>/<session>/<node id>/<node id>/NN/<enclave>/<ns>/<node>``."""
    return f"@ros2_lv/{domain_id}/{session_id}/{node_id}/{node_id}/{NODE}/{mangle(enclave)}/{mangle(namespace)}/{node}"


def entity_token(
    domain_id: int,
    session_id: str,
    node_id: int,
    entity_id: int,
    kind: str,
    namespace: str,
    node: str,
    fq_name: str,
    ros_type: str,
    qos: str,
    enclave: str = "",
) -> str:
    """A publisher's (MP) or subscription's (MS) liveliness token."""
    return (
        f"@ros2_lv/{domain_id}/{session_id}/{node_id}/{entity_id}/{kind}/{mangle(enclave)}/{mangle(namespace)}/"
        f"{node}/{mangle(fq_name)}/{dds_type_name(ros_type)}/{type_hash(ros_type)}/{qos}"
    )


class Attachment(NamedTuple):
    """rmw_zenoh's attachment of every sample: 33 bytes, little-endian."""

    sequence: int  # int64, per publisher from 1
    timestamp_ns: int  # int64, source time, ns since the epoch
    gid: bytes  # the publisher's 16-byte GID

    WIRE = struct.Struct("<qqB16s")

    def encode(self) -> bytes:
        if len(self.gid) != 16:
            raise MessageError(f"Attachment: a GID is 16 bytes, got {len(self.gid)}")
        return self.WIRE.pack(self.sequence, self.timestamp_ns, 16, self.gid)

    @classmethod
    def decode(cls, data: bytes) -> Attachment:
        if len(data) != cls.WIRE.size:
            raise MessageError(f"Attachment: {len(data)} bytes, rmw_zenoh's is {cls.WIRE.size}")
        sequence, stamp, gid_len, gid = cls.WIRE.unpack(data)
        if gid_len != 16:
            raise MessageError(f"Attachment: GID length {gid_len}, expected 16")
        return cls(sequence, stamp, gid)


class CdrWriter:
    """CDR (XCDR1) little-endian: each primitive aligned to its own size, from the body's start."""

    def __init__(self) -> None:
        self._body = bytearray()

    def _align(self, size: int) -> None:
        self._body.extend(b"\0" * (-len(self._body) % size))

    def pack(self, fmt: str, *values: float | int) -> CdrWriter:
        """Values of one primitive type (``fmt`` one struct code repeated: "d", "3d", "i", "I", "B")."""
        item = struct.calcsize("<" + fmt[-1])
        self._align(item)
        self._body.extend(struct.pack("<" + fmt, *values))
        return self

    def string(self, text: str) -> CdrWriter:
        data = text.encode("utf-8") + b"\0"
        self.pack("I", len(data))
        self._body.extend(data)
        return self

    def bytes(self) -> bytes:
        return CDR_LE_HEADER + bytes(self._body)


class Twist(NamedTuple):
    """geometry_msgs/msg/Twist: linear and angular velocity (m/s, rad/s) in the robot's frame."""

    linear_x: float = 0.0
    linear_y: float = 0.0
    linear_z: float = 0.0
    angular_x: float = 0.0
    angular_y: float = 0.0
    angular_z: float = 0.0

    WIRE = struct.Struct("<4s6d")  # header, then six float64: aligned at 0 of the body, no padding

    def encode(self) -> bytes:
        return self.WIRE.pack(CDR_LE_HEADER, *self)

    @classmethod
    def decode(cls, payload: bytes) -> Twist:
        """A Twist from CDR; MessageError for another size, big-endian CDR or a non-finite value."""
        if len(payload) != cls.WIRE.size:
            raise MessageError(f"Twist: {len(payload)} bytes, a CDR Twist is {cls.WIRE.size}")
        header, *values = cls.WIRE.unpack(payload)
        if header != CDR_LE_HEADER:
            raise MessageError(f"Twist: encapsulation {header.hex()}, only CDR little-endian (00010000) is read")
        if not all(math.isfinite(v) for v in values):
            raise MessageError("Twist: a component is NaN or infinite")
        return cls(*values)


def stamp_parts(stamp_ns: int) -> tuple[int, int]:
    """builtin_interfaces/msg/Time (int32 sec, uint32 nanosec) of a stamp in ns."""
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    return sec, nanosec


def odometry_cdr(
    stamp_ns: int,
    frame_id: str,
    child_frame_id: str,
    x: float,
    y: float,
    theta: float,
    v: float,
    w: float,
    pose_covariance: tuple[float, ...] = (0.0,) * 36,
    twist_covariance: tuple[float, ...] = (0.0,) * 36,
) -> bytes:
    """nav_msgs/msg/Odometry of a planar pose (x, y, theta about z) and twist (v along x, w about z).

    The orientation is the unit quaternion of a rotation by theta about z: (0, 0, sin(theta/2),
    cos(theta/2)). A covariance of zeros means "unknown" in ROS."""
    sec, nanosec = stamp_parts(stamp_ns)
    half = theta / 2.0
    return (
        CdrWriter()
        .pack("i", sec)
        .pack("I", nanosec)
        .string(frame_id)
        .string(child_frame_id)
        .pack("3d", x, y, 0.0)
        .pack("4d", 0.0, 0.0, math.sin(half), math.cos(half))
        .pack("36d", *pose_covariance)
        .pack("3d", v, 0.0, 0.0)
        .pack("3d", 0.0, 0.0, w)
        .pack("36d", *twist_covariance)
        .bytes()
    )


def diagnostic_status_cdr(level: int, name: str, message: str, hardware_id: str, values: dict[str, str]) -> bytes:
    """diagnostic_msgs/msg/DiagnosticStatus: a level, three strings and key/value pairs (strings)."""
    writer = CdrWriter().pack("B", level).string(name).string(message).string(hardware_id).pack("I", len(values))
    for key, value in values.items():
        writer.string(key).string(value)
    return writer.bytes()
