"""How the local fusion merges a depth angle with the glove's: the :class:`Merge` protocol, the
paper's α rule (:class:`AlphaMerge`) and the one registry of merge names (:func:`merge_for`).

Step 4 of :mod:`handctl.fusion.local` merges each of the 21 angles of a frame from the glove's
and the depth's. Three implementations exist:

* :class:`AlphaMerge`, the paper's Eq. 8 applied to angles: ``θ = θ_g + a · wrap(θ_d - θ_g)``
  with ``a`` the angle's α (:func:`handctl.fusion.local.angle_alpha`); nothing fitted;
* :class:`~handctl.fusion.error_model.AngleErrorModel`, minimum-variance weights from per-angle
  error statistics at the angle's α (fitted by ``handctl fit error-model``);
* :class:`~handctl.fusion.learned_merge.LearnedMerge`, the engine's default: a linear correction
  from the whole hand's confidence-gated disagreement, with a recalibration of the glove and a
  temporal stage (fitted by ``handctl fit merge``).

The fusion asks a merge only what the protocol names, never its class. Not in the paper, which
has the α rule alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Literal, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

from handctl.errors import ConfigError
from handctl.fusion.error_model import load_error_model
from handctl.fusion.learned_merge import load_learned_merge
from handctl.fusion.temporal import TemporalMergeParams
from handctl.geometry.checks import FloatArray
from handctl.geometry.rotations import wrap_angle

__all__ = ["MERGES", "AlphaMerge", "Merge", "merge_for"]

AlphaReduction = Literal["min", "mean", "product"]
FingerRule = Literal["glove", "alpha"]


@runtime_checkable
class Merge(Protocol):
    """What the local fusion needs of a merge.

    Attributes
    ----------
    alpha_reduction : {"min", "mean", "product"}
        How the α of the joints an angle depends on become the angle's α
        (:func:`handctl.fusion.local.angle_alpha`).
    ambiguous_finger : {"glove", "alpha"}
        ``"glove"`` (the paper): a finger the confidence rules mark ambiguous takes the glove's
        angles and base joint. ``"alpha"``: the flags are ignored and the finger is merged by
        its (low) α like any other.
    uses_chain : bool
        Whether :meth:`merge` reads the chain features
        (:func:`handctl.fusion.learned_merge.chain_disagreement`); the fusion computes them only
        then.
    temporal : TemporalMergeParams or None
        The memory across frames that goes with the merge (:mod:`handctl.fusion.temporal`);
        None: each frame on its own.
    """

    alpha_reduction: AlphaReduction
    ambiguous_finger: FingerRule
    uses_chain: ClassVar[bool]
    temporal: TemporalMergeParams | None

    def merge(
        self,
        glove: ArrayLike,
        depth: ArrayLike,
        alpha_angle: ArrayLike,
        chain: ArrayLike | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """Merged angles (N, 21) rad and each angle's depth weight (N, 21) in [0, 1], from the
        glove's and the depth's angles (N, 21) rad, their α (N, 21) and, when
        :attr:`uses_chain`, the chain features."""
        ...

    def glove_input(self, model: Any) -> Any:
        """The glove model as this merge takes it (``model`` itself, or a wrapper)."""
        ...


@dataclass(frozen=True)
class AlphaMerge:
    """The paper's α rule (Eq. 8 on angles): ``θ = θ_g + a · wrap(θ_d - θ_g)``, weight ``a``.

    Attributes
    ----------
    alpha_reduction : {"min", "mean", "product"}
        See :class:`Merge` (default ``"min"``: one bad joint spoils the angle whatever the
        others are).
    ambiguous_finger : {"glove", "alpha"}
        See :class:`Merge` (default ``"glove"``, the paper's).
    """

    alpha_reduction: AlphaReduction = "min"
    ambiguous_finger: FingerRule = "glove"
    uses_chain: ClassVar[bool] = False
    temporal: None = None

    def __post_init__(self) -> None:
        if self.alpha_reduction not in ("min", "mean", "product"):
            raise ValueError(
                f"alpha_reduction must be 'min', 'mean' or 'product', got {self.alpha_reduction!r}"
            )
        if self.ambiguous_finger not in ("glove", "alpha"):
            raise ValueError(
                f"ambiguous_finger must be 'glove' or 'alpha', got {self.ambiguous_finger!r}"
            )

    def merge(
        self,
        glove: ArrayLike,
        depth: ArrayLike,
        alpha_angle: ArrayLike,
        chain: ArrayLike | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """See :meth:`Merge.merge` (``chain`` is not read; the inputs are the fusion's own,
        already checked)."""
        g = np.asarray(glove, dtype=np.float64)
        a = np.asarray(alpha_angle, dtype=np.float64)
        return g + a * wrap_angle(np.asarray(depth, dtype=np.float64) - g), a

    def glove_input(self, model: Any) -> Any:
        """``model`` itself."""
        return model


MERGES: tuple[str, ...] = ("learned", "error-model", "alpha")
"""Names :func:`merge_for` knows (besides the path of a learned-merge file)."""


def merge_for(name: str) -> Merge:
    """The merge named on the command line or in a config.

    Parameters
    ----------
    name : str
        ``"learned"`` (the engine's default: the shipped
        :class:`~handctl.fusion.learned_merge.LearnedMerge`, glove recalibration and temporal
        stage included), ``"error-model"`` (the shipped per-angle
        :class:`~handctl.fusion.error_model.AngleErrorModel`), ``"alpha"`` (the paper's rule,
        nothing fitted) or the path of a learned-merge ``.json`` (e.g. one fitted on your own
        rig's takes with ``handctl fit merge``).

    Raises
    ------
    ConfigError
        Another name, or a file that cannot be read as a learned merge.
    """
    if name == "learned":
        return load_learned_merge()
    if name == "error-model":
        return load_error_model()
    if name == "alpha":
        return AlphaMerge()
    if name.endswith(".json"):
        return load_learned_merge(name)
    raise ConfigError(
        f"merge must be one of {', '.join(MERGES)} or a learned-merge .json file, got {name!r}"
    )
