"""A 44-channel capacitive stretch-sensing glove (paper Sec. 4.2, after Glauser et al. 2019).

Layout
------
The channels sit on the dorsal side of a right-hand glove, drawn on a flat pattern grid of
:data:`GRID_SHAPE` = (6, 10) cells. Rows run proximal to distal (0 carpus, 1 metacarpals,
2 knuckles, 3 proximal phalanges, 4 PIP, 5 DIP); columns run radial to ulnar (0 radial edge of
the thumb, 1 thumb, 2 thumb-index web, 3 index, 4 index-middle gap, 5 middle, 6 middle-ring
gap, 7 ring, 8 ring-pinky gap, 9 pinky). Each long finger has five cells along its column
(metacarpal, MCP, proximal phalanx, PIP, DIP), each inter-finger gap three (dorsal, knuckle
abduction, web), the thumb nine (CMC, metacarpal, MCP, IP, two on its radial edge, three in the
web), and six transverse cells span the back of the carpus. 16 cells are empty
(:data:`GRID_MASK`).

Response model
--------------
Every channel reads a capacitance in picofarads. For a pose θ (21 H_G angles, rad):

1. **Skin elongation** over the channel, m: a sum of terms ``arm · scale · φ(Σ c θ)``. ``arm``
   is the dorsal moment arm of the joint (how far the skin lies from the joint axis), scaled
   by the user's digit length relative to the mean hand (bigger fingers are thicker), and φ is
   ``flex`` (full slope for flexion, 0.3 for hyperextension, where dorsal skin wrinkles rather
   than compresses), ``linear`` (a spread between neighbouring digits) or ``square`` (a
   centred sensor bent sideways stretches either way).
2. **Placement along the digit**: the glove slides proximal or distal on each digit, and its
   cells do not all slide alike (the knitted fabric stretches unevenly between the knuckles),
   so each cell along a digit sits off its joint by its own amount and mixes in that fraction
   of its neighbour's elongation.
3. **Twist about the digit**: the glove rotates about each finger differently on each user, so
   the cells leave the dorsal midline: a cell mixes in part of the skin elongation of the
   neighbouring column it has moved towards, and one over the MCP knuckle is stretched
   linearly by sideways bending (abduction), ``arm · sin ψ``, which a centred cell only feels
   to second order.
4. **Strain** = pre-strain + elongation / cell length. The pre-strain depends on the glove fit:
   a digit thicker than the glove's stretches its cells at rest, a thinner one leaves them
   slack, and the girth mismatch is not uniform along a digit (knuckles, phalanges and the
   palm differ from the glove's pattern by different amounts from user to user), so each
   cell has its own pre-strain, which sets where on its nonlinear curve it works.
5. **Sensor**: slack cells read nothing (a smooth soft-plus knee at zero strain), large strain
   saturates (``s_c tanh(strain / s_c)``, with a per-user, per-channel saturation strain
   ``s_c``: how tightly the glove presses a cell against the skin and how far its fabric is
   pre-tensioned change where the curve bends), and capacitance grows with strain,
   ``C = C0 (1 + gain · strain)``, with a per-channel gain (skin contact, fabric tension).
6. **Cross-talk**: the fabric and the traces couple each cell to its grid neighbours, by an
   amount that depends on the user (how tightly the glove is stretched across the hand) and
   on the cell (trace routing, how well the cell is shielded).
7. **Offsets, noise, drift**: per-user offsets, white noise and a slow per-channel random walk.

Every per-user quantity comes from a :class:`GloveFit`, drawn once per subject. The spreads of
:func:`draw_glove_fit` are wide on purpose: a generic pose model fitted on many users meets a
real domain gap on a new one (the paper's generic model erred by 0.361 rad on a new user, and
side-tuning closed much of it), while each user's own mapping stays smooth, monotone in every
flexion and learnable from that user's data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import numpy as np

from handctl.body import ANGLE_INDEX, FINGERS, N_ANGLES, HandShape, hand_shape_from_anthropometry
from handctl.errors import ConfigError, ShapeError

if TYPE_CHECKING:
    from handctl.sim.subject import Subject

N_CHANNELS = 44
"""Number of glove channels."""

GRID_SHAPE: tuple[int, int] = (6, 10)
"""(rows, cols) of the flat glove pattern: rows proximal→distal, columns radial→ulnar."""

GLOVE_RATE_HZ = 60.0
"""Nominal sampling rate of the glove, Hz."""

GLOVE_HAND_LENGTH_M = 0.19
"""Hand length the rig's glove (one size, M) is cut for, m."""

_FINGER_COL = {"index": 3, "middle": 5, "ring": 7, "pinky": 9}
_GAPS = (("index", "middle", 4), ("middle", "ring", 6), ("ring", "pinky", 8))


@dataclass(frozen=True)
class GloveTerm:
    """One contribution to a channel's skin elongation.

    Attributes
    ----------
    combo : tuple of (angle name, coefficient)
        The angles' linear combination, rad, fed to the response shape.
    arm_m : float
        Dorsal moment arm at the mean hand, m (elongation per radian of a ``flex`` or
        ``linear`` term).
    mode : str
        ``"flex"``, ``"linear"`` or ``"square"`` (see the module docstring).
    digit : str
        The digit whose size scales the arm (one of :data:`handctl.body.FINGERS`).
    """

    combo: tuple[tuple[str, float], ...]
    arm_m: float
    mode: str
    digit: str


