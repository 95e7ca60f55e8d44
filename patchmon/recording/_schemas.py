"""Format constants, topic names and the JSON / protobuf schemas of a recording."""

from __future__ import annotations

import importlib.util
import math
import struct
from typing import Any

from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.writer import CompressionType
from mcap_protobuf.schema import build_file_descriptor_set

FORMAT_VERSION = 1
CELL_METADATA = "patchmon.cell"
EPISODE_METADATA = "patchmon.episode"

TOPIC_FRAME = "/frame"
TOPIC_TRUTH = "/truth"
IMAGE_SCHEMA = "foxglove.CompressedImage"
HEADER_SCHEMA = "patchmon.FrameHeader"
JOINT_SCHEMA = "patchmon.JointState"
POLICY_SCHEMA = "patchmon.PolicyContext"
TRUTH_SCHEMA = "patchmon.FrameTruth"
JOINT_NAMES: tuple[str, ...] = (
    "joint1",
    "joint2",
    "joint3",
    "joint4",
    "joint5",
    "joint6",
    "gripper",
)
IMAGE_FORMATS = ("jpeg", "png")

_MAGIC = struct.pack("<8B", 137, 77, 67, 65, 80, 48, 13, 10)
_FOOTER_LEN = 1 + 8 + 8 + 8 + 4
"""Footer record: opcode, length, summary_start, summary_offset_start, summary_crc."""
_MAX_RECORD = 1 << 30
"""Largest record the reader loads (a corrupt length field must not exhaust memory)."""
_MAX_SEQ = 2**32
"""``seq`` travels in the MCAP message sequence field (uint32)."""

_NONFINITE_OUT = {"nan": "NaN", "inf": "Infinity", "-inf": "-Infinity"}
_NONFINITE_IN = {"NaN": math.nan, "Infinity": math.inf, "-Infinity": -math.inf}

_NUMBER = {"type": ["number", "string"], "description": "non-finite values as 'NaN'/'Infinity'"}
_TIME = {
    "type": "object",
    "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
}
_STAMP = {"seq": {"type": "integer"}, "t": _NUMBER, "timestamp": _TIME}
_ARRAY7 = {"type": "array", "items": _NUMBER, "minItems": 7, "maxItems": 7}
JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    HEADER_SCHEMA: {
        "title": HEADER_SCHEMA,
        "type": "object",
        "properties": {
            **_STAMP,
            "index": {"type": "integer", "description": "frames written before this one"},
            "cameras": {"type": "array", "items": {"type": "string"}},
            "wrist": {"type": "array", "items": {"type": "string"}},
            "arms": {"type": "array", "items": {"type": "string"}},
            "policy": {"type": "array", "items": {"type": "string"}},
            "truth": {"type": "boolean"},
            "topics": {"type": "array", "items": {"type": "string"}},
            "scene": {
                "type": "array",
                "items": {"type": "string"},
                "description": "the frame's Foxglove scene topics, written after its own",
            },
        },
    },
    JOINT_SCHEMA: {
        "title": JOINT_SCHEMA,
        "type": "object",
        "properties": {
            **_STAMP,
            "name": {"type": "array", "items": {"type": "string"}},
            "position": _ARRAY7,
            "effort": _ARRAY7,
            "gripper_effort": _NUMBER,
        },
    },
    POLICY_SCHEMA: {
        "title": POLICY_SCHEMA,
        "type": "object",
        "properties": {
            **_STAMP,
            "policy_id": {"type": "string"},
            "chunk_step": {"type": "integer"},
            "paused": {"type": "boolean"},
            "chunk": {"type": "array", "items": _ARRAY7},
            "samples": {"type": ["array", "null"], "items": {"type": "array", "items": _ARRAY7}},
            "samples_seq": {
                "type": "integer",
                "description": "seq of the frame whose message holds these samples",
            },
            "embedding": {
                "type": ["array", "null"],
                "items": _NUMBER,
                "description": "the policy's observation embedding at its last re-plan (stored "
                "with the samples; absent for a policy without one)",
            },
            "sample_ends": {
                "type": ["array", "null"],
                "items": _ARRAY7,
                "description": "the last row of every chunk sampled at the last re-plan (for "
                "the action-chunk entropy; stored with the samples; absent where not given)",
            },
        },
    },
    TRUTH_SCHEMA: {
        "title": TRUTH_SCHEMA,
        "type": "object",
        "properties": {
            **_STAMP,
            "scenario": {"type": "string"},
            "target_arm": {"type": ["string", "null"]},
            "arms": {"type": "object", "additionalProperties": {"type": "object"}},
        },
    },
}


def _image_topic(camera: str) -> str:
    return f"/cam/{camera}"


def _joint_topic(arm: str) -> str:
    return f"/arm/{arm}/joint_state"


def _policy_topic(arm: str) -> str:
    return f"/policy/{arm}"


JSON_SCHEMAS["patchmon.RobotDescription"] = {
    "title": "patchmon.RobotDescription",
    "type": "object",
    "properties": {"data": {"type": "string", "description": "URDF XML of the whole cell"}},
}


TOPIC_TF = "/tf"
TOPIC_ROBOT = "/robot_description"
TOPIC_CORRIDOR = "/top/corridor"
TOPIC_EVIDENCE = "/top/evidence_region"


def _is_scene(topic: str) -> bool:
    """A topic of the Foxglove scene (``_foxglove``): derived data the reader skips."""
    return topic in (TOPIC_TF, TOPIC_ROBOT, TOPIC_CORRIDOR, TOPIC_EVIDENCE) or topic.startswith(
        ("/scene/", "/calibration/")
    )


def _is_builtin(topic: str) -> bool:
    return topic in (TOPIC_FRAME, TOPIC_TRUTH) or topic.startswith(("/cam/", "/arm/", "/policy/"))


def _compression() -> CompressionType:
    if importlib.util.find_spec("zstandard") is not None:
        return CompressionType.ZSTD
    if importlib.util.find_spec("lz4") is not None:
        return CompressionType.LZ4
    return CompressionType.NONE


_IMAGE_SCHEMA_DATA: bytes | None = None


def _image_schema_data() -> bytes:
    global _IMAGE_SCHEMA_DATA
    if _IMAGE_SCHEMA_DATA is None:
        _IMAGE_SCHEMA_DATA = build_file_descriptor_set(CompressedImage).SerializeToString()
    return _IMAGE_SCHEMA_DATA
