"""The layout of a recording: schemas, and conversions to and from messages (the topic and
frame names are `gta_core.names`).

This module is the contract between the recorder, the reader, the replay drivers and any
user tool that opens an episode in Foxglove or rerun. Images, calibration, transforms,
joint states and annotations use the Foxglove protobuf schemas so generic viewers draw
them; everything of our own (CAN frames, reasoning, chunks, guidance, events) is JSON with
a JSON Schema registered on the channel.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.JointState_pb2 import JointState
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.Point2_pb2 import Point2
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.TextAnnotation_pb2 import TextAnnotation
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from mcap_protobuf.schema import build_file_descriptor_set

from gta_core import names
from gta_core.messages import (
    STATE_NAMES,
    ActionChunk,
    ArmState,
    Box,
    CanFrame,
    Event,
    Frame,
    GuidanceEvent,
    Intrinsics,
    JointCommand,
    ReasoningState,
    frozen_array,
)

SCHEMA_VERSION = 1
"""Version of this layout, written into the `episode` metadata of every recording."""
SUPPORTED_SCHEMA_VERSIONS = frozenset({1})
"""Every layout version this code has written and can still read."""

EPISODE_METADATA = "episode"
ROLLOUT_KIND = "rollout"
"""The episode metadata `kind` of a `gta-app run` recording: the policy moved the arm."""
SUMMARY_METADATA = "recorder"


class CameraLike(Protocol):
    """What the recorder needs of a camera model (drivers.camera_model.CameraModel)."""

    name: str
    intrinsics: Intrinsics
    parent: str  # names.BASE_FRAME or names.FLANGE_FRAME
    T_parent_camera: np.ndarray  # 4x4, metres


def stream_topics(cameras: Iterable[str] = names.CAMERA_ROLES) -> frozenset[str]:
    """Topics that flow continuously, where a gap means lost data (not a quiet moment)."""
    streams = (names.ROBOT_STATE, names.ROBOT_COMMAND, names.CAN_RX, names.CAN_TX)
    return frozenset({*streams, *(names.image_topic(c) for c in cameras)})


# ---------------------------------------------------------------------------------------
# Schemas and channels

PROTOBUF = "protobuf"
JSON = "json"
JSONSCHEMA = "jsonschema"


def _object(properties: Mapping[str, Any], title: str) -> dict[str, Any]:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": dict(properties),
        "required": list(properties),
    }


_TIMINGS = {"type": "object", "additionalProperties": {"type": "number"}, "description": "milliseconds"}
_NULLABLE_STRING = {"type": ["string", "null"]}

JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    "gta_app.CanFrame": _object(
        {
            "id": {"type": "integer", "minimum": 0, "maximum": 0x1FFFFFFF},
            "data": {"type": "string", "pattern": "^([0-9a-f]{2})*$", "description": "payload bytes, hex"},
            "dlc": {"type": "integer", "minimum": 0, "maximum": 64},
        },
        "Raw CAN frame; the message log time is the frame's kernel stamp",
    ),
    "gta_app.Reasoning": _object(
        {
            "version": {"type": "integer"},
            "epoch": {"type": "integer"},
            "source_stamp_ns": {"type": "integer"},
            "instruction": {"type": "string", "description": "exactly as sent to the model"},
            "cot_text": {"type": "string"},
            "cot": {"type": ["object", "null"], "description": "the parsed chain of thought"},
            "timings": _TIMINGS,
        },
        "What the reasoner concluded about one primary frame",
    ),
    "gta_app.ActionChunk": _object(
        {
            "source_stamp_ns": {"type": "integer"},
            "reasoning_version": {"type": "integer"},
            "epoch": {"type": "integer"},
            "dt": {"type": "number", "description": "seconds between actions"},
            "actions": {
                "type": "array",
                "items": {"type": "array", "items": {"type": "number"}, "minItems": 7, "maxItems": 7},
                "description": "absolute targets: joint1..joint6 (rad), gripper (m)",
            },
            "timings": _TIMINGS,
        },
        "A chunk of absolute future targets; action k is due at source_stamp_ns + (k + 1) * dt",
    ),
    "gta_app.Guidance": _object(
        {
            "line": {"type": "string", "description": "the raw line or flag"},
            "parsed": {"type": ["object", "null"]},
            "applied": {"type": "boolean"},
            "error": _NULLABLE_STRING,
            "instruction": _NULLABLE_STRING,
        },
        "One operator line and what became of it",
    ),
    "gta_app.Event": _object(
        {"kind": {"type": "string"}, "message": {"type": "string"}},
        "Something an operator should know about",
    ),
}

PROTOBUF_TYPES: dict[str, Any] = {
    cls.DESCRIPTOR.full_name: cls
    for cls in (CompressedImage, CameraCalibration, FrameTransform, JointStates, ImageAnnotations)
}


@dataclass(frozen=True, slots=True)
class ChannelSpec:
    """How one topic is encoded: the schema name and its message encoding."""

    topic: str
    schema_name: str

    @property
    def message_encoding(self) -> str:
        return PROTOBUF if self.schema_name in PROTOBUF_TYPES else JSON


def camera_channel_specs(camera: str) -> tuple[ChannelSpec, ...]:
    return (
        ChannelSpec(names.image_topic(camera), "foxglove.CompressedImage"),
        ChannelSpec(names.calibration_topic(camera), "foxglove.CameraCalibration"),
    )


def channel_specs(cameras: Iterable[str] = names.CAMERA_ROLES) -> tuple[ChannelSpec, ...]:
    """Every channel of a recording, in registration order."""
    specs = [spec for camera in cameras for spec in camera_channel_specs(camera)]
    specs += [
        ChannelSpec(names.TF, "foxglove.FrameTransform"),
        ChannelSpec(names.ROBOT_STATE, "foxglove.JointStates"),
        ChannelSpec(names.ROBOT_COMMAND, "foxglove.JointStates"),
        ChannelSpec(names.CAN_RX, "gta_app.CanFrame"),
        ChannelSpec(names.CAN_TX, "gta_app.CanFrame"),
        ChannelSpec(names.REASONING, "gta_app.Reasoning"),
        ChannelSpec(names.ANNOTATIONS, "foxglove.ImageAnnotations"),
        ChannelSpec(names.CHUNK, "gta_app.ActionChunk"),
        ChannelSpec(names.GUIDANCE, "gta_app.Guidance"),
        ChannelSpec(names.EVENTS, "gta_app.Event"),
    ]
    return tuple(specs)


def schema_record(schema_name: str) -> tuple[str, bytes]:
    """(schema encoding, schema data) for a schema name, as MCAP stores it."""
    if schema_name in PROTOBUF_TYPES:
        return PROTOBUF, build_file_descriptor_set(PROTOBUF_TYPES[schema_name]).SerializeToString()
    return JSONSCHEMA, json.dumps(JSON_SCHEMAS[schema_name], sort_keys=True).encode()


# ---------------------------------------------------------------------------------------
# Shared helpers


def timestamp(stamp_ns: int) -> Timestamp:
    seconds, nanos = divmod(int(stamp_ns), 1_000_000_000)
    return Timestamp(seconds=seconds, nanos=nanos)


def timestamp_ns(ts: Timestamp) -> int:
    return ts.seconds * 1_000_000_000 + ts.nanos


def _jsonable(value: Any) -> Any:
    """json.dumps fallback for numpy values and nested containers of dataclasses."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (bytes, bytearray)):
        return bytes(value).hex()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    if isinstance(value, (set, frozenset)):
        return sorted(value)
    raise TypeError(f"cannot record a value of type {type(value).__name__} as JSON")


