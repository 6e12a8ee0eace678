"""Session files: one MCAP file per take (profile ``ros2``, ``ros2msg`` schemas, CDR messages).

Typed samples in :mod:`~handctl.session.samples`, their ROS 2 message types in
:mod:`~handctl.session.messages`, standard topic names in :mod:`~handctl.session.topics`;
:class:`SessionWriter` and :class:`SessionReader` write and read files, :func:`recover`
rebuilds a truncated one, :func:`summarize` describes one.
"""

from handctl.session.inspect import SessionSummary, TopicSummary, summarize
from handctl.session.reader import Sample, SessionReader, TopicInfo
from handctl.session.recover import RecoveryReport, recover
from handctl.session.samples import (
    CameraInfoSample,
    ColorImage,
    DepthImage,
    GloveSample,
    HandAnglesSample,
    HandJointsSample,
    ImuSample,
    PointSample,
    QuaternionSample,
    SampleValue,
    TextSample,
    ViewState,
)
from handctl.session.writer import SessionWriter

__all__ = [
    "CameraInfoSample",
    "ColorImage",
    "DepthImage",
    "GloveSample",
    "HandAnglesSample",
    "HandJointsSample",
    "ImuSample",
    "PointSample",
    "QuaternionSample",
    "RecoveryReport",
    "Sample",
    "SampleValue",
    "SessionReader",
    "SessionSummary",
    "SessionWriter",
    "TextSample",
    "TopicInfo",
    "TopicSummary",
    "ViewState",
    "recover",
    "summarize",
]
