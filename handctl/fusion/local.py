"""Local hand fusion (paper Sec. 4.3, Eq. 8, Fig. 6): the depth pose H_D and the glove pose H_G
merged into one hand pose, in both representations.

Per frame, with the depth pose (23 joints in the camera frame ``Sc``, confidence α per joint,
finger and hand ambiguity of Sec. 4.1), the glove pose (21 angles) and the subject's
:class:`~handctl.body.hand.HandShape`:

1. **H_G -> H_D.** The glove angles go through :func:`~handctl.body.hand.forward_kinematics`
   with the subject's bone lengths and palm layout: 23 joints in the hand frame ``H``.
2. **Alignment** (Sec. 4.3.1). The glove joints are aligned rigidly (weighted Kabsch) onto the
   depth pose on the seven :data:`~handctl.body.hand.ALIGNMENT_NODES` (five base joints, two
   wrist nodes). The paper aligns without weights; here node i weighs
   ``floor + (1 - floor) * alpha_i`` (``LocalFusionParams.alignment_weight_floor``): a confident
   node pins the alignment, an uncertain one still counts a little, so that the alignment stays
   defined (three non-collinear nodes) even when most α are low. Nodes of ambiguous fingers count
   with α = 0, missing (NaN) nodes not at all.
3. **Eq. 8 on the nodes.** Every node that is not on a finger chain past its base (the five base
   joints, the two wrist nodes, the palm centre) is merged as ``c = α c_depth + (1 - α)
   c_glove`` with the aligned glove node and the node's own α. The paper states Eq. 8 for the
   base joints; the wrist nodes and the palm get the same rule so that every output node is
   α-weighted. The output hand frame (``R_Sc_H``, ``p_Sc_H``) is
   :func:`~handctl.body.hand.hand_frame_from_joints` of these merged nodes.
4. **Angles** (Fig. 6). Depth angles come from :func:`~handctl.body.hand.inverse_kinematics`
   measured in that merged hand frame (each depth finger chain is moved rigidly onto its merged
   base first, which changes no angle of the finger, so that the hand frame IK finds is the
   output frame and not the depth pose's own; a wrong depth palm then does not tilt every
   finger). Missing depth joints are filled with the aligned glove joints (and get α = 0).
   Each angle is merged as ``theta = theta_glove + w * wrap(theta_depth - theta_glove)`` with
   ``w`` the α "of the joints that angle depends on": a flexion at joint k depends on joints
   k-1, k, k+1 of its chain (the base flexion and the thumb's CMC abduction on base and j1), a
   long finger's abduction and the thumb's axial rotation on the whole chain; ``w`` is the
   smallest of those α by default (the merge's ``alpha_reduction``: ``"min"``, ``"mean"`` or
   ``"product"``), since one bad joint spoils the angle whatever the others are: the paper's α
   rule, ``LocalFusionParams(merge=AlphaMerge())`` (:mod:`handctl.fusion.merges`, which holds
   the merges and their names). With ``merge=AngleErrorModel`` (:mod:`handctl.fusion.error_model`)
   ``w`` is instead the minimum-variance weight of the two sources' per-angle error statistics
   at the angle's α (fitted on training subjects), 0 at α = 0: the paper's α rule trusts a
   confident depth angle fully even where it is worse than the glove's. With
   ``merge=LearnedMerge`` (:mod:`handctl.fusion.learned_merge`, the engine's default) each angle
   is the glove's plus a linear correction from the whole hand's confidence-gated disagreement
   (the angles', and the depth finger joints' offsets against the glove's relative to their
   bases, measured in the merged hand frame), fitted on training subjects; 0 at α = 0 as well.
5. **Ambiguity.** An ambiguous finger takes the glove angles and the aligned glove base (α = 0 on
   all its joints); an ambiguous hand, a frame without a depth pose, or one with fewer than three
   usable alignment nodes takes the glove pose whole, placed at the fallback pose if one is given
   (the last known or predicted hand pose), else left in ``H``. With a merge whose
   ``ambiguous_finger`` is ``"alpha"`` (``AlphaMerge(ambiguous_finger="alpha")``, or a learned
   merge fitted that way: the shipped one), the finger flags are ignored and such a finger is
   merged by its α.
6. **Rebuild.** The output joints are forward kinematics of the merged angles on the merged base
   joints: each chain hangs from its merged base with the subject's bone lengths, so every long
   finger lies in one plane containing the hand's dorsal axis (the collinearity of Fig. 6) and
   :func:`~handctl.body.hand.inverse_kinematics` of the output gives back the output angles.

What the paper leaves open and what is chosen here: the alignment weights (2.), which nodes
Eq. 8 applies to (3.), the frame depth angles are measured in (4.), how per-joint α become
per-angle α (4.), whether an ambiguous finger's base joint is kept (it is not: the finger is the
glove's, 5.), where an ambiguous hand is placed (5.).

:func:`fuse_local_batch` does all of it for N frames at once (vectorised); :func:`fuse_local`
is one frame. :func:`angle_accuracy` gives the accuracy figures of the paper's Table 4.
"""