@dataclass(frozen=True)
class GloveChannel:
    """One glove channel: its name, its grid cell and what stretches it.

    Attributes
    ----------
    name : str
        Unique channel name.
    row, col : int
        Cell in :data:`GRID_SHAPE`.
    digit : str or None
        Digit whose column the cell belongs to (placement shifts mix cells along it), None for
        gaps, web and carpus cells.
    length_m : float
        Rest length of the sensing cell, m.
    c0_pF : float
        Capacitance at zero strain, pF (the glove unit's own value; proportional to the cell's
        electrode area).
    terms : tuple of GloveTerm
        Elongation contributions.
    """

    name: str
    row: int
    col: int
    digit: str | None
    length_m: float
    c0_pF: float
    terms: tuple[GloveTerm, ...]


def _t(combo: dict[str, float], arm_mm: float, mode: str, digit: str) -> GloveTerm:
    return GloveTerm(tuple(combo.items()), arm_mm * 1e-3, mode, digit)


def _gap_spread(a: str, b: str) -> dict[str, float]:
    """Angle combination that opens the gap between neighbouring fingers a and b.

    H_G abduction is positive away from the middle finger (radial for index and middle, ulnar
    for ring and pinky).
    """
    sign = {"index": 1.0, "middle": 1.0, "ring": -1.0, "pinky": -1.0}  # +1: radial
    return {f"{a}_mcp_abd": sign[a], f"{b}_mcp_abd": -sign[b]}


def _build_layout() -> tuple[GloveChannel, ...]:
    rows: list[GloveChannel] = []
    for f, col in _FINGER_COL.items():
        mcp, abd, pip, dip = (f"{f}_mcp_flex", f"{f}_mcp_abd", f"{f}_pip_flex", f"{f}_dip_flex")
        rows += [
            GloveChannel(
                f"{f}_metacarpal", 1, col, f, 0.025, 40.0, (_t({mcp: 1.0}, 3.5, "flex", f),)
            ),
            GloveChannel(
                f"{f}_mcp",
                2,
                col,
                f,
                0.020,
                45.0,
                (_t({mcp: 1.0}, 10.0, "flex", f), _t({abd: 1.0}, 6.0, "square", f)),
            ),
            GloveChannel(
                f"{f}_proximal",
                3,
                col,
                f,
                0.020,
                40.0,
                (_t({mcp: 1.0}, 3.0, "flex", f), _t({pip: 1.0}, 3.0, "flex", f)),
            ),
            GloveChannel(f"{f}_pip", 4, col, f, 0.018, 40.0, (_t({pip: 1.0}, 8.0, "flex", f),)),
            GloveChannel(
                f"{f}_dip",
                5,
                col,
                f,
                0.015,
                32.0,
                (_t({dip: 1.0}, 6.0, "flex", f), _t({pip: 1.0}, 1.0, "flex", f)),
            ),
        ]
    for a, b, col in _GAPS:
        spread = _gap_spread(a, b)
        ma, mb = f"{a}_mcp_flex", f"{b}_mcp_flex"
        rows += [
            GloveChannel(
                f"{a}_{b}_dorsal",
                1,
                col,
                None,
                0.015,
                28.0,
                (_t(spread, 5.0, "linear", b), _t({ma: 0.5, mb: 0.5}, 1.5, "flex", b)),
            ),
            GloveChannel(
                f"{a}_{b}_abd",
                2,
                col,
                None,
                0.015,
                30.0,
                (_t(spread, 14.0, "linear", b), _t({ma: 0.5, mb: 0.5}, 2.0, "flex", b)),
            ),
            GloveChannel(
                f"{a}_{b}_web",
                3,
                col,
                None,
                0.015,
                28.0,
                (_t(spread, 9.0, "linear", b), _t({ma: 1.0, mb: -1.0}, 4.0, "square", b)),
            ),
        ]
    th = "thumb"
    rows += [
        GloveChannel(
            "thumb_cmc",
            0,
            1,
            th,
            0.022,
            42.0,
            (
                _t({"thumb_cmc_flex": 1.0}, 10.0, "flex", th),
                _t({"thumb_cmc_abd": 1.0}, 3.0, "linear", th),
            ),
        ),
        GloveChannel(
            "thumb_metacarpal",
            1,
            1,
            th,
            0.022,
            40.0,
            (
                _t({"thumb_cmc_flex": 1.0}, 4.0, "flex", th),
                _t({"thumb_rot": 1.0}, 7.0, "linear", th),
            ),
        ),
        GloveChannel(
            "thumb_mcp", 2, 1, th, 0.018, 40.0, (_t({"thumb_mcp_flex": 1.0}, 9.0, "flex", th),)
        ),
        GloveChannel(
            "thumb_ip",
            3,
            1,
            th,
            0.016,
            34.0,
            (
                _t({"thumb_ip_flex": 1.0}, 7.0, "flex", th),
                _t({"thumb_mcp_flex": 1.0}, 1.5, "flex", th),
            ),
        ),
        GloveChannel(
            "thumb_radial_cmc",
            1,
            0,
            None,
            0.020,
            34.0,
            (
                _t({"thumb_cmc_abd": 1.0}, 9.0, "linear", th),
                _t({"thumb_rot": 1.0}, 5.0, "linear", th),
            ),
        ),
        GloveChannel(
            "thumb_radial_mcp",
            2,
            0,
            None,
            0.018,
            30.0,
            (
                _t({"thumb_rot": 1.0}, 6.0, "square", th),
                _t({"thumb_mcp_flex": 1.0}, 3.0, "flex", th),
                _t({"thumb_cmc_abd": 1.0}, 3.0, "linear", th),
            ),
        ),
        GloveChannel(
            "thumb_web_proximal",
            1,
            2,
            None,
            0.020,
            34.0,
            (_t({"thumb_cmc_abd": 1.0, "thumb_cmc_flex": -0.5}, 11.0, "linear", th),),
        ),
        GloveChannel(
            "thumb_web",
            2,
            2,
            None,
            0.020,
            36.0,
            (
                _t(
                    {"thumb_cmc_abd": 1.0, "thumb_cmc_flex": -0.5, "index_mcp_abd": -0.5},
                    14.0,
                    "linear",
                    th,
                ),
            ),
        ),
        GloveChannel(
            "thumb_web_distal",
            3,
            2,
            None,
            0.018,
            30.0,
            (
                _t({"thumb_cmc_abd": 1.0, "index_mcp_abd": -0.8}, 9.0, "linear", th),
                _t({"index_mcp_flex": 1.0}, 3.0, "flex", "index"),
            ),
        ),
    ]
    carpal_terms: dict[int, tuple[GloveTerm, ...]] = {
        3: (
            _t({"index_mcp_flex": 1.0}, 2.5, "flex", "index"),
            _t({"thumb_rot": 1.0}, 4.0, "linear", th),
            _t({"thumb_cmc_flex": 1.0}, 3.0, "flex", th),
        ),
        4: (
            _t({"index_mcp_flex": 0.5, "middle_mcp_flex": 0.5}, 3.0, "flex", "middle"),
            _t(_gap_spread("index", "middle"), 3.0, "linear", "middle"),
        ),
        5: (
            _t({"middle_mcp_flex": 1.0}, 3.0, "flex", "middle"),
            _t({"thumb_rot": 1.0}, 2.0, "linear", th),
        ),
        6: (
            _t({"middle_mcp_flex": 0.5, "ring_mcp_flex": 0.5}, 3.0, "flex", "ring"),
            _t(_gap_spread("middle", "ring"), 3.0, "linear", "ring"),
        ),
        7: (
            _t({"ring_mcp_flex": 1.0}, 4.0, "flex", "ring"),
            _t({"pinky_mcp_flex": 1.0}, 2.0, "flex", "pinky"),
        ),
        8: (
            _t({"pinky_mcp_flex": 1.0}, 5.0, "flex", "pinky"),
            _t(_gap_spread("ring", "pinky"), 3.0, "linear", "pinky"),
        ),
    }
    for col, terms in carpal_terms.items():
        rows.append(GloveChannel(f"carpal_{col}", 0, col, None, 0.025, 36.0, terms))
    return tuple(rows)


