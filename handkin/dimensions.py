"""Hand dimensions: segment lengths, radii and palm size of an adult hand.

Segment lengths are ratios of hand length (wrist crease to the tip of the middle finger) from

    Buchholz, B., Armstrong, T. J. and Goldstein, S. A. (1992). Anthropometric data for describing the
    kinematics of the human hand. Ergonomics 35(3), 261-273, table 2 (joint centre to joint centre; the
    distal segment to the tip).

The default hand length, 0.189 m, and hand breadth, 0.087 m (= 0.46 of the length), are the 50th percentile
adult male of the ANSUR II survey (Gordon et al. 2014, "2012 Anthropometric survey of U.S. Army personnel",
Natick TR-15/007: hand length 193 mm male / 180 mm female, hand breadth 89 / 79 mm; we take a value between
male and pooled). Finger radii are half the finger breadths at the joints reported by Garrett (1971), "The adult
human hand: some anthropometric and biomechanical considerations", Human Factors 13(2), 117-131 (index
proximal breadth about 20 mm, tapering about 1 mm per segment), scaled to the hand length.

All values are metres. The hand is described in its palm frame: x distal (wrist to knuckles), y radial (toward
the thumb), z dorsal (out of the back of the hand) for the right hand. The left hand is the mirror image in the
x-z plane; see :func:`handkin.urdf.build_description`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

from .exceptions import DimensionError

__all__ = ["FINGERS", "HandDimensions"]

#: The four fingers, radial to ulnar.
FINGERS: tuple[str, ...] = ("index", "middle", "ring", "little")

# Buchholz et al. (1992), table 2: segment length / hand length.
_METACARPAL = {"thumb": 0.251, "index": 0.374, "middle": 0.373, "ring": 0.336, "little": 0.295}
_PROXIMAL = {"thumb": 0.196, "index": 0.265, "middle": 0.277, "ring": 0.259, "little": 0.206}
_MIDDLE = {"index": 0.143, "middle": 0.170, "ring": 0.165, "little": 0.117}
_DISTAL = {"thumb": 0.158, "index": 0.097, "middle": 0.108, "ring": 0.107, "little": 0.093}

_DEFAULT_LENGTH = 0.189
# Garrett (1971) breadths / 2, as ratios of the default hand length (index proximal 19 mm -> r 9.5 mm).
_RADIUS = {
    "thumb": (0.0110, 0.0100, 0.0090),  # metacarpal, proximal, distal
    "index": (0.0095, 0.0085, 0.0075),  # proximal, middle, distal
    "middle": (0.0097, 0.0087, 0.0077),
    "ring": (0.0092, 0.0082, 0.0072),
    "little": (0.0082, 0.0074, 0.0066),
}


def _positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise DimensionError(f"{name} must be a positive finite number of metres, got {value!r}")


@dataclass(frozen=True)
class HandDimensions:
    """Sizes of the 16 segments of the hand model, metres.

    Parameters
    ----------
    hand_length : float
        Wrist crease to the tip of the middle finger.
    hand_breadth : float
        Across the four metacarpal heads; sets the palm width (four cylinders of radius breadth / 8).
    lengths : dict
        Segment name -> length. Fingers: ``{finger}_proximal``, ``_middle``, ``_distal``; thumb:
        ``thumb_metacarpal``, ``thumb_proximal``, ``thumb_distal``; palm rays: ``{finger}_metacarpal``.
    radii : dict
        Segment name -> cylinder radius.
    side : {"right", "left"}

    Use :meth:`adult` for the default adult hand and :meth:`scaled` to resize it.
    """

    hand_length: float
    hand_breadth: float
    lengths: dict[str, float] = field(repr=False)
    radii: dict[str, float] = field(repr=False)
    side: str = "right"

    def __post_init__(self) -> None:
        _positive("hand_length", self.hand_length)
        _positive("hand_breadth", self.hand_breadth)
        if self.side not in ("right", "left"):
            raise DimensionError(f"side must be 'right' or 'left', got {self.side!r}")
        for name, value in {**self.lengths, **self.radii}.items():
            _positive(name, value)
        needed = {"thumb_metacarpal", "thumb_proximal", "thumb_distal"} | {
            f"{f}_{s}" for f in FINGERS for s in ("metacarpal", "proximal", "middle", "distal")
        }
        missing = needed - set(self.lengths)
        if missing:
            raise DimensionError(f"lengths lack {sorted(missing)}")
        missing = (needed - {f"{f}_metacarpal" for f in FINGERS}) - set(self.radii)
        if missing:
            raise DimensionError(f"radii lack {sorted(missing)}")

    @classmethod
    def adult(cls, *, side: str = "right", scale: float = 1.0) -> HandDimensions:
        """The default adult hand (hand length 0.189 m), optionally scaled and mirrored.

        Parameters
        ----------
        side : {"right", "left"}
        scale : float
            Multiplies every length; must be > 0.
        """
        _positive("scale", scale)
        L = _DEFAULT_LENGTH
        lengths = {"thumb_metacarpal": _METACARPAL["thumb"] * L, "thumb_proximal": _PROXIMAL["thumb"] * L,
                   "thumb_distal": _DISTAL["thumb"] * L}
        radii = dict(zip(("thumb_metacarpal", "thumb_proximal", "thumb_distal"), _RADIUS["thumb"], strict=True))
        for f in FINGERS:
            lengths[f"{f}_metacarpal"] = _METACARPAL[f] * L
            lengths[f"{f}_proximal"] = _PROXIMAL[f] * L
            lengths[f"{f}_middle"] = _MIDDLE[f] * L
            lengths[f"{f}_distal"] = _DISTAL[f] * L
            for s, r in zip(("proximal", "middle", "distal"), _RADIUS[f], strict=True):
                radii[f"{f}_{s}"] = r
        base = cls(hand_length=L, hand_breadth=0.46 * L, lengths=lengths, radii=radii, side=side)
        return base.scaled(scale)

    def scaled(self, scale: float) -> HandDimensions:
        """A copy with every length multiplied by ``scale`` (> 0)."""
        _positive("scale", scale)
        return replace(
            self,
            hand_length=self.hand_length * scale,
            hand_breadth=self.hand_breadth * scale,
            lengths={k: v * scale for k, v in self.lengths.items()},
            radii={k: v * scale for k, v in self.radii.items()},
        )

    def with_digit_lengths(self, factors: Mapping[str, float]) -> HandDimensions:
        """A copy with some digits' phalanges lengthened or shortened, the palm kept: for a hand whose fingers are
        not in the adult proportions (measure each digit from its knuckle crease to its tip and divide by the
        model's).

        Parameters
        ----------
        factors : mapping of str to float
            Digit ("thumb" or one of :data:`FINGERS`) -> factor (> 0) multiplying the lengths of its phalanges
            (a finger's proximal, middle and distal segments; the thumb's proximal and distal). Radii, the
            metacarpals and the palm stay; ``hand_length`` follows the middle finger.

        Raises
        ------
        DimensionError
            An unknown digit or a factor that is not a positive finite number.

        Examples
        --------
        >>> dims = HandDimensions.adult().with_digit_lengths({"ring": 0.9, "little": 0.9})
        >>> round(dims.lengths["ring_distal"] / HandDimensions.adult().lengths["ring_distal"], 3)
        0.9
        """
        digits = {"thumb": ("proximal", "distal"), **{f: ("proximal", "middle", "distal") for f in FINGERS}}
        lengths = dict(self.lengths)
        hand_length = self.hand_length
        for digit, factor in dict(factors).items():
            if digit not in digits:
                raise DimensionError(f"unknown digit {digit!r}; expected one of {', '.join(digits)}")
            if not (isinstance(factor, (int, float)) and math.isfinite(factor) and factor > 0):
                raise DimensionError(f"the {digit}'s length factor must be a positive finite number, got {factor!r}")
            for part in digits[digit]:
                lengths[f"{digit}_{part}"] = self.lengths[f"{digit}_{part}"] * factor
            if digit == "middle":  # the hand's length runs to the middle fingertip; the palm under it stays
                hand_length += sum(lengths[f"middle_{p}"] - self.lengths[f"middle_{p}"] for p in digits[digit])
        return replace(self, hand_length=hand_length, lengths=lengths)

    def mirrored(self) -> HandDimensions:
        """The same sizes for the other hand."""
        return replace(self, side="left" if self.side == "right" else "right")

    @property
    def palm_radius(self) -> float:
        """Radius of each of the four palm cylinders (breadth / 8), which is also half the palm thickness."""
        return self.hand_breadth / 8.0

    @property
    def mcp_dorsal_offset(self) -> float:
        """How far the four finger MCP joints lie toward the back of the hand (+z) from the palm cylinders' mid-plane:
        a sixth of a palm radius (a twelfth of the palm's thickness, about 1.8 mm).

        Anatomy puts the proximal phalanx's axis about a finger radius below the back of the hand (the dorsum runs
        on into the finger's back with no step): for this model's 10.9 mm palm radius and 8.2-9.7 mm proximal
        radii, 1.2-2.7 mm toward the back, a ninth to a quarter of a palm radius. Offsets from 0 to two thirds of a
        palm radius were tried on real depth frames against each finger's seen surface bend
        (:func:`estimation.depth.surface_bends`): at two thirds the fits read the fingers straighter than their
        surfaces, at 0 they bend some into S shapes, at a sixth they follow the surfaces to within the measure's
        own spread (``docs/benchmarks.md``). The rendered hands of the
        benchmarks are built from these same dimensions and cannot tell; a subclass overriding this property
        gives another offset."""
        return self.palm_radius / 6.0

    @property
    def carpal_length(self) -> float:
        """Wrist centre to the base of the middle metacarpal, so that the middle ray ends at hand_length."""
        finger = sum(self.lengths[f"middle_{s}"] for s in ("proximal", "middle", "distal"))
        return self.hand_length - finger - self.lengths["middle_metacarpal"]