from __future__ import annotations

import warnings
from dataclasses import InitVar, dataclass, field, replace
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from handctl.body.hand import (
    ALIGNMENT_NODES,
    ANGLES,
    FINGER_CHAINS,
    FINGERS,
    JOINT_INDEX,
    N_ANGLES,
    N_JOINTS,
    PALM_NODE,
    WRIST_NODES,
    HandShape,
    alignment_template,
    forward_kinematics,
    hand_frame_from_joints,
    inverse_kinematics,
)
from handctl.errors import ShapeError
from handctl.fusion.learned_merge import N_CHAIN_FEATURES, chain_disagreement
from handctl.fusion.merges import AlphaMerge, Merge, merge_for
from handctl.geometry.alignment import kabsch
from handctl.geometry.checks import FloatArray, check_rotation_matrix, check_shape
from handctl.geometry.rotations import wrap_angle
from handctl.perception.confidence import (
    FINGER_LOW_JOINTS,
    FINGER_MEAN_ALPHA,
    HAND_MAX_AMBIGUOUS_FINGERS,
    HAND_MAX_LOW_JOINTS,
    LOW_ALPHA,
)

__all__ = [
    "ANGLE_DEPENDENCIES",
    "HAND_MODES",
    "SOURCES",
    "LocalFusionBatch",
    "LocalFusionParams",
    "LocalFusionResult",
    "angle_accuracy",
    "angle_alpha",
    "fuse_local",
    "fuse_local_batch",
    "local_params_for",
]

SOURCES: tuple[str, ...] = ("merged", "glove", "depth")
"""Per-finger provenance labels: ``"glove"`` where every angle of the finger has weight 0,
``"depth"`` where every one has weight 1, ``"merged"`` otherwise."""
HAND_MODES: tuple[str, ...] = ("merged", "glove_only")

# Nodes merged point-wise by Eq. 8: the alignment nodes and the palm centre.
_NODE_SET: tuple[int, ...] = (*ALIGNMENT_NODES, PALM_NODE)
# A finger's joints past its base; these are rebuilt by FK, never merged point-wise.
_CHAIN_TAILS = FINGER_CHAINS[:, 1:]
_FINGER_OF_JOINT = np.full(N_JOINTS, -1, dtype=np.intp)
for _f, _chain in enumerate(FINGER_CHAINS):
    _FINGER_OF_JOINT[_chain] = _f
_FINGER_OF_ANGLE = np.array([FINGERS.index(a.finger) for a in ANGLES], dtype=np.intp)
# (5, 21) one-hot finger membership of every angle.
_ANGLE_FINGER_MASK = _FINGER_OF_ANGLE[None, :] == np.arange(len(FINGERS))[:, None]


def _angle_dependencies() -> NDArray[np.bool_]:
    deps = np.zeros((N_ANGLES, N_JOINTS), dtype=bool)
    for i, spec in enumerate(ANGLES):
        chain = FINGER_CHAINS[FINGERS.index(spec.finger)]
        if spec.kind == "rot" or (spec.kind == "abd" and spec.finger != "thumb"):
            # A long finger's abduction is the angle of the plane fitting its whole chain; the
            # thumb's axial rotation is the turn of the plane of MCP, IP and tip.
            deps[i, chain] = True
        else:
            # The thumb's CMC abduction, like every flexion, is one segment's direction.
            # Flexion at chain position k: the segments into and out of joint k.
            k = int(np.flatnonzero(chain == JOINT_INDEX[spec.joint])[0])
            deps[i, chain[max(k - 1, 0) : k + 2]] = True
    deps.setflags(write=False)
    return deps