GLOVE_LAYOUT: tuple[GloveChannel, ...] = _build_layout()
"""The 44 channels, in the order of every (..., 44) glove array in handctl."""

CHANNEL_NAMES: tuple[str, ...] = tuple(c.name for c in GLOVE_LAYOUT)
CHANNEL_INDEX: dict[str, int] = {n: i for i, n in enumerate(CHANNEL_NAMES)}

_GRID_INDEX = np.array([[c.row, c.col] for c in GLOVE_LAYOUT], dtype=np.intp)
_GRID_INDEX.setflags(write=False)

GRID_MASK: np.ndarray = np.zeros(GRID_SHAPE, dtype=bool)
"""(6, 10) True where a cell holds a channel."""
GRID_MASK[_GRID_INDEX[:, 0], _GRID_INDEX[:, 1]] = True
GRID_MASK.setflags(write=False)


def channel_grid_index() -> np.ndarray:
    """Grid cell of every channel.

    Returns
    -------
    (44, 2) intp
        ``(row, col)`` in :data:`GRID_SHAPE` of each channel, in :data:`CHANNEL_NAMES` order.
    """
    return _GRID_INDEX.copy()


def readings_to_grid(readings: np.ndarray, fill: float = 0.0) -> np.ndarray:
    """Scatter channel values onto the glove grid (the glove network's 2-D input).

    Parameters
    ----------
    readings : (..., 44)
        Channel values in :data:`CHANNEL_NAMES` order.
    fill : float
        Value of the empty cells.

    Returns
    -------
    (..., 6, 10)
        Same dtype as ``readings``.
    """
    r = np.asarray(readings)
    if r.ndim < 1 or r.shape[-1] != N_CHANNELS:
        raise ShapeError(f"readings must have shape (..., {N_CHANNELS}), got {r.shape}")
    grid = np.full((*r.shape[:-1], *GRID_SHAPE), fill, dtype=r.dtype)
    grid[..., _GRID_INDEX[:, 0], _GRID_INDEX[:, 1]] = r
    return grid


