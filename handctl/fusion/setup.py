"""Build a :class:`~handctl.fusion.engine.FusionSetup` from a subject's profile, or the rig's
defaults where the profile (or a step of it) is missing.

Two entry points share one assembly: :func:`build_setup` for replaying a session file and
:func:`build_live_setup` for live tracking, where there is no file yet, only the session's
metadata records as the recorder hands them over before the devices start.

What each part comes from, in order of preference (recorded in :attr:`SetupSources`):

* trunk orientation ``R_G_Bt``: the session's ``trunk`` record (replay requires it); live
  without one, the nominal upright trunk facing north (:data:`NOMINAL_R_G_BT`);
* segment lengths ``l1..l6``: the profile's ``segments`` step (its jointly refined lengths when
  it has them); else the population prior scaled to the height in the session's ``subject``
  record (:func:`handctl.calibration.segments.prior_from_session`); live without a height, the
  prior at :data:`DEFAULT_HEIGHT_M`;
* IMU mountings: the profile's ``npose`` step (refined mountings when present); else an N-pose
  calibration (Eq. 9) from the session's own still hold, if it has one (replay only: live, the
  hold is still to come); else the rig's nominal strap-on mountings
  (:data:`NOMINAL_R_BU_SU`, :data:`NOMINAL_R_BF_SF`, head from :data:`NOMINAL_R_SH_SC` and a
  camera pitched :data:`NOMINAL_CAMERA_PITCH_DEG` down);
* camera-to-head-IMU rotation: the profile's ``camera_imu`` step; else the rig's nominal
  assembly :data:`NOMINAL_R_SH_SC` (head IMU on top of the camera, x along the camera's x, y
  along its optical axis, z up);
* camera latency: the IMU latency plus the segment calibration's ``lag_s``; else the rig's
  nominal 25 ms;
* hand shape: the profile's ``bones`` step; else :func:`handctl.body.hand.default_hand_shape`;
* glove model: the subject's personal model (``side``, then ``fine``); else the shipped base.
  With the default learned merge a ``side`` model's angles pass through its glove
  recalibration (:class:`~handctl.fusion.learned_merge.RecalibratedGlove`): the fusion's glove
  source, in view and out of it, is the recalibrated one.

Only sensor topics and non-truth metadata records are read (the no-leak rule).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from handctl.errors import CalibrationError, ConfigError, HandctlError
from handctl.fusion.engine import FusionParams, FusionSetup
from handctl.fusion.global_ekf import BodyCalibration, EkfNoise

if TYPE_CHECKING:
    from handctl.calibration.profile import CalibrationProfile

__all__ = [
    "DEFAULT_HEIGHT_M",
    "NOMINAL_CAMERA_PITCH_DEG",
    "NOMINAL_R_BF_SF",
    "NOMINAL_R_BU_SU",
    "NOMINAL_R_G_BT",
    "NOMINAL_R_SH_SC",
    "SetupSources",
    "build_live_setup",
    "build_setup",
]

NOMINAL_R_SH_SC = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""Rig design: camera frame to head-IMU frame (IMU x = camera x, IMU y = optical axis z_c, IMU z
up = -y_c)."""
NOMINAL_R_BU_SU = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
"""Rig design: upper-arm IMU on the lateral side, face normal lateral, x up the arm."""
NOMINAL_R_BF_SF = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
"""Rig design: forearm IMU flat on the lateral side near the wrist, x towards the hand."""
NOMINAL_CAMERA_PITCH_DEG = 37.5
"""Rig design: the head camera looks this far down from the head frame's forward axis."""
NOMINAL_R_G_BT = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""Live default without a measured trunk: upright, facing north (x_Bt east, y_Bt down, z_Bt
north)."""
DEFAULT_HEIGHT_M = 1.75
"""Live default subject height for the segment prior when the rig states none, m."""
for _R in (NOMINAL_R_SH_SC, NOMINAL_R_BU_SU, NOMINAL_R_BF_SF, NOMINAL_R_G_BT):
    _R.setflags(write=False)


@dataclass(frozen=True)
class SetupSources:
    """Where each part of a setup came from (the ``calibration_source`` of the report).

    Attributes
    ----------
    segments, npose, camera_imu, lag, hand_shape, glove_model, trunk : str
        ``profile``, ``session N-pose hold``, ``population prior (height)``, ``nominal``,
        ``default``, a model path, ...
    subject : str or None
        The profile's subject (None: no profile asked for).
    """

    subject: str | None
    segments: str
    npose: str
    camera_imu: str
    lag: str
    hand_shape: str
    glove_model: str
    trunk: str = "session record"

    def defaults_used(self) -> list[str]:
        """The parts that came from the rig's defaults rather than a calibration (to tell the
        user), e.g. ``["segments: population prior (height)", "npose: nominal"]``."""
        calibrated = ("profile", "session", "given", "personal")
        return [
            f"{name}: {value}"
            for name, value in self.as_dict().items()
            if name != "subject" and not str(value).startswith(calibrated)
        ]

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return dict(self.__dict__)


def _rotation_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _nominal_head_mount() -> np.ndarray:
    """``R_Bh_Sh`` of the nominal rig: camera pitched down, IMU on the camera."""
    R_Bh_Sc = _rotation_x(-math.radians(NOMINAL_CAMERA_PITCH_DEG))
    return R_Bh_Sc @ NOMINAL_R_SH_SC.T


def _glove_model(subject: str | None, path: str | None, device: str) -> tuple[Any, str]:
    from handctl.glove_model.model import load_glove_model, personal_model_path

    if path is not None:
        return load_glove_model(path, device), str(path)
    if subject is not None:
        for method in ("side", "fine"):
            p = personal_model_path(subject, method)
            if p.is_file():
                return load_glove_model(p, device), f"personal ({method}): {p}"
    return load_glove_model(None, device), "base (shipped)"


def build_setup(
    session: str | Path,
    profile: CalibrationProfile | None,
    *,
    depth_estimator: Any,
    glove_model: Any = None,
    glove_model_path: str | None = None,
    device: str = "cpu",
    noise: EkfNoise | None = None,
    params: FusionParams | None = None,
) -> tuple[FusionSetup, SetupSources]:
    """The engine's setup for replaying ``session`` as ``profile``'s subject.

    Parameters
    ----------
    session : str or Path
        The session (its ``trunk`` and ``subject`` records, its IMU streams for an N-pose hold).
    profile : CalibrationProfile or None
        The subject's calibration; None or missing steps: the rig's defaults (module docstring).
    depth_estimator
        The depth-to-pose estimator.
    glove_model : object with ``predict``, optional
        Use this glove model (tests); else ``glove_model_path``, the personal or the base model.
    glove_model_path : str, optional
    device : str
        Torch device of the glove model.
    noise : EkfNoise, optional
    params : FusionParams, optional
        Its latencies are replaced by the calibrated ones.

    Raises
    ------
    CalibrationError
        The session states no trunk orientation, or a profile step is malformed.
    ConfigError
        No glove model could be loaded.
    """
    from handctl.calibration.segments import prior_from_session
    from handctl.calibration.streams import load_imu_tracks, trunk_rotation

    path = Path(session)
    R_G_Bt = trunk_rotation(path)

    def session_prior() -> tuple[Any, str]:
        return prior_from_session(path).mean, "population prior (height)"

    def session_npose() -> tuple[tuple[np.ndarray, ...], str]:
        from handctl.calibration.npose import calibrate_npose

        try:
            tracks = load_imu_tracks(path, purpose="fusion")
            cal = calibrate_npose(tracks, R_G_Bt)
        except CalibrationError:
            return _nominal_mounts(), "nominal"
        return (cal.R_Bh_Sh, cal.R_Bu_Su, cal.R_Bf_Sf), "session N-pose hold"

    return _assemble(
        profile,
        R_G_Bt=R_G_Bt,
        trunk_src="session record",
        prior=session_prior,
        npose=session_npose,
        depth_estimator=depth_estimator,
        glove_model=glove_model,
        glove_model_path=glove_model_path,
        device=device,
        noise=noise,
        params=params,
    )


def build_live_setup(
    records: Mapping[str, Mapping[str, Any]],
    profile: CalibrationProfile | None,
    *,
    depth_estimator: Any,
    glove_model: Any = None,
    glove_model_path: str | None = None,
    device: str = "cpu",
    noise: EkfNoise | None = None,
    params: FusionParams | None = None,
) -> tuple[FusionSetup, SetupSources]:
    """The engine's setup for live tracking, from the metadata records of the take to come.

    Parameters
    ----------
    records : mapping of str to mapping
        The session's metadata records (name -> JSON-decoded fields), as
        :class:`~handctl.recording.recorder.Recorder` hands them to ``on_metadata``. Only
        ``trunk`` (``q_G_Bt``, w x y z) and ``subject`` (``height_m``) are read; the ``truth``
        record is never looked at (the no-leak rule).
    profile, depth_estimator, glove_model, glove_model_path, device, noise, params
        As in :func:`build_setup`.

    Raises
    ------
    CalibrationError
        A malformed ``trunk`` or ``subject`` record or profile step.
    ConfigError
        No glove model could be loaded.

    Notes
    -----
    Unlike a replay there is no N-pose hold to calibrate from yet: without a profile the
    mountings are the rig's nominal ones, and without records the trunk and height are the
    live defaults (:data:`NOMINAL_R_G_BT`, :data:`DEFAULT_HEIGHT_M`); :class:`SetupSources`
    says which.
    """
    from handctl.calibration.segments import population_prior

    if "trunk" in records:
        R_G_Bt = _trunk_from_record(records["trunk"])
        trunk_src = "session record"
    else:
        R_G_Bt = NOMINAL_R_G_BT
        trunk_src = "nominal (upright, facing north)"

    def record_prior() -> tuple[Any, str]:
        subject = records.get("subject")
        if subject is None or "height_m" not in subject:
            return (
                population_prior(DEFAULT_HEIGHT_M).mean,
                f"population prior (default height {DEFAULT_HEIGHT_M} m)",
            )
        try:
            height = float(subject["height_m"])
            return population_prior(height).mean, "population prior (height)"
        except (TypeError, ValueError, HandctlError) as exc:
            raise CalibrationError(f"bad subject height in the rig's metadata: {exc}") from None

    return _assemble(
        profile,
        R_G_Bt=R_G_Bt,
        trunk_src=trunk_src,
        prior=record_prior,
        npose=lambda: (_nominal_mounts(), "nominal"),
        depth_estimator=depth_estimator,
        glove_model=glove_model,
        glove_model_path=glove_model_path,
        device=device,
        noise=noise,
        params=params,
    )


def _trunk_from_record(record: Mapping[str, Any]) -> np.ndarray:
    from handctl.geometry import matrix_from_quaternion
    from handctl.geometry.quaternions import quaternion_normalize

    try:
        q = np.asarray(record["q_G_Bt"], dtype=np.float64)
        return matrix_from_quaternion(quaternion_normalize(q))
    except (KeyError, TypeError, ValueError, HandctlError) as exc:
        raise CalibrationError(f"bad trunk orientation in the rig's metadata: {exc}") from None


def _nominal_mounts() -> tuple[np.ndarray, ...]:
    return (_nominal_head_mount(), NOMINAL_R_BU_SU, NOMINAL_R_BF_SF)


def _assemble(
    profile: CalibrationProfile | None,
    *,
    R_G_Bt: np.ndarray,
    trunk_src: str,
    prior: Callable[[], tuple[Any, str]],
    npose: Callable[[], tuple[tuple[np.ndarray, ...], str]],
    depth_estimator: Any,
    glove_model: Any,
    glove_model_path: str | None,
    device: str,
    noise: EkfNoise | None,
    params: FusionParams | None,
) -> tuple[FusionSetup, SetupSources]:
    """One setup from a profile, with ``prior``/``npose`` giving the fallbacks (lazily: a
    replay's N-pose reads the IMU streams, which a profile makes unnecessary)."""
    from handctl.body.hand import default_hand_shape

    subject = None if profile is None else profile.subject
    lag_s: float | None = None
    if profile is not None and profile.has("segments"):
        lag_s = float(profile.segments().lag_s)
        segments = profile.segment_lengths()
        seg_src = "profile (refined)" if profile.refined() is not None else "profile"
    else:
        segments, seg_src = prior()

    if profile is not None and profile.has("npose"):
        by_loc = profile.mountings()
        mounts: tuple[np.ndarray, ...] = (by_loc["head"], by_loc["upper_arm"], by_loc["forearm"])
        npose_src = "profile (refined)" if profile.refined() is not None else "profile"
    else:
        mounts, npose_src = npose()

    if profile is not None and profile.has("camera_imu"):
        R_Sh_Sc = profile.camera_imu().R_Sh_Sc
        cam_src = "profile"
    else:
        R_Sh_Sc = NOMINAL_R_SH_SC
        cam_src = "nominal"

    if profile is not None and profile.has("bones"):
        shape = profile.bones().shape
        shape_src = "profile"
    else:
        shape = default_hand_shape()
        shape_src = "default"

    if glove_model is not None:
        glove, glove_src = glove_model, f"given ({type(glove_model).__name__})"
    else:
        try:
            glove, glove_src = _glove_model(subject, glove_model_path, device)
        except HandctlError as exc:
            raise ConfigError(f"no glove model for fusion: {exc}") from None

    prm = FusionParams() if params is None else params
    merged_glove = prm.local.merge.glove_input(glove)
    if merged_glove is not glove:
        glove = merged_glove
        glove_src += ", recalibrated (learned merge)"
    if lag_s is not None and math.isfinite(lag_s) and 0 <= prm.latencies.imu_s + lag_s < 1:
        latencies = replace(prm.latencies, camera_s=prm.latencies.imu_s + lag_s)
        lag_src = f"profile (lag_s {lag_s * 1e3:.1f} ms)"
    else:
        latencies = prm.latencies
        lag_src = f"nominal ({latencies.camera_s * 1e3:.0f} ms)"
    prm = replace(prm, latencies=latencies)

    calibration = BodyCalibration(segments, *mounts, R_Sh_Sc, R_G_Bt)
    setup = FusionSetup(
        calibration=calibration,
        hand_shape=shape,
        glove_model=glove,
        depth_estimator=depth_estimator,
        noise=EkfNoise() if noise is None else noise,
        params=prm,
    )
    sources = SetupSources(
        subject=subject,
        segments=seg_src,
        npose=npose_src,
        camera_imu=cam_src,
        lag=lag_src,
        hand_shape=shape_src,
        glove_model=glove_src,
        trunk=trunk_src,
    )
    return setup, sources