ANGLE_DEPENDENCIES: NDArray[np.bool_] = _angle_dependencies()
"""(21, 23) bool: the joints whose depth positions each angle is computed from (see step 4 of
the module docstring); the angle's fusion weight is reduced from their α."""


@dataclass(frozen=True)
class LocalFusionParams:
    """Choices the paper leaves open (module docstring).

    Attributes
    ----------
    alignment_weight_floor : float
        Kabsch weight of an alignment node with α = 0, in (0, 1]; 1 gives the paper's
        unweighted alignment.
    merge : Merge
        How each angle is merged (:mod:`handctl.fusion.merges`): the paper's α rule
        (:class:`~handctl.fusion.merges.AlphaMerge`, the default here), the per-angle
        :class:`~handctl.fusion.error_model.AngleErrorModel` or a
        :class:`~handctl.fusion.learned_merge.LearnedMerge` (the engine's default);
        :func:`~handctl.fusion.merges.merge_for` gives them by name. The merge also says how
        per-joint α become per-angle α and what an ambiguous finger gets.
    error_model : Merge, optional
        The name of ``merge`` up to release 0.1.0, read for one more release (with a
        DeprecationWarning); not kept as an attribute.
    """

    alignment_weight_floor: float = 0.05
    merge: Merge = field(default_factory=AlphaMerge)
    error_model: InitVar[Merge | None] = None

    def __post_init__(self, error_model: Merge | None) -> None:
        if error_model is not None:
            warnings.warn(
                "LocalFusionParams(error_model=...) is now LocalFusionParams(merge=...)",
                DeprecationWarning,
                stacklevel=3,
            )
            object.__setattr__(self, "merge", error_model)
        if not isinstance(self.merge, Merge):
            raise TypeError(
                "merge must be a Merge (AlphaMerge, AngleErrorModel, LearnedMerge), got "
                f"{type(self.merge).__name__}"
            )
        if not 0.0 < self.alignment_weight_floor <= 1.0:
            raise ValueError(
                f"alignment_weight_floor must lie in (0, 1], got {self.alignment_weight_floor}"
            )


@dataclass(frozen=True, eq=False)
class LocalFusionResult:
    """The merged hand pose of one frame.

    Attributes
    ----------
    angles : ndarray, shape (21,), rad
        Merged H_G angles in :data:`~handctl.body.hand.ANGLE_NAMES` order.
    joints_Sc : ndarray, shape (23, 3), m
        Merged H_D joints in the camera frame (in ``H`` when ``placed`` is False).
    alpha_used : ndarray, shape (21,)
        Weight of the depth angle in each merged angle, in [0, 1] (0: glove only).
    source : tuple of str, length 5
        Per finger (thumb first), one of :data:`SOURCES`.
    R_Sc_H : ndarray, shape (3, 3)
        Hand frame in the camera frame (identity when not ``placed``).
    p_Sc_H : ndarray, shape (3,), m
        Hand-frame origin (wrist centre) in the camera frame (zero when not ``placed``).
    hand_mode : str
        ``"merged"`` or ``"glove_only"`` (ambiguous hand, no depth pose, or too few nodes).
    placed : bool
        Whether ``joints_Sc`` is in the camera frame: always in ``"merged"`` mode; in
        ``"glove_only"`` mode only when a fallback pose was given.
    depth_angles : ndarray, shape (21,), rad
        The depth angles as the merge measured them (NaN in ``"glove_only"`` mode).
    depth_alpha : ndarray, shape (21,)
        Their confidences as the merge was given them (0 in ``"glove_only"`` mode).
    """

    angles: FloatArray
    joints_Sc: FloatArray
    alpha_used: FloatArray
    source: tuple[str, ...]
    R_Sc_H: FloatArray
    p_Sc_H: FloatArray
    hand_mode: str
    placed: bool
    depth_angles: FloatArray
    depth_alpha: FloatArray

    def with_angles(self, angles: ArrayLike, shape: HandShape) -> LocalFusionResult:
        """The same pose with other finger angles (:mod:`handctl.fusion.temporal`'s output).

        The base joints, wrist nodes, palm and hand frame stay; every finger chain is rebuilt
        from ``angles`` by forward kinematics and hung from its base (step 6 above), so both
        representations still agree.

        Parameters
        ----------
        angles : array_like, shape (21,), rad
        shape : HandShape
            The hand the pose was fused with.
        """
        th = check_shape(angles, (N_ANGLES,), "angles")
        if th.shape != (N_ANGLES,) or not np.isfinite(th).all():
            raise ShapeError(f"angles must be finite with shape ({N_ANGLES},), got {th.shape}")
        joints = _hang_chains(
            self.joints_Sc[None], forward_kinematics(th[None], shape), self.R_Sc_H[None]
        )[0]
        return replace(self, angles=th, joints_Sc=joints)