def _neighbour_matrix() -> np.ndarray:
    """(44, 44) row-normalised adjacency of channels sharing a grid edge."""
    cell = {(int(r), int(c)): i for i, (r, c) in enumerate(_GRID_INDEX)}
    adj = np.zeros((N_CHANNELS, N_CHANNELS))
    for i, (r, c) in enumerate(_GRID_INDEX):
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            j = cell.get((int(r) + dr, int(c) + dc))
            if j is not None:
                adj[i, j] = 1.0
    return adj / np.maximum(adj.sum(axis=1, keepdims=True), 1.0)


_NEIGHBOURS = _neighbour_matrix()

# Digit columns along which placement shifts mix neighbouring cells: (digit, channel indices
# proximal→distal).
_DIGIT_COLUMNS: tuple[tuple[int, np.ndarray], ...] = tuple(
    (
        FINGERS.index(d),
        np.array(
            sorted(
                (i for i, c in enumerate(GLOVE_LAYOUT) if c.digit == d),
                key=lambda i: GLOVE_LAYOUT[i].row,
            ),
            dtype=np.intp,
        ),
    )
    for d in FINGERS
)

# Response-shape constants. The flexion shape is 0.65 x + 0.35 sqrt(x² + w²) - 0.35 w: slope 1
# for flexion, 0.3 for hyperextension, with a knee of width w.
_FLEX_KNEE_RAD = 0.1
_SLACK_KNEE = 0.015  # strain width of the soft-plus knee where a slack cell starts to read
_SATURATION_STRAIN = 0.8  # median strain scale of the tanh saturation
# Pre-strain of every cell on a hand that fits the glove exactly: a stretch glove is worn
# pre-tensioned, so that digits somewhat thinner than the glove's still keep their cells taut.
_NOMINAL_PRESTRAIN = 0.1
_FIT_PRESTRAIN_SLOPE = 1.0  # extra pre-strain per unit of relative oversize of the digit
_MAX_SHIFT = 0.9  # largest placement shift of a cell, fraction of the cell spacing
_TWIST_MIX = 1.2  # share of the neighbouring column's elongation per unit of sin(twist)
_MAX_TWIST_MIX = 0.5
_TWIST_ABD_ARM_MM = 10.0  # dorsal arm of the MCP knuckle that abduction stretches when twisted
_MAX_CROSSTALK = 0.45  # per channel, below the GloveFit bound of 0.5

# Between-user spreads of draw_glove_fit (standard deviations; "LOG" ones of the logarithm).
_GIRTH_SD = 0.14
_DIGIT_GAIN_LOG_SD = 0.4
_PLACEMENT_SD = 0.5
_CELL_SHIFT_SD = 0.25
_TWIST_SD_RAD = 0.35
_PRESTRAIN_SD = 0.04
_SATURATION_LOG_SD = 0.5
_GAIN_LOG_SD = 0.3
_OFFSET_SD_PF = 7.0
_CROSSTALK_RANGE = (0.05, 0.35)
_CROSSTALK_LOG_SD = 0.4


