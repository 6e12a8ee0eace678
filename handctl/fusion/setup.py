"""Build a :class:`~handctl.fusion.engine.FusionSetup` from a subject's profile, or the rig's
defaults where the profile (or a step of it) is missing.

What each part comes from, in order of preference (recorded in :attr:`SetupSources`):

* segment lengths ``l1..l6``: the profile's ``segments`` step; else the population prior
  scaled to the height in the session's ``subject`` record
  (:func:`handctl.calibration.segments.prior_from_session`);
* IMU mountings: the profile's ``npose`` step; else an N-pose calibration (Eq. 9) from the
  session's own still hold, if it has one; else the rig's nominal strap-on mountings
  (:data:`NOMINAL_R_BU_SU`, :data:`NOMINAL_R_BF_SF`, head from :data:`NOMINAL_R_SH_SC` and a
  camera pitched :data:`NOMINAL_CAMERA_PITCH_DEG` down);
* camera-to-head-IMU rotation: the profile's ``camera_imu`` step; else the rig's nominal
  assembly :data:`NOMINAL_R_SH_SC` (head IMU on top of the camera, x along the camera's x, y
  along its optical axis, z up);
* camera latency: the IMU latency plus the segment calibration's ``lag_s``; else the rig's
  nominal 25 ms;
* hand shape: the profile's ``bones`` step; else :func:`handctl.body.hand.default_hand_shape`;
* glove model: the subject's personal model (``side``, then ``fine``); else the shipped base.

Only sensor topics and non-truth metadata records are read (the no-leak rule).
"""

from __future__ import annotations

import math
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
    "NOMINAL_CAMERA_PITCH_DEG",
    "NOMINAL_R_BF_SF",
    "NOMINAL_R_BU_SU",
    "NOMINAL_R_SH_SC",
    "SetupSources",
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
for _R in (NOMINAL_R_SH_SC, NOMINAL_R_BU_SU, NOMINAL_R_BF_SF):
    _R.setflags(write=False)


@dataclass(frozen=True)
class SetupSources:
    """Where each part of a setup came from (the ``calibration_source`` of the report).

    Attributes
    ----------
    segments, npose, camera_imu, lag, hand_shape, glove_model : str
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
    from handctl.body.hand import default_hand_shape
    from handctl.calibration.segments import prior_from_session
    from handctl.calibration.streams import load_imu_tracks, trunk_rotation

    path = Path(session)
    subject = None if profile is None else profile.subject
    R_G_Bt = trunk_rotation(path)

    lag_s: float | None = None
    if profile is not None and profile.has("segments"):
        seg_cal = profile.segments()
        segments = seg_cal.lengths
        lag_s = float(seg_cal.lag_s)
        seg_src = "profile"
    else:
        segments = prior_from_session(path).mean
        seg_src = "population prior (height)"

    if profile is not None and profile.has("npose"):
        npose = profile.npose()
        mounts = (npose.R_Bh_Sh, npose.R_Bu_Su, npose.R_Bf_Sf)
        npose_src = "profile"
    else:
        from handctl.calibration.npose import calibrate_npose

        try:
            tracks = load_imu_tracks(path, purpose="fusion")
            cal = calibrate_npose(tracks, R_G_Bt)
            mounts = (cal.R_Bh_Sh, cal.R_Bu_Su, cal.R_Bf_Sf)
            npose_src = "session N-pose hold"
        except CalibrationError:
            mounts = (_nominal_head_mount(), NOMINAL_R_BU_SU, NOMINAL_R_BF_SF)
            npose_src = "nominal"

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
    )
    return setup, sources