@dataclass(frozen=True, eq=False)
class LocalFusionBatch:
    """:class:`LocalFusionResult` for N frames, as stacked arrays.

    Attributes
    ----------
    angles : ndarray, shape (N, 21), rad
    joints_Sc : ndarray, shape (N, 23, 3), m
    alpha_used : ndarray, shape (N, 21)
    source : ndarray, shape (N, 5), str
    R_Sc_H : ndarray, shape (N, 3, 3)
    p_Sc_H : ndarray, shape (N, 3), m
    hand_mode : ndarray, shape (N,), str
    placed : ndarray, shape (N,), bool
    depth_angles : ndarray, shape (N, 21), rad
        The depth pose's angles as measured for the merge (NaN in ``"glove_only"`` frames): the
        "depth" curve of the paper's Fig. 8.
    depth_alpha : ndarray, shape (N, 21)
        Each depth angle's confidence as the merge was given it (:func:`angle_alpha` of its
        joints after the ambiguity rules; 0 in ``"glove_only"`` frames).
    chain_disagreement : ndarray, shape (N, 45)
        The depth finger chains against the glove's as the learned merge was given them
        (:func:`~handctl.fusion.learned_merge.chain_disagreement`); 0 in ``"glove_only"``
        frames and with any other merge.
    """

    angles: FloatArray
    joints_Sc: FloatArray
    alpha_used: FloatArray
    source: NDArray[np.str_]
    R_Sc_H: FloatArray
    p_Sc_H: FloatArray
    hand_mode: NDArray[np.str_]
    placed: NDArray[np.bool_]
    depth_angles: FloatArray
    depth_alpha: FloatArray
    chain_disagreement: FloatArray

    def __len__(self) -> int:
        return int(self.angles.shape[0])

    def __getitem__(self, i: int) -> LocalFusionResult:
        """Frame ``i`` as a :class:`LocalFusionResult`."""
        return LocalFusionResult(
            angles=self.angles[i],
            joints_Sc=self.joints_Sc[i],
            alpha_used=self.alpha_used[i],
            source=tuple(str(s) for s in self.source[i]),
            R_Sc_H=self.R_Sc_H[i],
            p_Sc_H=self.p_Sc_H[i],
            hand_mode=str(self.hand_mode[i]),
            placed=bool(self.placed[i]),
            depth_angles=self.depth_angles[i],
            depth_alpha=self.depth_alpha[i],
        )


def local_params_for(merge: str) -> LocalFusionParams:
    """The local fusion settings for a merge named on the command line or in a config
    (:func:`~handctl.fusion.merges.merge_for`: ``learned``, ``error-model``, ``alpha`` or the
    path of a learned-merge ``.json``).

    Raises
    ------
    ConfigError
        Another name, or a file that cannot be read as a learned merge.
    """
    return LocalFusionParams(merge=merge_for(merge))


def angle_alpha(alpha: ArrayLike, how: Literal["min", "mean", "product"] = "min") -> FloatArray:
    """Per-angle confidence from per-joint confidence (:data:`ANGLE_DEPENDENCIES`).

    Parameters
    ----------
    alpha : array_like, shape (..., 23)
        Joint confidences in [0, 1].
    how : {"min", "mean", "product"}
        Reduction over the joints each angle depends on.

    Returns
    -------
    ndarray, shape (..., 21)
    """
    a = check_shape(alpha, (N_JOINTS,), "alpha")
    dep = a[..., None, :]
    if how == "min":
        return np.min(np.where(ANGLE_DEPENDENCIES, dep, np.inf), axis=-1)
    if how == "product":
        return np.prod(np.where(ANGLE_DEPENDENCIES, dep, 1.0), axis=-1)
    if how == "mean":
        return (a @ ANGLE_DEPENDENCIES.T) / ANGLE_DEPENDENCIES.sum(axis=1)
    raise ValueError(f"how must be 'min', 'mean' or 'product', got {how!r}")


