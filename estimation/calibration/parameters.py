"""What a calibration estimates: the hand's lengths and radii, their priors and bounds, and the hand they make.

The parameters are fields of :class:`handkin.HandDimensions` (metres):

* the 15 digit segments' lengths: ``thumb_metacarpal``, ``thumb_proximal``, ``thumb_distal`` and each finger's
  ``proximal``, ``middle``, ``distal`` (joint centre to joint centre, the distal segment to the tip);
* the four fingers' metacarpals (``{finger}_metacarpal``: where each finger's MCP sits in the palm);
* ``palm_width``, the hand's breadth across the metacarpal heads (:attr:`HandDimensions.hand_breadth`; it also sets
  the palm's thickness and where the thumb's CMC sits), and ``carpal_length``, the wrist centre to the bases of the
  metacarpals (:attr:`HandDimensions.carpal_length`; :attr:`HandDimensions.hand_length` follows it). The palm's
  length, wrist to the middle finger's MCP, is ``carpal_length + middle_metacarpal``;
* the 15 digit segments' radii (``radius:{segment}``).

Each has a Gaussian prior about the starting hand's value (its standard deviation a fraction of that value:
:data:`LENGTH_PRIOR`, :data:`RADIUS_PRIOR`) and bounds (:data:`BOUNDS`, :data:`RADIUS_BOUNDS`, fractions of it),
and the vector of them maps back onto a :class:`HandDimensions` with :func:`dataclasses.replace`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from handkin.dimensions import FINGERS, HandDimensions
from handkin.exceptions import DimensionError

__all__ = [
    "BOUNDS",
    "DIGIT_SEGMENTS",
    "LENGTH_PRIOR",
    "PARAMETER_NAMES",
    "RADIUS_BOUNDS",
    "RADIUS_PRIOR",
    "Parameters",
    "dimensions_from",
    "palm_length",
    "parameter_vector",
]

#: The 15 digit segments, in the order of :data:`handkin.urdf.SEGMENT_NAMES` (the palm left out).
DIGIT_SEGMENTS: tuple[str, ...] = ("thumb_metacarpal", "thumb_proximal", "thumb_distal") + tuple(
    f"{f}_{s}" for f in FINGERS for s in ("proximal", "middle", "distal"))

#: Every parameter by name: the 15 digit lengths, the 4 finger metacarpals, palm width and carpal length, the 15
#: digit radii (36).
PARAMETER_NAMES: tuple[str, ...] = (DIGIT_SEGMENTS + tuple(f"{f}_metacarpal" for f in FINGERS)
                                    + ("palm_width", "carpal_length") + tuple(f"radius:{s}" for s in DIGIT_SEGMENTS))

#: Prior standard deviation of a length, as a fraction of its starting value: adult hands' segment lengths spread
#: by about 7-10 % about the population's proportions (Buchholz et al. 1992 report coefficients of variation of
#: 5-11 %), so a tenth lets the data move a length by a few of them and keeps unseen ones near the start.
LENGTH_PRIOR = 0.10
#: The same for a radius.
RADIUS_PRIOR = 0.10
#: A length stays within these fractions of its starting value (the fit's bounds).
BOUNDS = (0.6, 1.5)
#: A radius within these: a digit thinner than three quarters of the adult's at the hand's size is not a hand's, and
#: a capsule that thin can slip between the centres of 6 mm voxels beyond a fingertip unseen.
RADIUS_BOUNDS = (0.75, 1.3)


def palm_length(dims: HandDimensions) -> float:
    """Wrist centre to the middle finger's MCP, metres (``carpal_length + middle_metacarpal``)."""
    return dims.carpal_length + dims.lengths["middle_metacarpal"]


def parameter_vector(dims: HandDimensions) -> np.ndarray:
    """The values of :data:`PARAMETER_NAMES` of a hand, (36,) float, metres."""
    values = []
    for name in PARAMETER_NAMES:
        if name == "palm_width":
            values.append(dims.hand_breadth)
        elif name == "carpal_length":
            values.append(dims.carpal_length)
        elif name.startswith("radius:"):
            values.append(dims.radii[name[7:]])
        else:
            values.append(dims.lengths[name])
    return np.array(values, dtype=float)


def dimensions_from(base: HandDimensions, theta) -> HandDimensions:
    """The hand of ``base`` with the parameters ``theta`` (36,) metres, in the order of :data:`PARAMETER_NAMES`.

    Raises
    ------
    DimensionError
        A value that is not a positive finite number of metres, or a vector of another length.
    """
    theta = np.asarray(theta, dtype=float)
    if theta.shape != (len(PARAMETER_NAMES),):
        raise DimensionError(f"theta must be ({len(PARAMETER_NAMES)},) metres in the order of PARAMETER_NAMES, "
                             f"got shape {theta.shape}")
    value = dict(zip(PARAMETER_NAMES, (float(v) for v in theta), strict=True))
    lengths = dict(base.lengths)
    radii = dict(base.radii)
    for name, v in value.items():
        if name.startswith("radius:"):
            radii[name[7:]] = v
        elif name not in ("palm_width", "carpal_length"):
            lengths[name] = v
    finger = sum(lengths[f"middle_{s}"] for s in ("proximal", "middle", "distal"))
    if not np.isfinite(value["carpal_length"]) or value["carpal_length"] <= 0:
        raise DimensionError(f"carpal_length must be a positive finite number of metres, got {value['carpal_length']}")
    hand_length = value["carpal_length"] + lengths["middle_metacarpal"] + finger
    return replace(base, hand_length=hand_length, hand_breadth=value["palm_width"], lengths=lengths, radii=radii)


@dataclass(frozen=True)
class Parameters:
    """The parameters of a calibration with their priors.

    Attributes
    ----------
    names : tuple of str
        :data:`PARAMETER_NAMES`.
    prior : (P,) float, metres
        The starting hand's values (the prior's means).
    sigma : (P,) float, metres
        The prior's standard deviations.
    lower, upper : (P,) float, metres
        Bounds.
    base : HandDimensions
        The starting hand (its side, and anything the parameters do not cover).
    """

    names: tuple[str, ...]
    prior: np.ndarray
    sigma: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    base: HandDimensions

    @classmethod
    def about(cls, dims: HandDimensions, *, length_prior: float = LENGTH_PRIOR,
              radius_prior: float = RADIUS_PRIOR) -> Parameters:
        """The parameters of a hand, their priors centred on its values.

        Parameters
        ----------
        dims : HandDimensions
            The starting hand, e.g. the adult hand at the size a tracker estimated.
        length_prior, radius_prior : float
            Prior standard deviations as fractions of the values.
        """
        for label, v in (("length_prior", length_prior), ("radius_prior", radius_prior)):
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{label} must be a positive fraction, got {v!r}")
        prior = parameter_vector(dims)
        frac = np.array([radius_prior if n.startswith("radius:") else length_prior for n in PARAMETER_NAMES])
        radius = np.array([n.startswith("radius:") for n in PARAMETER_NAMES])
        lower = np.where(radius, RADIUS_BOUNDS[0], BOUNDS[0]) * prior
        upper = np.where(radius, RADIUS_BOUNDS[1], BOUNDS[1]) * prior
        return cls(PARAMETER_NAMES, prior, frac * prior, lower, upper, dims)

    def __len__(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no calibration parameter {name!r}; expected one of {', '.join(self.names)}") from None

    def dimensions(self, theta) -> HandDimensions:
        """The hand of the parameter values ``theta`` (P,) metres."""
        return dimensions_from(self.base, theta)