@dataclass(frozen=True, eq=False)
class GloveFit:
    """How one user's hand fits the glove: every user-dependent parameter of the response.

    Attributes
    ----------
    hand_length_m : float
        The user's hand length, m.
    glove_hand_length_m : float
        Hand length the glove is cut for, m.
    digit_fit : (5,) float
        Per digit (thumb first), the digit's size relative to the glove's, 1 = exact fit
        (hand-length ratio times a girth factor); > 1 stretches the cells at rest.
    arm_scale : (5,) float
        Per digit, the user's digit length over the mean hand's: scales the dorsal moment arms.
    placement_shift : (5,) float
        Per digit, where the glove sits along it, as a fraction of the spacing of its cells:
        > 0 distal (each cell mixes in that fraction of its distal neighbour), < 0 proximal.
    cell_shift : (44,) float
        Per channel, how much further its cell slid than the digit's glove as a whole, same
        unit (only cells along a digit use it; the fabric stretches unevenly).
    twist_rad : (5,) float
        Per digit, rotation of the glove about the digit's long axis, rad, > 0 towards the
        ulnar side (the cells leave the dorsal midline, see the module docstring).
    prestrain_jitter : (44,) float
        Per channel, extra pre-strain from the non-uniform girth mismatch, wrinkles and seams,
        dimensionless.
    saturation_strain : (44,) float
        Per channel, the strain scale of the sensor's saturation, dimensionless (smaller:
        the response flattens earlier).
    channel_gain : (44,) float
        Per channel, multiplicative sensitivity (contact with the skin, fabric tension).
    channel_offset_pF : (44,) float
        Per channel, additive reading offset, pF.
    crosstalk : float
        The user's cross-talk level: the fraction of the neighbours' mean capacitance change a
        typical cell picks up.
    crosstalk_scale : (44,) float
        Per channel, its cross-talk relative to ``crosstalk`` (trace routing, shielding).
    """

    hand_length_m: float
    glove_hand_length_m: float
    digit_fit: np.ndarray
    arm_scale: np.ndarray
    placement_shift: np.ndarray
    cell_shift: np.ndarray
    twist_rad: np.ndarray
    prestrain_jitter: np.ndarray
    saturation_strain: np.ndarray
    channel_gain: np.ndarray
    channel_offset_pF: np.ndarray
    crosstalk: float
    crosstalk_scale: np.ndarray

    def __post_init__(self) -> None:
        sizes = {
            "digit_fit": 5,
            "arm_scale": 5,
            "placement_shift": 5,
            "cell_shift": N_CHANNELS,
            "twist_rad": 5,
            "prestrain_jitter": N_CHANNELS,
            "saturation_strain": N_CHANNELS,
            "channel_gain": N_CHANNELS,
            "channel_offset_pF": N_CHANNELS,
            "crosstalk_scale": N_CHANNELS,
        }
        for name, n in sizes.items():
            a = np.array(getattr(self, name), dtype=float)
            if a.shape != (n,) or not np.all(np.isfinite(a)):
                raise ShapeError(f"GloveFit.{name} must be {n} finite values, got {a.shape}")
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        if np.any(self.arm_scale <= 0) or np.any(self.digit_fit <= 0):
            raise ValueError("GloveFit.arm_scale and digit_fit must be positive")
        for name in ("channel_gain", "saturation_strain"):
            if np.any(getattr(self, name) <= 0):
                raise ValueError(f"GloveFit.{name} must be positive")
        if np.any(self.crosstalk_scale < 0) or np.any(np.abs(self.twist_rad) >= math.pi / 2):
            raise ValueError("GloveFit.crosstalk_scale must be >= 0 and |twist_rad| < pi/2")
        if not 0.0 <= self.crosstalk < 0.5:
            raise ValueError(f"GloveFit.crosstalk must be in [0, 0.5), got {self.crosstalk}")

    @property
    def fit_ratio(self) -> float:
        """Hand length over the glove's design hand length."""
        return self.hand_length_m / self.glove_hand_length_m

    def as_dict(self) -> dict[str, object]:
        """JSON-able form (lists of floats)."""
        out: dict[str, object] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.tolist() if isinstance(v, np.ndarray) else float(v)
        return out

    @classmethod
    def from_dict(cls, d: dict[str, object]) -> GloveFit:
        """Inverse of :meth:`as_dict`."""
        missing = [f.name for f in fields(cls) if f.name not in d]
        if missing:
            raise ValueError(f"glove fit is missing {', '.join(missing)}")
        return cls(**{f.name: d[f.name] for f in fields(cls)})  # type: ignore[arg-type]


_CHANNEL_DIGIT = np.array(
    [FINGERS.index(c.digit) if c.digit is not None else -1 for c in GLOVE_LAYOUT]
)


def _per_channel(per_digit: np.ndarray, other: float) -> np.ndarray:
    """(44,) each channel's digit's value of ``per_digit`` (5,), ``other`` for cells of none."""
    return np.where(_CHANNEL_DIGIT >= 0, per_digit[_CHANNEL_DIGIT], other)


_MEAN_BONES = hand_shape_from_anthropometry(GLOVE_HAND_LENGTH_M).bone_lengths_m.sum(axis=1)


def draw_glove_fit(
    hand: HandShape,
    rng: np.random.Generator,
    glove_hand_length_m: float = GLOVE_HAND_LENGTH_M,
) -> GloveFit:
    """Draw how a user's hand fits the glove.

    Parameters
    ----------
    hand : HandShape
        The user's hand geometry (its digit lengths set the moment arms and the fit).
    rng : numpy.random.Generator
        Source of the user's fit variation.
    glove_hand_length_m : float
        Hand length the glove is cut for, m.

    Returns
    -------
    GloveFit

    Notes
    -----
    The spreads (module constants ``_*_SD``) and their physical reasons, for a one-size glove:

    - girth factor per digit, σ 14 % (clipped to ±25 %): finger circumference varies a lot at
      a given length; it sets the digit's pre-strain, i.e. where its cells work on their curve;
    - placement along each digit: -3 cell spacings per unit of relative digit length (the
      cells are cut for the glove's joints) plus σ 0.5 spacing, and σ 0.25 more per cell;
    - twist about each digit, σ 0.35 rad: the glove rotates as it is pulled on;
    - per-cell pre-strain, σ 0.04: the girth mismatch differs along the digit;
    - saturation strain, log-σ 0.5 about 0.8: pressure against the skin and pre-tension;
    - gain, log-σ 0.4 per digit (how firmly the glove finger presses its cells on) and 0.3 per
      channel (skin contact of each cell);
    - offset σ 7 pF: the rest capacitance depends on how the glove lies and on the leads;
    - cross-talk level U(0.05, 0.35) per user, log-σ 0.4 per channel.

    With these a network trained on 250 such users errs by about 0.22 rad on a new one
    (``docs/glove_model.md``), while one trained on the user's own true angles errs by
    0.04-0.08 rad.
    """
    if not 0.05 < glove_hand_length_m < 0.5:
        raise ConfigError(f"glove_hand_length_m must be in metres, got {glove_hand_length_m}")
    hand_length = hand.hand_length_m
    arm_scale = hand.bone_lengths_m.sum(axis=1) / _MEAN_BONES
    # Digit length relative to the glove's finger: a longer digit leaves the cells (cut for
    # the glove's own joints) proximal of its joints, a shorter one bunches them distal.
    digit_over_glove = arm_scale * (GLOVE_HAND_LENGTH_M / glove_hand_length_m)
    # Girth is not length: a digit can be thick or slender for its length.
    girth = np.clip(1.0 + _GIRTH_SD * rng.standard_normal(5), 0.75, 1.25)
    placement = -3.0 * (digit_over_glove - 1.0) + _PLACEMENT_SD * rng.standard_normal(5)
    # A glove finger that fits loosely presses all its cells less firmly against the skin.
    digit_gain = _per_channel(_DIGIT_GAIN_LOG_SD * rng.standard_normal(5), 0.0)
    return GloveFit(
        hand_length_m=hand_length,
        glove_hand_length_m=glove_hand_length_m,
        digit_fit=(hand_length / glove_hand_length_m) * girth,
        arm_scale=arm_scale,
        placement_shift=np.clip(placement, -_MAX_SHIFT, _MAX_SHIFT),
        cell_shift=_CELL_SHIFT_SD * rng.standard_normal(N_CHANNELS),
        twist_rad=np.clip(_TWIST_SD_RAD * rng.standard_normal(5), -0.7, 0.7),
        prestrain_jitter=_PRESTRAIN_SD * rng.standard_normal(N_CHANNELS),
        saturation_strain=np.clip(
            _SATURATION_STRAIN * np.exp(_SATURATION_LOG_SD * rng.standard_normal(N_CHANNELS)),
            0.3,
            2.0,
        ),
        channel_gain=np.clip(
            np.exp(digit_gain + _GAIN_LOG_SD * rng.standard_normal(N_CHANNELS)), 0.4, 2.2
        ),
        channel_offset_pF=_OFFSET_SD_PF * rng.standard_normal(N_CHANNELS),
        crosstalk=float(rng.uniform(*_CROSSTALK_RANGE)),
        crosstalk_scale=np.clip(
            np.exp(_CROSSTALK_LOG_SD * rng.standard_normal(N_CHANNELS)), 0.3, 2.5
        ),
    )