def _ambiguity_batch(alpha: FloatArray) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    # The rules of handctl.perception.confidence.ambiguity, vectorised over frames.
    low = alpha < LOW_ALPHA
    chains = alpha[:, FINGER_CHAINS]
    finger = (low[:, FINGER_CHAINS].sum(axis=-1) >= FINGER_LOW_JOINTS) | (
        chains.mean(axis=-1) < FINGER_MEAN_ALPHA
    )
    hand = (finger.sum(axis=-1) > HAND_MAX_AMBIGUOUS_FINGERS) | (
        low.sum(axis=-1) > HAND_MAX_LOW_JOINTS
    )
    return finger, hand


def _bool_rows(x: ArrayLike | None, n: int, width: int | None, name: str) -> NDArray[np.bool_]:
    arr = np.asarray(x, dtype=bool)
    want = (n,) if width is None else (n, width)
    if arr.shape != want:
        raise ShapeError(f"{name} must have shape {want}, got {arr.shape}")
    return arr


def _fallback_pose(
    R: ArrayLike | None, p: ArrayLike | None, n: int
) -> tuple[FloatArray, FloatArray, bool]:
    if (R is None) != (p is None):
        raise ValueError("fallback_R_Sc_H and fallback_p_Sc_H must be given together")
    if R is None or p is None:
        return np.broadcast_to(np.eye(3), (n, 3, 3)), np.zeros((n, 3)), False
    R_arr = check_rotation_matrix(R, "fallback_R_Sc_H", atol=1e-5)
    p_arr = check_shape(p, (3,), "fallback_p_Sc_H")
    if R_arr.shape not in ((3, 3), (n, 3, 3)) or p_arr.shape not in ((3,), (n, 3)):
        raise ShapeError(
            f"fallback pose must have shapes (3, 3)/(3,) or ({n}, 3, 3)/({n}, 3), got "
            f"{R_arr.shape} and {p_arr.shape}"
        )
    return np.broadcast_to(R_arr, (n, 3, 3)), np.broadcast_to(p_arr, (n, 3)), True


def _hang_chains(nodes_Sc: FloatArray, fk_H: FloatArray, R_Sc_H: FloatArray) -> FloatArray:
    """Joints from merged nodes plus FK chains rotated into Sc and hung from the merged bases.

    nodes_Sc (M, 23, 3): merged nodes (only :data:`_NODE_SET` rows are used); fk_H (M, 23, 3):
    forward kinematics in H; R_Sc_H (M, 3, 3). Returns (M, 23, 3).
    """
    out = fk_H @ np.swapaxes(R_Sc_H, -1, -2)
    # Each chain is moved rigidly so that its base lands on the merged base.
    shift = nodes_Sc[:, FINGER_CHAINS[:, 0], :] - out[:, FINGER_CHAINS[:, 0], :]
    out[:, FINGER_CHAINS, :] += shift[:, :, None, :]
    rest = list((*WRIST_NODES, PALM_NODE))
    out[:, rest, :] = nodes_Sc[:, rest, :]
    return out


