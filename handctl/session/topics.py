"""Standard topic names of a handctl session.

Topics are free strings chosen by the recorder; these are the ones the simulated and real rigs
use, so that calibration, training and evaluation find their streams. Everything under
``/truth/`` exists only in simulated sessions and may be read only by evaluation and tests
(the no-leak rule, docs/conventions.md §7).
"""

from __future__ import annotations

import re

__all__ = [
    "COLOR_IMAGE",
    "COLOR_INFO",
    "DEPTH_IMAGE",
    "DEPTH_INFO",
    "FUSION_HAND_ALPHA",
    "FUSION_HAND_ANGLES",
    "FUSION_HAND_JOINTS",
    "FUSION_HAND_POSITION",
    "FUSION_PREFIX",
    "GLOVE_RAW",
    "IMU_BOARD",
    "IMU_FOREARM",
    "IMU_HEAD",
    "IMU_TOPICS",
    "IMU_UPPER_ARM",
    "TRUTH_HAND_ANGLES",
    "TRUTH_HAND_JOINTS",
    "TRUTH_HAND_POSITION",
    "TRUTH_IMU_BOARD",
    "TRUTH_IMU_FOREARM",
    "TRUTH_IMU_HEAD",
    "TRUTH_IMU_TOPICS",
    "TRUTH_IMU_UPPER_ARM",
    "TRUTH_PHASE",
    "TRUTH_PREFIX",
    "is_truth_topic",
    "is_valid_topic",
]

IMU_HEAD = "/imu/head"
IMU_UPPER_ARM = "/imu/upper_arm"
IMU_FOREARM = "/imu/forearm"
IMU_BOARD = "/imu/board"
"""IMU on the AprilTag board, used only during camera-to-IMU calibration."""

GLOVE_RAW = "/glove/raw"

DEPTH_IMAGE = "/camera/depth/image_raw"
DEPTH_INFO = "/camera/depth/camera_info"
COLOR_IMAGE = "/camera/color/image_raw"
COLOR_INFO = "/camera/color/camera_info"

FUSION_PREFIX = "/fusion/"
FUSION_HAND_JOINTS = "/fusion/hand/joints"
"""Fused H_D joints in the camera frame (``HandJointsSample``), written by ``handctl eval``."""
FUSION_HAND_ANGLES = "/fusion/hand/angles"
"""Fused H_G angles (``HandAnglesSample``)."""
FUSION_HAND_POSITION = "/fusion/hand/position"
"""Fused hand (wrist centre) position in the camera frame (``PointSample``)."""
FUSION_HAND_ALPHA = "/fusion/hand/alpha"
"""Per-joint depth confidence the pose was merged with, 23 values in joint order
(``HandAnglesSample`` used as a plain float array; 0 = glove only)."""

TRUTH_PREFIX = "/truth/"
TRUTH_HAND_ANGLES = "/truth/hand/angles"
TRUTH_HAND_JOINTS = "/truth/hand/joints"
TRUTH_HAND_POSITION = "/truth/hand/position"
TRUTH_IMU_HEAD = "/truth/imu/head"
TRUTH_IMU_UPPER_ARM = "/truth/imu/upper_arm"
TRUTH_IMU_FOREARM = "/truth/imu/forearm"
TRUTH_IMU_BOARD = "/truth/imu/board"
"""True ``R_G_S`` of each IMU (``QuaternionSample``)."""
TRUTH_PHASE = "/truth/phase"
"""Name of the scripted motion phase (``TextSample``), written at each phase change."""

IMU_TOPICS: dict[str, str] = {
    "head": IMU_HEAD,
    "upper_arm": IMU_UPPER_ARM,
    "forearm": IMU_FOREARM,
    "board": IMU_BOARD,
}
"""IMU topic by sensor location."""

TRUTH_IMU_TOPICS: dict[str, str] = {
    "head": TRUTH_IMU_HEAD,
    "upper_arm": TRUTH_IMU_UPPER_ARM,
    "forearm": TRUTH_IMU_FOREARM,
    "board": TRUTH_IMU_BOARD,
}
"""Topic of the true orientation by sensor location."""

# ROS 2 fully qualified topic names: "/"-separated tokens of letters, digits and underscores,
# no token starting with a digit, no trailing slash.
_TOPIC = re.compile(r"(?:/[A-Za-z_][A-Za-z0-9_]*)+")


def is_truth_topic(topic: str) -> bool:
    """Whether ``topic`` holds simulation ground truth (``/truth`` or below)."""
    return topic == TRUTH_PREFIX.rstrip("/") or topic.startswith(TRUTH_PREFIX)


def is_valid_topic(topic: str) -> bool:
    """Whether ``topic`` is a fully qualified ROS 2 topic name that ROS tooling accepts."""
    return _TOPIC.fullmatch(topic) is not None