@dataclass(frozen=True)
class GloveNoise:
    """Noise of the glove's readings.

    Attributes
    ----------
    white_pF : float
        Per-sample white noise per channel at :data:`GLOVE_RATE_HZ`, pF.
    drift_pF_per_sqrt_s : float
        Per-channel random-walk drift (temperature, sensor creep), pF/√s: about 0.15 pF after
        a minute, 0.5 pF after ten.
    """

    white_pF: float = 0.05
    drift_pF_per_sqrt_s: float = 0.02

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"GloveNoise.{f.name} must be a finite number >= 0, got {v!r}")


# Per-term tables, flattened over all channels, for a vectorised response.
def _term_tables() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    combos, arms, modes, digits, owners = [], [], [], [], []
    mode_code = {"flex": 0, "linear": 1, "square": 2}
    for ci, ch in enumerate(GLOVE_LAYOUT):
        for term in ch.terms:
            row = np.zeros(N_ANGLES)
            for name, coef in term.combo:
                row[ANGLE_INDEX[name]] = coef
            combos.append(row)
            arms.append(term.arm_m)
            modes.append(mode_code[term.mode])
            digits.append(FINGERS.index(term.digit))
            owners.append(ci)
    return (np.array(combos), np.array(arms), np.array(modes), np.array(digits), np.array(owners))


_COMBO, _ARM, _MODE, _TERM_DIGIT, _TERM_OWNER = _term_tables()
_OWNER_MATRIX = np.zeros((N_CHANNELS, _COMBO.shape[0]))
_OWNER_MATRIX[_TERM_OWNER, np.arange(_COMBO.shape[0])] = 1.0
_LENGTH = np.array([c.length_m for c in GLOVE_LAYOUT])
_C0 = np.array([c.c0_pF for c in GLOVE_LAYOUT])


def _shape_terms(x: np.ndarray) -> np.ndarray:
    """Response shapes φ of the term inputs x (..., K) rad, by each term's mode."""
    w = _FLEX_KNEE_RAD
    flex = 0.65 * x + 0.35 * (np.sqrt(x * x + w * w) - w)
    return np.where(_MODE == 0, flex, np.where(_MODE == 1, x, 0.5 * x * x))


def _placement_matrix(digit_shift: np.ndarray, cell_shift: np.ndarray) -> np.ndarray:
    """(44, 44) mixing of each cell's elongation with its neighbour along the same digit.

    A cell's shift is its digit's plus its own, clipped to :data:`_MAX_SHIFT`; > 0 mixes in
    the distal neighbour, < 0 the proximal one (none at the ends of the column).
    """
    mix = np.eye(N_CHANNELS)
    for d, idx in _DIGIT_COLUMNS:
        for k, ci in enumerate(idx):
            s = float(np.clip(digit_shift[d] + cell_shift[ci], -_MAX_SHIFT, _MAX_SHIFT))
            nb = k + (1 if s > 0 else -1)
            if 0 <= nb < len(idx) and s != 0.0:
                mix[ci, ci] = 1.0 - abs(s)
                mix[ci, idx[nb]] = abs(s)
    return mix


_CELL_OF = {(int(r), int(c)): i for i, (r, c) in enumerate(_GRID_INDEX)}