def fuse_local_batch(
    glove_angles: ArrayLike,
    shape: HandShape,
    *,
    joints_Sc: ArrayLike | None = None,
    alpha: ArrayLike | None = None,
    finger_ambiguous: ArrayLike | None = None,
    hand_ambiguous: ArrayLike | None = None,
    found: ArrayLike | None = None,
    fallback_R_Sc_H: ArrayLike | None = None,
    fallback_p_Sc_H: ArrayLike | None = None,
    params: LocalFusionParams | None = None,
) -> LocalFusionBatch:
    """Merge depth and glove hand poses for N frames (paper Sec. 4.3; module docstring).

    Parameters
    ----------
    glove_angles : array_like, shape (N, 21), rad
        Glove pose H_G per frame (the glove model's output), finite.
    shape : HandShape
        The subject's bone lengths and palm layout.
    joints_Sc : array_like, shape (N, 23, 3), m, optional
        Depth pose H_D in the camera frame; NaN rows (joints) or whole frames are allowed and
        count as missing. Omitted: no depth pose in any frame (glove only).
    alpha : array_like, shape (N, 23), optional
        Heatmap confidence per joint in [0, 1]; required with ``joints_Sc``.
    finger_ambiguous : array_like, shape (N, 5), bool, optional
        Ambiguous fingers (Sec. 4.1); computed from ``alpha`` by the paper's rules if omitted.
    hand_ambiguous : array_like, shape (N,), bool, optional
        Ambiguous hand; computed from ``alpha`` if omitted.
    found : array_like, shape (N,), bool, optional
        Whether the depth pipeline found a hand; frames with False are glove only.
    fallback_R_Sc_H : array_like, shape (3, 3) or (N, 3, 3), optional
        Where to put a glove-only frame: the last known or predicted hand frame in the camera
        frame. Without it glove-only frames stay in ``H`` (``placed`` False).
    fallback_p_Sc_H : array_like, shape (3,) or (N, 3), m, optional
        Hand position of the fallback pose; given together with ``fallback_R_Sc_H``.
    params : LocalFusionParams, optional

    Returns
    -------
    LocalFusionBatch

    Raises
    ------
    ShapeError
        On wrong shapes, or non-finite glove angles or α.
    ValueError
        α outside [0, 1], or depth joints without their α.
    """
    prm = LocalFusionParams() if params is None else params
    if not isinstance(shape, HandShape):
        raise ShapeError(f"shape must be a HandShape, got {type(shape).__name__}")
    g = check_shape(glove_angles, (N_ANGLES,), "glove_angles")
    if g.ndim != 2:
        raise ShapeError(f"glove_angles must have shape (N, {N_ANGLES}), got {g.shape}")
    n = g.shape[0]
    R_fb, p_fb, have_fb = _fallback_pose(fallback_R_Sc_H, fallback_p_Sc_H, n)

    fk_H = forward_kinematics(g, shape)
    depth_ok = np.zeros(n, dtype=bool)
    if joints_Sc is not None:
        d = np.asarray(joints_Sc, dtype=np.float64)
        if d.shape != (n, N_JOINTS, 3):
            raise ShapeError(f"joints_Sc must have shape ({n}, {N_JOINTS}, 3), got {d.shape}")
        if alpha is None:
            raise ValueError("alpha is required with joints_Sc")
        a = check_shape(alpha, (N_JOINTS,), "alpha")
        if a.shape != (n, N_JOINTS):
            raise ShapeError(f"alpha must have shape ({n}, {N_JOINTS}), got {a.shape}")
        if np.any((a < 0.0) | (a > 1.0)):
            raise ValueError("alpha must lie in [0, 1]")
        finite = np.isfinite(d).all(axis=-1)
        a = np.where(finite, a, 0.0)
        fa_auto, ha_auto = _ambiguity_batch(a)
        fa = (
            fa_auto
            if finger_ambiguous is None
            else _bool_rows(finger_ambiguous, n, len(FINGERS), "finger_ambiguous")
        )
        ha = (
            ha_auto
            if hand_ambiguous is None
            else _bool_rows(hand_ambiguous, n, None, "hand_ambiguous")
        )
        ok = np.ones(n, dtype=bool) if found is None else _bool_rows(found, n, None, "found")
        if prm.merge.ambiguous_finger == "glove":
            # An ambiguous finger is the glove's, base joint included.
            a = np.where(fa[:, _FINGER_OF_JOINT] & (_FINGER_OF_JOINT >= 0), 0.0, a)
        usable = finite[:, list(ALIGNMENT_NODES)]
        depth_ok = ok & ~ha & (usable.sum(axis=-1) >= 3)
    idx = np.flatnonzero(depth_ok)

    angles = g.copy()
    alpha_used = np.zeros((n, N_ANGLES))
    depth_angles = np.full((n, N_ANGLES), np.nan)
    depth_alpha = np.zeros((n, N_ANGLES))
    chain = np.zeros((n, N_CHAIN_FEATURES))
    R_out = R_fb.copy()
    p_out = p_fb.copy()
    joints_out = fk_H @ np.swapaxes(R_fb, -1, -2) + p_fb[:, None, :]

    if idx.size:
        d_m = d[idx]
        a_m = a[idx]
        usable_m = usable[idx]
        fk_m = fk_H[idx]
        template = alignment_template(shape)
        w = np.where(
            usable_m,
            prm.alignment_weight_floor
            + (1.0 - prm.alignment_weight_floor) * a_m[:, ALIGNMENT_NODES],
            0.0,
        )
        # Three usable nodes on one line would leave a rotation free; the wrist nodes and the
        # bases are never collinear on a hand, so this is only a degenerate-input guard.
        target = np.where(usable_m[..., None], d_m[:, ALIGNMENT_NODES, :], 0.0)
        fit = kabsch(target, np.broadcast_to(template, target.shape), w)
        glove_Sc = fk_m @ np.swapaxes(fit.R_a_b, -1, -2) + fit.t_a_b[:, None, :]

        # Missing depth joints take the aligned glove joints; their α is 0 already.
        d_fill = np.where(np.isfinite(d_m), d_m, glove_Sc)
        nodes = glove_Sc.copy()
        ns = list(_NODE_SET)
        an = a_m[:, ns, None]
        nodes[:, ns, :] = an * d_fill[:, ns, :] + (1.0 - an) * glove_Sc[:, ns, :]
        R_m, p_m = hand_frame_from_joints(nodes, shape)

        # Depth chains moved onto the merged bases: same finger angles, measured in the merged
        # hand frame (IK recomputes the frame from the seven nodes, now the merged ones).
        d_ik = d_fill.copy()
        shift = nodes[:, FINGER_CHAINS[:, 0], :] - d_fill[:, FINGER_CHAINS[:, 0], :]
        d_ik[:, FINGER_CHAINS, :] += shift[:, :, None, :]
        d_ik[:, ns, :] = nodes[:, ns, :]
        th_d = inverse_kinematics(d_ik, shape)

        a_ang = angle_alpha(a_m, prm.merge.alpha_reduction)
        if prm.merge.uses_chain:
            d_H = (d_ik - p_m[:, None, :]) @ R_m
            chain[idx] = chain_disagreement(d_H, fk_m, a_m)
        th, w_ang = prm.merge.merge(
            g[idx], th_d, a_ang, chain[idx] if prm.merge.uses_chain else None
        )
        depth_alpha[idx] = a_ang
        fk_merged = forward_kinematics(th, shape)
        angles[idx] = th
        alpha_used[idx] = w_ang
        depth_angles[idx] = th_d
        R_out[idx] = R_m
        p_out[idx] = p_m
        joints_out[idx] = _hang_chains(nodes, fk_merged, R_m)

    source = _finger_sources(alpha_used)
    hand_mode = np.where(depth_ok, HAND_MODES[0], HAND_MODES[1])
    placed = depth_ok | have_fb
    return LocalFusionBatch(
        angles=angles,
        joints_Sc=joints_out,
        alpha_used=alpha_used,
        source=source,
        R_Sc_H=R_out,
        p_Sc_H=p_out,
        hand_mode=hand_mode,
        placed=placed,
        depth_angles=depth_angles,
        depth_alpha=depth_alpha,
        chain_disagreement=chain,
    )


