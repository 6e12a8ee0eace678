"""A Foxglove WebSocket server for live tracking: the inputs and the fused hand, as they happen.

:class:`LiveServer` wraps ``foxglove-sdk`` (module ``foxglove``) with its own logging context,
so that two servers in one process (tests) never share channels. It is bound to ``127.0.0.1``
by default: the streams show a person's movements and the protocol has no authentication, so
serving them on another interface is the user's explicit choice (and logged as a warning).

Channels (all timestamps on the recorder's log-time clock, ns since the epoch):

==========================  ===================  =============================================
channel                      schema               content
==========================  ===================  =============================================
``/tf``                      FrameTransforms      ``G`` -> each IMU frame (its ``R_G_S``) and
                                                  ``G`` -> the camera frame (from the fusion)
``/live/imu/<name>``         PoseInFrame          an IMU's orientation ``R_G_S`` in ``G``
``/live/glove``              JSON                 the glove's raw channels (+ min, max, mean)
``/live/depth``              RawImage 16UC1       every n-th depth frame, downsampled (mm)
``/live/hand/joints``        SceneUpdate          fused H_D joints (spheres) and bones (lines)
                                                  in the camera frame; colour = depth alpha
``/live/hand/state``         JSON                 the fused estimate: joints, angles by name,
                                                  position, per-joint and per-angle alpha
``/live/hand/position``      PoseInFrame          the fused hand position in ``G`` (neck origin)
``/live/latency``            JSON                 latency and fusion-lag figures (once a second)
==========================  ===================  =============================================
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from handctl.errors import ConfigError

__all__ = [
    "CHANNELS",
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "FOXGLOVE_SUBPROTOCOLS",
    "LiveServer",
    "estimate_to_json",
    "is_local_host",
]

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
FOXGLOVE_SUBPROTOCOLS: tuple[str, ...] = ("foxglove.sdk.v1", "foxglove.websocket.v1")
"""WebSocket subprotocols a client may offer; foxglove-sdk 0.30 answers ``foxglove.sdk.v1``."""

TF = "/tf"
GLOVE = "/live/glove"
DEPTH = "/live/depth"
HAND_JOINTS = "/live/hand/joints"
HAND_STATE = "/live/hand/state"
HAND_POSITION = "/live/hand/position"
LATENCY = "/live/latency"
IMU_PREFIX = "/live/imu/"
CHANNELS: tuple[str, ...] = (TF, GLOVE, DEPTH, HAND_JOINTS, HAND_STATE, HAND_POSITION, LATENCY)
"""The fixed channels; one ``/live/imu/<name>`` channel per IMU is added as it first reports."""

GLOBAL_FRAME = "G"
_LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")

_HAND_STATE_SCHEMA: dict[str, Any] = {
    "type": "object",
    "title": "handctl.FusedHand",
    "properties": {
        "t_ns": {"type": "integer", "description": "capture time, ns (log-time clock)"},
        "kind": {"type": "string", "description": "camera (local fusion ran) or glove"},
        "hand_mode": {"type": "string", "description": "merged or glove_only"},
        "frame_id": {"type": "string", "description": "camera frame of joints_Sc and p_Sc"},
        "p_Sc": {"type": "array", "items": {"type": "number"}, "description": "m"},
        "p_G": {"type": "array", "items": {"type": "number"}, "description": "m, neck origin"},
        "joints_Sc": {
            "type": "array",
            "items": {"type": "array", "items": {"type": "number"}},
            "description": "23 x 3, m",
        },
        "joint_names": {"type": "array", "items": {"type": "string"}},
        "angles": {"type": "object", "additionalProperties": {"type": "number"}},
        "alpha": {"type": "array", "items": {"type": "number"}},
        "alpha_angles": {"type": "array", "items": {"type": "number"}},
        "finger_source": {"type": "object", "additionalProperties": {"type": "string"}},
        "depth_found": {"type": "boolean"},
        "camera_accepted": {"type": ["boolean", "null"]},
    },
}
_GLOVE_SCHEMA: dict[str, Any] = {
    "type": "object",
    "title": "handctl.GloveChannels",
    "properties": {
        "stamp_ns": {"type": "integer", "description": "device clock, ns"},
        "sequence": {"type": "integer"},
        "channels": {"type": "array", "items": {"type": "number"}, "description": "device units"},
        "min": {"type": "number"},
        "max": {"type": "number"},
        "mean": {"type": "number"},
    },
}
_LATENCY_SCHEMA: dict[str, Any] = {
    "type": "object",
    "title": "handctl.LiveStatus",
    "properties": {
        "elapsed_s": {"type": "number"},
        "latency_ms_median": {"type": ["number", "null"]},
        "latency_ms_p99": {"type": ["number", "null"]},
        "capture_latency_ms_median": {"type": ["number", "null"]},
        "lag_ms": {"type": ["number", "null"], "description": "age of the newest fused input"},
        "backlog": {"type": "integer", "description": "samples waiting for the engine"},
        "dropped": {"type": "integer"},
        "depth_skipped": {"type": "integer"},
        "rates_hz": {"type": "object", "additionalProperties": {"type": "number"}},
    },
}


def is_local_host(host: str) -> bool:
    """Whether ``host`` is a loopback address (only this machine can connect)."""
    return host in _LOCAL_HOSTS or host.startswith("127.")


def estimate_to_json(estimate: Any, frame_id: str) -> dict[str, Any]:
    """The JSON form of a :class:`~handctl.fusion.engine.FusedEstimate` (``/live/hand/state``).

    Parameters
    ----------
    estimate : FusedEstimate
    frame_id : str
        The camera frame the ``_Sc`` quantities are in.
    """
    from handctl.body.hand import ANGLE_NAMES, FINGERS, JOINT_NAMES

    def floats(a: Any) -> Any:
        arr = np.asarray(a, dtype=np.float64)
        # JSON has no NaN: a joint the fusion could not place is null.
        return np.where(np.isfinite(arr), np.round(arr, 6), np.nan).tolist() if arr.size else []

    joints = [[None if math.isnan(v) else v for v in row] for row in floats(estimate.joints_Sc)]
    return {
        "t_ns": int(estimate.t_ns),
        "kind": estimate.kind,
        "hand_mode": estimate.hand_mode,
        "frame_id": frame_id,
        "p_Sc": floats(estimate.p_Sc),
        "p_G": floats(estimate.p_G),
        "joints_Sc": joints,
        "joint_names": list(JOINT_NAMES),
        "angles": {n: float(v) for n, v in zip(ANGLE_NAMES, floats(estimate.angles), strict=True)},
        "alpha": floats(estimate.alpha),
        "alpha_angles": floats(estimate.alpha_angles),
        "finger_source": dict(zip(FINGERS, estimate.finger_source, strict=True)),
        "depth_found": bool(estimate.depth_found),
        "camera_accepted": estimate.camera_accepted,
    }


class LiveServer:
    """Foxglove WebSocket server publishing a live tracker's inputs and estimates.

    Parameters
    ----------
    host : str
        Interface to bind; loopback by default (anything else is logged as a warning).
    port : int
        TCP port; 0 picks a free one (see :attr:`port` after :meth:`start`).
    depth_every : int
        Publish every n-th depth frame (0: none); depth images are the heaviest stream.
    depth_stride : int
        Keep every n-th pixel in both directions of a published depth frame.
    log : callable, optional
        Receives warnings (one line each).

    Notes
    -----
    Nothing is built for a channel that no client subscribes to, so an idle server costs the
    tracker almost nothing.
    """

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        *,
        depth_every: int = 3,
        depth_stride: int = 4,
        log: Callable[[str], None] | None = None,
    ) -> None:
        if not isinstance(port, int) or not 0 <= port <= 65535:
            raise ConfigError(f"--port must be in 0..65535, got {port!r}")
        if depth_every < 0 or depth_stride < 1:
            raise ConfigError("depth_every must be >= 0 and depth_stride >= 1")
        self.host = host
        self._requested_port = port
        self.depth_every = depth_every
        self.depth_stride = depth_stride
        self._log = log or (lambda msg: None)
        self._server: Any = None
        self._context: Any = None
        self._channels: dict[str, Any] = {}
        self._depth_count = 0
        self._imu_frames: dict[str, tuple[str, np.ndarray]] = {}
        self.published: dict[str, int] = {}

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self) -> LiveServer:
        """Bind and start serving (ConfigError naming host and port if it cannot)."""
        import foxglove
        from foxglove import channels as fc

        if self._server is not None:
            return self
        if not is_local_host(self.host):
            self._log(
                f"warning: serving on {self.host}, not localhost: anyone who can reach this "
                "machine can watch the streams (the Foxglove protocol has no authentication)"
            )
        self._context = foxglove.Context()
        ctx = self._context
        self._channels = {
            TF: fc.FrameTransformsChannel(TF, context=ctx),
            DEPTH: fc.RawImageChannel(DEPTH, context=ctx),
            HAND_JOINTS: fc.SceneUpdateChannel(HAND_JOINTS, context=ctx),
            HAND_POSITION: fc.PoseInFrameChannel(HAND_POSITION, context=ctx),
            HAND_STATE: foxglove.Channel(
                HAND_STATE, schema=_HAND_STATE_SCHEMA, message_encoding="json", context=ctx
            ),
            GLOVE: foxglove.Channel(
                GLOVE, schema=_GLOVE_SCHEMA, message_encoding="json", context=ctx
            ),
            LATENCY: foxglove.Channel(
                LATENCY, schema=_LATENCY_SCHEMA, message_encoding="json", context=ctx
            ),
        }
        try:
            self._server = foxglove.start_server(
                name="handctl track", host=self.host, port=self._requested_port, context=ctx
            )
        except (RuntimeError, OSError, ValueError) as exc:
            self._close_channels()
            raise ConfigError(
                f"cannot serve Foxglove on {self.host}:{self._requested_port}: {exc}"
            ) from None
        return self

    def stop(self) -> None:
        """Stop serving and close the channels (safe to call twice)."""
        if self._server is not None:
            self._server.stop()
            self._server = None
        self._close_channels()

    def _close_channels(self) -> None:
        for channel in self._channels.values():
            channel.close()
        self._channels = {}

    def __enter__(self) -> LiveServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def port(self) -> int:
        """The bound port (the chosen one when started with port 0)."""
        if self._server is None:
            return self._requested_port
        return int(self._server.port)

    @property
    def url(self) -> str:
        """``ws://host:port`` to open in Foxglove (Open connection -> Foxglove WebSocket)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    # -- publishing ----------------------------------------------------------------------------
    def _wanted(self, topic: str) -> Any:
        channel = self._channels.get(topic)
        if channel is None or not channel.has_sinks():
            return None
        return channel

    def _count(self, topic: str) -> None:
        self.published[topic] = self.published.get(topic, 0) + 1

    def publish_input(self, topic: str, sample: Any, log_time_ns: int) -> None:
        """Publish one input sample (IMU, glove, depth); other topics are ignored.

        Parameters
        ----------
        topic : str
            The sample's session topic (``/imu/...``, ``/glove/raw``, ``/camera/depth/...``).
        sample
            The typed sample (:mod:`handctl.session.samples`).
        log_time_ns : int
            Its host log time, ns.
        """
        from handctl.session.samples import DepthImage, GloveSample, ImuSample

        if self._server is None:
            return
        if isinstance(sample, ImuSample):
            self._publish_imu(topic, sample, log_time_ns)
        elif isinstance(sample, GloveSample):
            channel = self._wanted(GLOVE)
            if channel is not None:
                ch = np.asarray(sample.channels, dtype=np.float64)
                msg = {
                    "stamp_ns": int(sample.stamp_ns),
                    "sequence": int(sample.sequence),
                    "channels": np.round(ch, 4).tolist(),
                    "min": float(ch.min()) if ch.size else 0.0,
                    "max": float(ch.max()) if ch.size else 0.0,
                    "mean": float(ch.mean()) if ch.size else 0.0,
                }
                channel.log(json.dumps(msg).encode(), log_time=log_time_ns)
                self._count(GLOVE)
        elif isinstance(sample, DepthImage):
            self._publish_depth(sample, log_time_ns)

    def _publish_imu(self, topic: str, sample: Any, log_time_ns: int) -> None:
        from foxglove import channels as fc
        from foxglove import messages as fm

        name = topic.rsplit("/", 1)[-1]
        frame = sample.frame_id or f"imu_{name}"
        q = np.asarray(sample.q_G_S, dtype=np.float64)
        self._imu_frames[name] = (frame, q)
        live_topic = IMU_PREFIX + name
        if live_topic not in self._channels:
            self._channels[live_topic] = fc.PoseInFrameChannel(live_topic, context=self._context)
        channel = self._wanted(live_topic)
        stamp = _timestamp(log_time_ns)
        if channel is not None:
            pose = fm.Pose(position=fm.Vector3(), orientation=_quat(q))
            channel.log(
                fm.PoseInFrame(timestamp=stamp, frame_id=GLOBAL_FRAME, pose=pose),
                log_time=log_time_ns,
            )
            self._count(live_topic)
        tf = self._wanted(TF)
        if tf is not None:
            transform = fm.FrameTransform(
                timestamp=stamp,
                parent_frame_id=GLOBAL_FRAME,
                child_frame_id=frame,
                translation=fm.Vector3(),
                rotation=_quat(q),
            )
            tf.log(fm.FrameTransforms(transforms=[transform]), log_time=log_time_ns)
            self._count(TF)

    def _publish_depth(self, sample: Any, log_time_ns: int) -> None:
        from foxglove import messages as fm

        self._depth_count += 1
        if self.depth_every == 0 or (self._depth_count - 1) % self.depth_every:
            return
        channel = self._wanted(DEPTH)
        if channel is None:
            return
        s = self.depth_stride
        img = np.ascontiguousarray(np.asarray(sample.depth_mm, dtype="<u2")[::s, ::s])
        h, w = img.shape
        channel.log(
            fm.RawImage(
                timestamp=_timestamp(log_time_ns),
                frame_id=sample.frame_id,
                width=w,
                height=h,
                encoding="16UC1",
                step=2 * w,
                data=img.tobytes(),
            ),
            log_time=log_time_ns,
        )
        self._count(DEPTH)

    def publish_estimate(
        self,
        estimate: Any,
        log_time_ns: int,
        *,
        frame_id: str = "camera_depth_optical_frame",
        R_G_Sc: np.ndarray | None = None,
    ) -> None:
        """Publish one fused estimate.

        Parameters
        ----------
        estimate : FusedEstimate
        log_time_ns : int
            When it is published, ns on the log-time clock.
        frame_id : str
            The camera frame (of ``joints_Sc``, ``p_Sc``).
        R_G_Sc : ndarray, shape (3, 3), optional
            Camera orientation in ``G`` at the estimate; with it the camera frame is placed in
            ``G`` on ``/tf`` (origin at the neck, like ``p_G``).
        """
        from foxglove import messages as fm

        if self._server is None:
            return
        stamp = _timestamp(int(estimate.t_ns))
        state = self._wanted(HAND_STATE)
        if state is not None:
            state.log(
                json.dumps(estimate_to_json(estimate, frame_id)).encode(), log_time=log_time_ns
            )
            self._count(HAND_STATE)
        joints = self._wanted(HAND_JOINTS)
        if joints is not None:
            joints.log(_hand_scene(estimate, frame_id, stamp), log_time=log_time_ns)
            self._count(HAND_JOINTS)
        position = self._wanted(HAND_POSITION)
        if position is not None:
            p = np.asarray(estimate.p_G, dtype=np.float64)
            pose = fm.Pose(position=_vec(p), orientation=fm.Quaternion(w=1.0))
            position.log(
                fm.PoseInFrame(timestamp=stamp, frame_id=GLOBAL_FRAME, pose=pose),
                log_time=log_time_ns,
            )
            self._count(HAND_POSITION)
        tf = self._wanted(TF)
        if tf is not None and R_G_Sc is not None:
            from handctl.geometry import quaternion_from_matrix

            R = np.asarray(R_G_Sc, dtype=np.float64)
            # Camera origin in G (neck origin): p_G(hand) - R_G_Sc p_Sc(hand).
            origin = np.asarray(estimate.p_G) - R @ np.asarray(estimate.p_Sc)
            transform = fm.FrameTransform(
                timestamp=stamp,
                parent_frame_id=GLOBAL_FRAME,
                child_frame_id=frame_id,
                translation=_vec(origin),
                rotation=_quat(quaternion_from_matrix(R)),
            )
            tf.log(fm.FrameTransforms(transforms=[transform]), log_time=log_time_ns)
            self._count(TF)

    def publish_status(self, status: Mapping[str, Any], log_time_ns: int) -> None:
        """Publish a latency / fusion-lag status record (``/live/latency``)."""
        channel = self._wanted(LATENCY) if self._server is not None else None
        if channel is not None:
            channel.log(json.dumps(dict(status)).encode(), log_time=log_time_ns)
            self._count(LATENCY)