def _twist_matrix(twist_rad: np.ndarray) -> np.ndarray:
    """(44, 44) mixing of each digit cell's elongation with the cell beside it.

    A glove twisted by ψ about a digit moves its cells towards the neighbouring column on
    that side (ulnar for ψ > 0), so they mix in ``min(0.5, 1.2 |sin ψ|)`` of its elongation.
    """
    mix = np.eye(N_CHANNELS)
    for d, idx in _DIGIT_COLUMNS:
        share = min(_MAX_TWIST_MIX, _TWIST_MIX * abs(math.sin(float(twist_rad[d]))))
        step = 1 if twist_rad[d] > 0 else -1
        for ci in idx:
            j = _CELL_OF.get((int(_GRID_INDEX[ci, 0]), int(_GRID_INDEX[ci, 1]) + step))
            if j is not None and share > 0.0:
                mix[ci, ci] = 1.0 - share
                mix[ci, j] = share
    return mix


def _twist_abduction(twist_rad: np.ndarray, arm_scale: np.ndarray) -> np.ndarray:
    """(44, 21) linear elongation, m/rad, of the MCP cells by abduction of a twisted glove."""
    out = np.zeros((N_CHANNELS, N_ANGLES))
    for f in _FINGER_COL:
        d = FINGERS.index(f)
        out[CHANNEL_INDEX[f"{f}_mcp"], ANGLE_INDEX[f"{f}_mcp_abd"]] = (
            math.sin(float(twist_rad[d])) * _TWIST_ABD_ARM_MM * 1e-3 * float(arm_scale[d])
        )
    return out