def _finger_sources(alpha_used: FloatArray) -> NDArray[np.str_]:
    in_f = _ANGLE_FINGER_MASK[None, :, :]
    w = alpha_used[:, None, :]
    all_zero = np.all(np.where(in_f, w <= 0.0, True), axis=-1)
    all_one = np.all(np.where(in_f, w >= 1.0, True), axis=-1)
    out = np.full(all_zero.shape, SOURCES[0], dtype="<U6")
    out[all_one] = SOURCES[2]
    out[all_zero] = SOURCES[1]
    return out


def fuse_local(
    glove_angles: ArrayLike,
    shape: HandShape,
    *,
    joints_Sc: ArrayLike | None = None,
    alpha: ArrayLike | None = None,
    finger_ambiguous: ArrayLike | None = None,
    hand_ambiguous: bool | None = None,
    fallback_R_Sc_H: ArrayLike | None = None,
    fallback_p_Sc_H: ArrayLike | None = None,
    params: LocalFusionParams | None = None,
) -> LocalFusionResult:
    """Merge the depth and glove hand poses of one frame (see :func:`fuse_local_batch`).

    Parameters
    ----------
    glove_angles : array_like, shape (21,), rad
        Glove pose H_G.
    shape : HandShape
        The subject's hand geometry.
    joints_Sc : array_like, shape (23, 3), m, optional
        Depth pose in the camera frame (NaN joints allowed); None when no hand was found.
    alpha : array_like, shape (23,), optional
        Heatmap confidence per joint; required with ``joints_Sc``.
    finger_ambiguous : array_like, shape (5,), bool, optional
        Computed from ``alpha`` if omitted.
    hand_ambiguous : bool, optional
        Computed from ``alpha`` if omitted.
    fallback_R_Sc_H : array_like, shape (3, 3), optional
    fallback_p_Sc_H : array_like, shape (3,), m, optional
        Last known or predicted hand pose for a glove-only result.
    params : LocalFusionParams, optional

    Returns
    -------
    LocalFusionResult

    Raises
    ------
    ShapeError
        On wrong shapes or values (see :func:`fuse_local_batch`).
    """
    g = check_shape(glove_angles, (N_ANGLES,), "glove_angles")
    if g.shape != (N_ANGLES,):
        raise ShapeError(f"glove_angles must have shape ({N_ANGLES},), got {g.shape}")

    def row(x: ArrayLike | None, want: tuple[int, ...], name: str) -> NDArray | None:
        if x is None:
            return None
        arr = np.asarray(x)
        if arr.shape != want:
            raise ShapeError(f"{name} must have shape {want}, got {arr.shape}")
        return arr[None]

    batch = fuse_local_batch(
        g[None],
        shape,
        joints_Sc=row(joints_Sc, (N_JOINTS, 3), "joints_Sc"),
        alpha=row(alpha, (N_JOINTS,), "alpha"),
        finger_ambiguous=row(finger_ambiguous, (len(FINGERS),), "finger_ambiguous"),
        hand_ambiguous=None if hand_ambiguous is None else np.array([bool(hand_ambiguous)]),
        fallback_R_Sc_H=row(fallback_R_Sc_H, (3, 3), "fallback_R_Sc_H"),
        fallback_p_Sc_H=row(fallback_p_Sc_H, (3,), "fallback_p_Sc_H"),
        params=params,
    )
    return batch[0]