def dump_json(value: Mapping[str, Any]) -> bytes:
    return json.dumps(value, default=_jsonable, separators=(",", ":"), allow_nan=False).encode()


def load_json(data: bytes) -> dict[str, Any]:
    return json.loads(data)


# ---------------------------------------------------------------------------------------
# Images and cameras


def encode_frame(frame: Frame, jpeg_quality: int = 90) -> CompressedImage:
    """JPEG-encode an RGB frame (OpenCV wants BGR) into a Foxglove CompressedImage."""
    bgr = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR)  # SIMD; half the cost of encoding a reversed view
    ok, jpeg = cv2.imencode(".jpg", bgr, (cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)))
    if not ok:
        raise ValueError(f"JPEG encoding failed for {frame.camera} frame {frame.seq} of shape {frame.rgb.shape}")
    return CompressedImage(
        timestamp=timestamp(frame.stamp_ns),
        frame_id=names.camera_frame_id(frame.camera),
        data=jpeg.tobytes(),
        format="jpeg",
    )


def decode_frame(
    image: CompressedImage, camera: str, seq: int, *, stamp_ns: int | None = None, intrinsics: Intrinsics | None = None
) -> Frame:
    """Decode a recorded CompressedImage back into an RGB Frame (stamp from the image)."""
    bgr = cv2.imdecode(np.frombuffer(image.data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"cannot decode {image.format!r} image of {len(image.data)} bytes from {camera}")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    rgb.flags.writeable = False
    stamp = timestamp_ns(image.timestamp) if stamp_ns is None else stamp_ns
    return Frame(camera=camera, stamp_ns=stamp, seq=seq, rgb=rgb, intrinsics=intrinsics)


def calibration_message(camera: str, intrinsics: Intrinsics, stamp_ns: int) -> CameraCalibration:
    """Foxglove CameraCalibration of an unrectified monocular pinhole camera."""
    k = (intrinsics.fx, 0.0, intrinsics.cx, 0.0, intrinsics.fy, intrinsics.cy, 0.0, 0.0, 1.0)
    p = (intrinsics.fx, 0.0, intrinsics.cx, 0.0, 0.0, intrinsics.fy, intrinsics.cy, 0.0, 0.0, 0.0, 1.0, 0.0)
    return CameraCalibration(
        timestamp=timestamp(stamp_ns),
        frame_id=names.camera_frame_id(camera),
        width=intrinsics.width,
        height=intrinsics.height,
        distortion_model=intrinsics.distortion_model,
        D=intrinsics.distortion,
        K=k,
        R=(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0),
        P=p,
    )


def intrinsics_from_calibration(calibration: CameraCalibration) -> Intrinsics:
    k = calibration.K
    return Intrinsics(
        width=calibration.width,
        height=calibration.height,
        fx=k[0],
        fy=k[4],
        cx=k[2],
        cy=k[5],
        distortion_model=calibration.distortion_model,
        distortion=tuple(calibration.D),
    )


def _quaternion(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix (Shepperd's method, numerically safe everywhere)."""
    m = rotation
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0.0:
        s = 2.0 * math.sqrt(1.0 + trace)
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    return x / norm, y / norm, z / norm, w / norm


def _rotation(q: Quaternion) -> np.ndarray:
    x, y, z, w = q.x, q.y, q.z, q.w
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def transform_message(parent: str, child: str, pose: np.ndarray, stamp_ns: int) -> FrameTransform:
    """The pose of `child` in `parent` (4x4 homogeneous, metres) as a FrameTransform."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise ValueError(f"a transform needs a finite 4x4 pose, got shape {pose.shape}")
    x, y, z, w = _quaternion(pose[:3, :3])
    return FrameTransform(
        timestamp=timestamp(stamp_ns),
        parent_frame_id=parent,
        child_frame_id=child,
        translation=Vector3(x=pose[0, 3], y=pose[1, 3], z=pose[2, 3]),
        rotation=Quaternion(x=x, y=y, z=z, w=w),
    )


def pose_from_transform(transform: FrameTransform) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = _rotation(transform.rotation)
    t = transform.translation
    pose[:3, 3] = (t.x, t.y, t.z)
    return pose


# ---------------------------------------------------------------------------------------
# Arm


def joint_states(stamp_ns: int, q: np.ndarray, gripper_m: float, velocity: np.ndarray | None = None) -> JointStates:
    """joint1..joint6 (rad) then gripper (m), in that order."""
    values = [float(v) for v in q] + [float(gripper_m)]
    if len(values) != len(STATE_NAMES):
        raise ValueError(f"expected 6 joint values, got {len(values) - 1}")
    speeds = [float(v) for v in velocity] + [None] if velocity is not None else [None] * len(values)
    joints = [
        JointState(name=name, position=value, velocity=speed)
        for name, value, speed in zip(STATE_NAMES, values, speeds, strict=True)
    ]
    return JointStates(timestamp=timestamp(stamp_ns), joints=joints)


def state_message(state: ArmState) -> JointStates:
    return joint_states(state.stamp_ns, state.q, state.gripper_m, state.joint_velocity)


def command_message(command: JointCommand) -> JointStates:
    return joint_states(command.stamp_ns, command.q, command.gripper_m)


def _positions(message: JointStates) -> np.ndarray:
    names = tuple(joint.name for joint in message.joints)
    if names != STATE_NAMES:
        raise ValueError(f"joint states must name {STATE_NAMES} in order, got {names}")
    return np.array([joint.position for joint in message.joints])


def arm_state_from_message(message: JointStates) -> ArmState:
    """A recorded measured state; only positions and velocities are recorded, so the arm
    is reported enabled and fault-free (what it was while the state was being recorded)."""
    values = _positions(message)
    velocity = None
    if all(joint.HasField("velocity") for joint in message.joints[:6]):
        velocity = frozen_array([joint.velocity for joint in message.joints[:6]])
    return ArmState(
        stamp_ns=timestamp_ns(message.timestamp),
        q=frozen_array(values[:6]),
        gripper_m=float(values[6]),
        enabled=(True,) * len(STATE_NAMES),
        ctrl_mode=0,
        arm_status=0,
        joint_velocity=velocity,
    )


def command_from_message(message: JointStates) -> JointCommand:
    values = _positions(message)
    return JointCommand(stamp_ns=timestamp_ns(message.timestamp), q=frozen_array(values[:6]), gripper_m=float(values[6]))


def can_json(frame: CanFrame) -> bytes:
    """A CAN frame as compact JSON (hand-formatted: this runs ~8,000 times a second)."""
    return b'{"id":%d,"data":"%s","dlc":%d}' % (frame.arbitration_id, frame.data.hex().encode(), len(frame.data))


def can_from_json(data: bytes, stamp_ns: int, direction: str) -> CanFrame:
    value = load_json(data)
    payload = bytes.fromhex(value["data"])
    if len(payload) != value["dlc"]:
        raise ValueError(f"CAN frame 0x{value['id']:X}: dlc {value['dlc']} but {len(payload)} data bytes")
    return CanFrame(stamp_ns=stamp_ns, arbitration_id=value["id"], data=payload, direction=direction)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------
# Policy, operator and events


def reasoning_json(state: ReasoningState) -> bytes:
    """Everything but the features (device tensors, large, and recomputable)."""
    cot = state.cot
    if dataclasses.is_dataclass(cot) and not isinstance(cot, type):
        cot = dataclasses.asdict(cot)
    return dump_json(
        {
            "version": state.version,
            "epoch": state.epoch,
            "source_stamp_ns": state.source_stamp_ns,
            "instruction": state.instruction,
            "cot_text": state.cot_text,
            "cot": cot,
            "timings": dict(state.timings),
        }
    )


def chunk_json(chunk: ActionChunk) -> bytes:
    return dump_json(
        {
            "source_stamp_ns": chunk.source_stamp_ns,
            "reasoning_version": chunk.reasoning_version,
            "epoch": chunk.epoch,
            "dt": chunk.dt,
            "actions": np.asarray(chunk.actions, dtype=np.float64).tolist(),
            "timings": dict(chunk.timings),
        }
    )


def chunk_from_json(data: bytes) -> ActionChunk:
    value = load_json(data)
    actions = frozen_array(value["actions"]).reshape(-1, len(STATE_NAMES))
    return ActionChunk(
        source_stamp_ns=value["source_stamp_ns"],
        reasoning_version=value["reasoning_version"],
        epoch=value["epoch"],
        dt=value["dt"],
        actions=actions,
        timings=value["timings"],
    )


def guidance_json(event: GuidanceEvent) -> bytes:
    return dump_json(
        {
            "line": event.line,
            "parsed": None if event.parsed is None else dict(event.parsed),
            "applied": event.applied,
            "error": event.error,
            "instruction": event.instruction,
        }
    )


def guidance_from_json(data: bytes, stamp_ns: int) -> GuidanceEvent:
    value = load_json(data)
    return GuidanceEvent(
        stamp_ns=stamp_ns,
        line=value["line"],
        parsed=value["parsed"],
        applied=value["applied"],
        error=value["error"],
        instruction=value["instruction"],
    )


def event_json(event: Event) -> bytes:
    return dump_json({"kind": event.kind, "message": event.message})


def event_from_json(data: bytes, stamp_ns: int) -> Event:
    value = load_json(data)
    return Event(stamp_ns=stamp_ns, kind=value["kind"], message=value["message"])


# ---------------------------------------------------------------------------------------
# Image annotations

RGBA = tuple[float, float, float, float]
"""A colour, each channel 0..1."""

COLORS: dict[str, RGBA] = {
    "cot": (0.2, 0.8, 1.0, 1.0),
    "affordance": (1.0, 0.85, 0.1, 1.0),
    "path": (0.3, 1.0, 0.3, 1.0),
    "guidance": (1.0, 0.3, 0.8, 1.0),
}


def _color(rgba: RGBA) -> Color:
    r, g, b, a = rgba
    return Color(r=r, g=g, b=b, a=a)


def annotations_message(
    stamp_ns: int,
    *,
    boxes: Sequence[tuple[Box, RGBA]] = (),
    points: Sequence[tuple[tuple[float, float], RGBA, str | None]] = (),
    paths: Sequence[tuple[Sequence[tuple[float, float]], RGBA]] = (),
    thickness: float = 2.0,
) -> ImageAnnotations:
    """Boxes (as closed loops, labelled with their phrase), points (labelled when a label is
    given) and paths (open strips), all in primary-image pixels."""
    stamp = timestamp(stamp_ns)
    shapes: list[PointsAnnotation] = []
    texts: list[TextAnnotation] = []

    def label(text: str | None, x: float, y: float, rgba: RGBA) -> None:
        if text:
            texts.append(
                TextAnnotation(
                    timestamp=stamp, position=Point2(x=x, y=y), text=text, font_size=14.0,
                    text_color=_color(rgba), background_color=Color(r=0.0, g=0.0, b=0.0, a=0.6),
                )
            )

    for box, rgba in boxes:
        corners = ((box.x1, box.y1), (box.x2, box.y1), (box.x2, box.y2), (box.x1, box.y2))
        shapes.append(
            PointsAnnotation(
                timestamp=stamp, type=PointsAnnotation.LINE_LOOP, points=[Point2(x=x, y=y) for x, y in corners],
                outline_color=_color(rgba), thickness=thickness,
            )
        )
        label(box.phrase, box.x1, box.y1 - 4.0, rgba)
    for (x, y), rgba, text in points:
        shapes.append(
            PointsAnnotation(
                timestamp=stamp, type=PointsAnnotation.POINTS, points=[Point2(x=x, y=y)],
                outline_color=_color(rgba), fill_color=_color(rgba), thickness=3.0 * thickness,
            )
        )
        label(text, x + 6.0, y - 6.0, rgba)
    for path, rgba in paths:
        if len(path) < 2:
            raise ValueError(f"a path needs at least two points, got {len(path)}")
        shapes.append(
            PointsAnnotation(
                timestamp=stamp, type=PointsAnnotation.LINE_STRIP, points=[Point2(x=x, y=y) for x, y in path],
                outline_color=_color(rgba), thickness=thickness,
            )
        )
    return ImageAnnotations(timestamp=stamp, points=shapes, texts=texts)