class GloveModel:
    """One user's glove: a smooth nonlinear map from H_G angles to 44 capacitances.

    Build it with :meth:`for_subject`. :meth:`response` is the noiseless map; :meth:`readings`
    adds noise and drift to a whole sequence; :meth:`stream` gives a :class:`GloveStream` that
    carries the drift from one block to the next.

    Parameters
    ----------
    fit : GloveFit
        The user's fit.
    noise : GloveNoise
        Noise model.
    rng : numpy.random.Generator
        Default source of noise for :meth:`readings`.
    """

    def __init__(self, fit: GloveFit, noise: GloveNoise, rng: np.random.Generator) -> None:
        self.fit = fit
        self.noise = noise
        self._rng = rng
        fit_by_channel = np.where(
            _CHANNEL_DIGIT >= 0, fit.digit_fit[_CHANNEL_DIGIT], fit.digit_fit[1:].mean()
        )
        self.prestrain = (
            _NOMINAL_PRESTRAIN
            + _FIT_PRESTRAIN_SLOPE * (fit_by_channel - 1.0)
            + fit.prestrain_jitter
        )
        """(44,) strain of each cell with the hand open and flat, dimensionless."""
        self._term_arm = _ARM * fit.arm_scale[_TERM_DIGIT]
        along = _placement_matrix(fit.placement_shift, fit.cell_shift)
        self._elongation_mix = _twist_matrix(fit.twist_rad) @ along @ _OWNER_MATRIX
        self._twist_abd = _twist_abduction(fit.twist_rad, fit.arm_scale)
        coupling = np.minimum(fit.crosstalk * fit.crosstalk_scale, _MAX_CROSSTALK)
        self._crosstalk = np.eye(N_CHANNELS) + coupling[:, None] * _NEIGHBOURS

    @classmethod
    def for_subject(
        cls,
        subject_or_fit: Subject | GloveFit,
        rng: np.random.Generator,
        noise: GloveNoise | None = None,
        *,
        redon: bool = True,
    ) -> GloveModel:
        """The glove as worn by a subject in one session.

        Parameters
        ----------
        subject_or_fit : Subject or GloveFit
            A :class:`handctl.sim.subject.Subject` (its ``glove_fit`` is used) or a fit.
        rng : numpy.random.Generator
            Session randomness: how the glove sits this time (small changes of placement and
            offsets each time it is put on, when ``redon``) and the default noise source.
        noise : GloveNoise, optional
            Noise model; defaults when omitted.
        redon : bool
            Perturb the fit a little, as taking the glove off and on again does.

        Returns
        -------
        GloveModel
        """
        fit = getattr(subject_or_fit, "glove_fit", subject_or_fit)
        if not isinstance(fit, GloveFit):
            raise ConfigError(
                f"expected a Subject or a GloveFit, got {type(subject_or_fit).__name__}"
            )
        donning_rng, noise_rng = rng.spawn(2)
        if redon:
            d = fit.as_dict()
            d["placement_shift"] = np.clip(
                fit.placement_shift + 0.05 * donning_rng.standard_normal(5), -0.7, 0.7
            )
            d["channel_offset_pF"] = fit.channel_offset_pF + 0.3 * donning_rng.standard_normal(
                N_CHANNELS
            )
            d["twist_rad"] = np.clip(
                fit.twist_rad + 0.03 * donning_rng.standard_normal(5), -0.7, 0.7
            )
            fit = GloveFit.from_dict(d)
        return cls(fit, GloveNoise() if noise is None else noise, noise_rng)

    @property
    def rest_capacitance_pF(self) -> np.ndarray:
        """(44,) noiseless readings with every angle zero, pF."""
        return self.response(np.zeros(N_ANGLES))

    def response(self, angles: np.ndarray) -> np.ndarray:
        """Noiseless readings for joint angles.

        Parameters
        ----------
        angles : (..., 21)
            H_G angles in :data:`handctl.body.ANGLE_NAMES` order, rad.

        Returns
        -------
        (..., 44) float64
            Capacitance of every channel, pF.
        """
        a = np.asarray(angles, dtype=float)
        if a.ndim < 1 or a.shape[-1] != N_ANGLES:
            raise ShapeError(f"angles must have shape (..., {N_ANGLES}), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ShapeError("angles must be finite")
        elongation_terms = self._term_arm * _shape_terms(a @ _COMBO.T)
        elongation = elongation_terms @ self._elongation_mix.T + a @ self._twist_abd.T
        strain = self.prestrain + elongation / _LENGTH
        taut = _SLACK_KNEE * np.logaddexp(0.0, strain / _SLACK_KNEE)
        sat = self.fit.saturation_strain
        sensed = sat * np.tanh(taut / sat)
        change = _C0 * self.fit.channel_gain * sensed
        return _C0 + change @ self._crosstalk.T + self.fit.channel_offset_pF

    def stream(self, rng: np.random.Generator | None = None) -> GloveStream:
        """A block-wise reading generator that carries the drift between blocks.

        Parameters
        ----------
        rng : numpy.random.Generator, optional
            Noise source; a child of the model's own when omitted.
        """
        return GloveStream(self, self._rng.spawn(1)[0] if rng is None else rng)

    def readings(
        self,
        angles: np.ndarray,
        t_ns: np.ndarray | None = None,
        rng: np.random.Generator | None = None,
    ) -> np.ndarray:
        """Noisy readings of a whole sequence (drift starts at zero).

        Parameters
        ----------
        angles : (T, 21)
            H_G angles, rad.
        t_ns : (T,) int64, optional
            Sample times, ns; uniform at :data:`GLOVE_RATE_HZ` from 0 when omitted.
        rng : numpy.random.Generator, optional
            Noise source; the model's own (fresh noise on each call) when omitted.

        Returns
        -------
        (T, 44) float32
            Capacitances, pF.
        """
        a = np.asarray(angles)
        if a.ndim != 2:
            raise ShapeError(f"angles must have shape (T, {N_ANGLES}), got {a.shape}")
        if t_ns is None:
            t_ns = np.round(np.arange(a.shape[0]) * (1e9 / GLOVE_RATE_HZ)).astype(np.int64)
        return self.stream(rng).step_block(a, t_ns)


class GloveStream:
    """Block-wise noisy glove readings; drift carries over, so blocks join seamlessly.

    Splitting a sequence into blocks gives bit-identical output to one block.

    Parameters
    ----------
    model : GloveModel
        The worn glove.
    rng : numpy.random.Generator
        Noise source (independent child streams for white noise and drift are spawned).
    """

    def __init__(self, model: GloveModel, rng: np.random.Generator) -> None:
        self.model = model
        self._white_rng, self._drift_rng = rng.spawn(2)
        self.drift_pF = np.zeros(N_CHANNELS)
        """(44,) current drift of every channel, pF."""
        self._last_t_ns: int | None = None

    def step_block(self, angles: np.ndarray, t_ns: np.ndarray) -> np.ndarray:
        """Readings of the next block.

        Parameters
        ----------
        angles : (T, 21)
            H_G angles, rad.
        t_ns : (T,) int64
            Sample times, ns, strictly increasing and later than the previous block's.

        Returns
        -------
        (T, 44) float32
            Capacitances, pF.
        """
        a = np.asarray(angles, dtype=float)
        t = np.asarray(t_ns)
        if a.ndim != 2 or a.shape[1] != N_ANGLES:
            raise ShapeError(f"angles must have shape (T, {N_ANGLES}), got {a.shape}")
        if t.shape != (a.shape[0],) or not np.issubdtype(t.dtype, np.integer):
            raise ShapeError(f"t_ns must be {a.shape[0]} integers, got {t.dtype} {t.shape}")
        n = a.shape[0]
        t = t.astype(np.int64)
        t_full = t if self._last_t_ns is None else np.concatenate([[self._last_t_ns], t])
        if np.any(np.diff(t_full) <= 0):
            raise ValueError("t_ns must be strictly increasing and continue the previous block")
        dt = np.diff(t_full).astype(float) / 1e9
        if self._last_t_ns is None:
            dt = np.concatenate([[0.0], dt])
        nz = self.model.noise
        steps = (
            nz.drift_pF_per_sqrt_s
            * np.sqrt(dt)[:, None]
            * self._drift_rng.standard_normal((n, N_CHANNELS))
        )
        # Summed strictly left to right from the carried state: block splits change no bit.
        drift = np.cumsum(np.concatenate([self.drift_pF[None], steps]), axis=0)[1:]
        white = nz.white_pF * self._white_rng.standard_normal((n, N_CHANNELS))
        out = self.model.response(a) + drift + white
        if n:
            self.drift_pF = drift[-1].copy()
            self._last_t_ns = int(t[-1])
        return out.astype(np.float32)