def angle_accuracy(
    angles: ArrayLike, truth: ArrayLike, valid: ArrayLike | None = None
) -> dict[str, float | int | dict[str, float]]:
    """Accuracy of estimated hand angles against reference angles.

    Two figures: the mean absolute error over every angle of every frame (``joint_mae_rad``),
    and the paper's Table 4 metric, the absolute deviation of the per-frame mean joint angle
    (the mean over the 21 angles, the curve of Fig. 8) from the reference's, summarised by its
    mean, median and variance over frames (``mean_angle_dev_rad``).

    Parameters
    ----------
    angles : array_like, shape (N, 21), rad
        Estimates (NaN rows allowed; they count as invalid).
    truth : array_like, shape (N, 21), rad
        Reference angles.
    valid : array_like, shape (N,), bool, optional
        Frames to score; all finite rows if omitted.

    Returns
    -------
    dict
        ``{"frames": int, "joint_mae_rad": float, "mean_angle_dev_rad": {"mean", "median",
        "var"}}``; NaN figures when no frame is valid.

    Raises
    ------
    ShapeError
        On mismatched shapes.
    """
    est = np.asarray(angles, dtype=np.float64)
    ref = check_shape(truth, (N_ANGLES,), "truth")
    if est.shape != ref.shape or est.ndim != 2:
        raise ShapeError(
            f"angles and truth must both have shape (N, 21), got {est.shape}, {ref.shape}"
        )
    keep = np.isfinite(est).all(axis=-1)
    if valid is not None:
        keep &= _bool_rows(valid, est.shape[0], None, "valid")
    if not keep.any():
        nan = float("nan")
        return {
            "frames": 0,
            "joint_mae_rad": nan,
            "mean_angle_dev_rad": {"mean": nan, "median": nan, "var": nan},
        }
    e, r = est[keep], ref[keep]
    dev = np.abs(e.mean(axis=-1) - r.mean(axis=-1))
    return {
        "frames": int(keep.sum()),
        "joint_mae_rad": float(np.mean(np.abs(wrap_angle(e - r)))),
        "mean_angle_dev_rad": {
            "mean": float(dev.mean()),
            "median": float(np.median(dev)),
            "var": float(dev.var()),
        },
    }