# -- message helpers ------------------------------------------------------------------------------
def _timestamp(t_ns: int) -> Any:
    from foxglove import messages as fm

    return fm.Timestamp(int(t_ns) // 1_000_000_000, int(t_ns) % 1_000_000_000)


def _vec(p: np.ndarray) -> Any:
    from foxglove import messages as fm

    return fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _quat(q_wxyz: np.ndarray) -> Any:
    from foxglove import messages as fm

    return fm.Quaternion(
        w=float(q_wxyz[0]), x=float(q_wxyz[1]), y=float(q_wxyz[2]), z=float(q_wxyz[3])
    )


def _alpha_colour(a: float) -> Any:
    from foxglove import messages as fm

    # Glove only (alpha 0) in blue, fully depth-confirmed (alpha 1) in green.
    a = float(np.clip(a, 0.0, 1.0)) if math.isfinite(a) else 0.0
    return fm.Color(r=0.1, g=0.3 + 0.6 * a, b=0.9 - 0.7 * a, a=1.0)


def _hand_scene(estimate: Any, frame_id: str, stamp: Any) -> Any:
    """SceneUpdate of the fused joints (spheres) and bones (line list), camera frame."""
    from foxglove import messages as fm

    from handctl.body.hand import JOINT_PARENTS

    joints = np.asarray(estimate.joints_Sc, dtype=np.float64)
    alpha = np.asarray(estimate.alpha, dtype=np.float64)
    ok = np.isfinite(joints).all(axis=1)
    size = fm.Vector3(x=0.012, y=0.012, z=0.012)
    spheres = [
        fm.SpherePrimitive(
            pose=fm.Pose(position=_vec(joints[i]), orientation=fm.Quaternion(w=1.0)),
            size=size,
            color=_alpha_colour(alpha[i]),
        )
        for i in range(joints.shape[0])
        if ok[i]
    ]
    points = []
    for child, parent in enumerate(JOINT_PARENTS):
        if parent >= 0 and ok[child] and ok[parent]:
            points += [
                fm.Point3(x=float(v[0]), y=float(v[1]), z=float(v[2]))
                for v in (joints[parent], joints[child])
            ]
    lines = [
        fm.LinePrimitive(
            type=fm.LinePrimitiveLineType.LineList,
            pose=fm.Pose(position=fm.Vector3(), orientation=fm.Quaternion(w=1.0)),
            thickness=0.004,
            points=points,
            color=fm.Color(r=0.9, g=0.9, b=0.9, a=1.0),
        )
    ]
    entity = fm.SceneEntity(
        timestamp=stamp,
        frame_id=frame_id,
        id="fused_hand",
        frame_locked=True,
        spheres=spheres,
        lines=lines,
        metadata=[
            fm.KeyValuePair(key="kind", value=estimate.kind),
            fm.KeyValuePair(key="hand_mode", value=estimate.hand_mode),
        ],
    )
    return fm.SceneUpdate(entities=[entity])
