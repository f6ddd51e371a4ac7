"""The hand as a URDF: a description in dataclasses, built from :class:`HandDimensions`, written and read back.

URDF has no ball or universal joint, so the paper's multi-DOF joints are chains of revolute joints through
virtual (massless in spirit, but given a small inertial so MuJoCo and PyBullet accept them) links:

* thumb CMC (ball, 3 DOF): ``thumb_cmc_flexion`` (local y), ``thumb_cmc_abduction`` (local z),
  ``thumb_cmc_rotation`` (local x, along the bone), through ``thumb_cmc_virtual1`` and ``thumb_cmc_virtual2``;
* finger MCP (Hardy-Spicer, 2 DOF): ``{finger}_mcp_abduction`` (axis fixed in the palm, z) then
  ``{finger}_mcp_flexion`` (axis fixed in the proximal phalanx, y), through ``{finger}_mcp_virtual``;
* PIP, DIP, thumb MCP and IP: one revolute joint each, flexion about the local y axis.

Every segment link's frame sits at its proximal joint with x along the bone; positive flexion bends toward the
palm. Each segment's collision geometry is the solid that the synthetic voxelizer fills: a cylinder per finger
segment, and for the palm four cylinders along the metacarpal rays plus one transverse carpal cylinder across the
heel of the hand (the paper's synthetic hands use "20 cylinders, 4 for the palm"; 15 + 4 is 19, and our 20th
is that carpal cylinder, which belongs to the palm segment). The solids of one segment do not overlap, so the
segment's mass, centroid and inertia follow in closed form. The finger MCP joints sit at the ends of the rays,
:attr:`HandDimensions.mcp_dorsal_offset` toward the back of the hand from the rays' mid-plane. Each inertial's
origin and frame are the segment's centroid and principal axes: the Gaussian component of the paper is read from
the URDF alone.

Joint limits (radians in the file) are a :class:`handkin.limits.JointLimits`, by default the published table
(:data:`handkin.limits.PUBLISHED_LIMITS_DEG`): the flexion ranges of Lin, Wu and Huang (2000), "Modeling the
constraints of human hand motion", IEEE Workshop on Human Motion, pp. 121-126 (MCP 0..90 deg, PIP 0..110,
DIP 0..90, MCP abduction +-15..20), with the hyperextension of the American Academy of Orthopaedic Surgeons
(1965), "Joint motion: method of measuring and recording" (MCP up to 30-45 deg, PIP about 10, DIP 10-20, thumb IP
about 20); thumb CMC ranges from Cobos et al. (2008), "Efficient human hand kinematics for manipulation tasks",
IROS, table 1, the abduction's and rotation's narrowed to the active ranges of Chang and Pollard (2008), "Method for
determining kinematic parameters of the in vivo thumb carpometacarpal joint", IEEE TBME. The CMC stays the paper's
ball (three axes through one point): Chang and Pollard's two axes 4.6 mm apart and 87 deg skew are followed by the
ball's thumb to 0.3 mm (median; ``docs/benchmarks.md``). :func:`build_description` takes other ``limits``;
:func:`with_limits` sets them on any description.

A written URDF carries numbers a person can read and every machine prints alike: lengths and positions to
:data:`LENGTH_PRECISION` (1e-9 m), angles, axes and colours to :data:`ANGLE_PRECISION` (1e-9 rad), masses and
inertias to :data:`SIGNIFICANT_DIGITS` (9) significant digits, and a value that rounds to nothing as ``0``.
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from decimal import ROUND_HALF_EVEN, Decimal
from pathlib import Path

import numpy as np

from .dimensions import FINGERS, HandDimensions
from .exceptions import URDFError
from .limits import JointLimits
from .rotations import euler_to_matrix, matrix_to_euler

__all__ = [
    "ANGLE_PRECISION",
    "LENGTH_PRECISION",
    "SIGNIFICANT_DIGITS",
    "TISSUE_DENSITY",
    "Cylinder",
    "HandDescription",
    "Inertial",
    "Joint",
    "Link",
    "Origin",
    "SEGMENT_NAMES",
    "build_description",
    "read_urdf",
    "scaled_description",
    "urdf_string",
    "with_limits",
    "write_urdf",
]

#: Density of hand tissue, kg/m^3 (about 1.1 g/cm^3).
TISSUE_DENSITY = 1100.0

#: Metres: a written URDF gives lengths and positions to the nearest multiple of this (a nanometre, far below
#: any voxel, and above the noise that one CPU or BLAS build leaves in the last bits of another's numbers).
LENGTH_PRECISION = 1e-9
#: Radians: rpy angles, joint limits, axis components (and colours, effort, velocity) likewise.
ANGLE_PRECISION = 1e-9
#: Masses, and inertia tensors relative to their largest entry, are written to this many significant digits:
#: enough that the rounded tensors stay positive definite and keep the triangle inequality MuJoCo and PyBullet
#: check.
SIGNIFICANT_DIGITS = 9

# Descriptions compare equal (==) when they agree to well within what a written file keeps, so that a file
# read back, or written on another machine, equals the description it was written from: lengths, rotation
# matrices, axes and limits to 10 times the precision above, masses and inertias to 1e-7 relative.
_LENGTH_TOL = 10 * LENGTH_PRECISION
_ANGLE_TOL = 10 * ANGLE_PRECISION
_MASS_RTOL = 1e-7

#: The 16 segments, in the order used by every array of the project.
SEGMENT_NAMES: tuple[str, ...] = ("palm", "thumb_metacarpal", "thumb_proximal", "thumb_distal") + tuple(
    f"{f}_{s}" for f in FINGERS for s in ("proximal", "middle", "distal")
)

_VIRTUAL_MASS = 1e-3  # kg: a gram, so simulators accept the virtual links; kinematics ignore it
_VIRTUAL_INERTIA = 1e-8  # kg m^2: a 1 g ball of 5 mm radius

_deg = math.radians
# Rest yaw of each finger's MCP about the palm normal (degrees, radial positive): q = 0 is the paper's
# reference pose, "fingers spread".
_SPREAD_DEG = {"index": 10.0, "middle": 0.0, "ring": -10.0, "little": -20.0}
# Rest orientation of the thumb's CMC frame in the palm (rpy, degrees): pointing distal-radial, tilted toward
# the palm, rolled so that flexion carries the thumb across the palm.
_THUMB_REST_RPY_DEG = (-60.0, 15.0, 45.0)


def _vec(values, n: int = 3) -> np.ndarray:
    a = np.asarray(values, dtype=float).reshape(-1)
    if a.shape != (n,):
        raise ValueError(f"expected {n} numbers, got {values!r}")
    return a


def _equal(a, b, tol: float) -> bool:
    return bool(np.allclose(np.asarray(a, float), np.asarray(b, float), rtol=0.0, atol=tol))


@dataclass(frozen=True, eq=False)
class Origin:
    """A placement: translation ``xyz`` (metres) and URDF ``rpy`` (radians)."""

    xyz: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rpy: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        object.__setattr__(self, "xyz", _vec(self.xyz))
        object.__setattr__(self, "rpy", _vec(self.rpy))

    @classmethod
    def from_matrix(cls, p: np.ndarray, R: np.ndarray) -> Origin:
        return cls(np.asarray(p, float), matrix_to_euler(R))

    @property
    def rotation(self) -> np.ndarray:
        return euler_to_matrix(self.rpy)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Origin):
            return NotImplemented
        return _equal(self.xyz, other.xyz, _LENGTH_TOL) and _equal(self.rotation, other.rotation, _ANGLE_TOL)


@dataclass(frozen=True, eq=False)
class Cylinder:
    """A solid cylinder along the z axis of its origin frame (URDF convention)."""

    radius: float
    length: float
    origin: Origin = field(default_factory=Origin)

    @property
    def volume(self) -> float:
        return math.pi * self.radius**2 * self.length

    def inertia_about_centre(self, mass: float) -> np.ndarray:
        """(3, 3) inertia tensor about the centre, in the parent link frame."""
        r, L = self.radius, self.length
        local = np.diag([mass * (3 * r * r + L * L) / 12, mass * (3 * r * r + L * L) / 12, mass * r * r / 2])
        R = self.origin.rotation
        return R @ local @ R.T

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Cylinder):
            return NotImplemented
        return (
            _equal(self.radius, other.radius, _LENGTH_TOL)
            and _equal(self.length, other.length, _LENGTH_TOL)
            and self.origin == other.origin
        )


@dataclass(frozen=True, eq=False)
class Inertial:
    """Mass (kg), centre-of-mass frame and inertia tensor (kg m^2) in that frame."""

    mass: float
    origin: Origin
    inertia: np.ndarray  # (3, 3)

    def __post_init__(self) -> None:
        object.__setattr__(self, "inertia", np.asarray(self.inertia, float).reshape(3, 3))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Inertial):
            return NotImplemented
        return (
            _equal(self.mass, other.mass, _MASS_RTOL * abs(self.mass))
            and self.origin == other.origin
            and _equal(self.inertia, other.inertia, _MASS_RTOL * np.abs(self.inertia).max())
        )


@dataclass(frozen=True, eq=False)
class Link:
    """A URDF link; ``collisions`` (and the visuals, which repeat them) are the segment's solids."""

    name: str
    inertial: Inertial
    collisions: tuple[Cylinder, ...] = ()
    color: tuple[float, float, float, float] = (0.85, 0.65, 0.55, 1.0)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Link):
            return NotImplemented
        return (
            self.name == other.name
            and self.inertial == other.inertial
            and len(self.collisions) == len(other.collisions)
            and all(a == b for a, b in zip(self.collisions, other.collisions, strict=True))
        )


@dataclass(frozen=True, eq=False)
class Joint:
    """A URDF revolute joint with limits (radians)."""

    name: str
    parent: str
    child: str
    origin: Origin
    axis: np.ndarray
    lower: float
    upper: float
    effort: float = 1.0
    velocity: float = 10.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "axis", _vec(self.axis))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Joint):
            return NotImplemented
        return (
            (self.name, self.parent, self.child) == (other.name, other.parent, other.child)
            and self.origin == other.origin
            and _equal(self.axis, other.axis, _ANGLE_TOL)
            and _equal([self.lower, self.upper], [other.lower, other.upper], _ANGLE_TOL)
        )


@dataclass(frozen=True, eq=False)
class HandDescription:
    """The whole robot description: links (palm first) and joints in file order."""

    name: str
    links: tuple[Link, ...]
    joints: tuple[Joint, ...]

    def link(self, name: str) -> Link:
        for link in self.links:
            if link.name == name:
                return link
        raise KeyError(name)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, HandDescription):
            return NotImplemented
        return (
            self.name == other.name
            and len(self.links) == len(other.links)
            and len(self.joints) == len(other.joints)
            and all(a == b for a, b in zip(self.links, other.links, strict=True))
            and all(a == b for a, b in zip(self.joints, other.joints, strict=True))
        )


# --------------------------------------------------------------------------------------------- building


def _segment_inertial(solids: tuple[Cylinder, ...], density: float) -> Inertial:
    """Mass, centroid and principal frame of a union of non-overlapping uniform cylinders."""
    masses = np.array([density * c.volume for c in solids])
    centres = np.array([c.origin.xyz for c in solids])
    mass = masses.sum()
    com = masses @ centres / mass
    inertia = np.zeros((3, 3))
    for m, c, s in zip(masses, centres, solids, strict=True):
        d = c - com
        inertia += s.inertia_about_centre(m) + m * (d @ d * np.eye(3) - np.outer(d, d))
    # Principal axes, ordered and signed to stay closest to the link axes (a near-identity frame); a tensor
    # already diagonal in the link frame keeps the link's axes (a cylinder's two equal moments would otherwise
    # give an arbitrary pair).
    off = np.abs(inertia - np.diag(np.diag(inertia))).max()
    if off <= 1e-12 * np.trace(inertia):
        return Inertial(mass=float(mass), origin=Origin(com, np.zeros(3)), inertia=np.diag(np.diag(inertia)))
    _, vecs = np.linalg.eigh(inertia)
    order = [int(np.argmax(np.abs(vecs[k, :]))) for k in range(3)]
    if len(set(order)) == 3:
        vecs = vecs[:, order]
    vecs = vecs * np.sign(np.diag(vecs))[None, :]
    if np.linalg.det(vecs) < 0:
        vecs[:, 2] *= -1
    principal = vecs.T @ inertia @ vecs
    principal = 0.5 * (principal + principal.T)
    return Inertial(mass=float(mass), origin=Origin.from_matrix(com, vecs), inertia=principal)


def _virtual(name: str) -> Link:
    return Link(name, Inertial(_VIRTUAL_MASS, Origin(), np.eye(3) * _VIRTUAL_INERTIA), (), (0.5, 0.5, 0.5, 0.3))


_ALONG_X = np.array([0.0, math.pi / 2, 0.0])  # rpy turning a URDF cylinder's z axis onto x


def _bone(name: str, length: float, radius: float, density: float) -> Link:
    solid = Cylinder(radius, length, Origin([length / 2, 0.0, 0.0], _ALONG_X))
    return Link(name, _segment_inertial((solid,), density), (solid,))


def build_description(dims: HandDimensions | None = None, *, density: float = TISSUE_DENSITY,
                      limits: JointLimits | None = None) -> HandDescription:
    """The URDF description of a hand of the given dimensions (default: :meth:`HandDimensions.adult`).

    A left hand is built as the mirror image of the right in the palm's x-z plane: positions ``p -> M p``,
    rotations ``R -> M R M`` and joint axes ``a -> -M a`` with ``M = diag(1, -1, 1)``, so that the same q gives
    the mirror-image pose (and the same limits hold for both sides).

    Parameters
    ----------
    dims : HandDimensions, optional
    density : float, kg/m^3
    limits : JointLimits, optional
        Joint limits by URDF joint name, radians; default :meth:`JointLimits.published`.
    """
    dims = dims or HandDimensions.adult()
    limits = limits if limits is not None else JointLimits.published()
    if not isinstance(limits, JointLimits):
        raise TypeError(f"limits must be a handkin.limits.JointLimits, got {type(limits).__name__}")

    def _limits(joint: str) -> tuple[float, float]:
        return limits[joint]

    rp = dims.palm_radius
    carpal = dims.carpal_length
    breadth = dims.hand_breadth

    # Palm: the carpal cylinder across the heel (the 20th cylinder) and four metacarpal rays, tangent to it.
    ray_start = 2 * rp
    palm_solids = [Cylinder(rp, breadth, Origin([rp, 0.0, 0.0], [math.pi / 2, 0.0, 0.0]))]
    ray_y = {f: (3 - 2 * k) * rp for k, f in enumerate(FINGERS)}
    mcp_x = {}
    for f in FINGERS:
        mcp_x[f] = carpal + dims.lengths[f"{f}_metacarpal"]
        length = mcp_x[f] - ray_start
        if length <= 0:
            raise URDFError(f"{f} metacarpal too short for the palm: {dims.lengths[f'{f}_metacarpal']:.4f} m")
        palm_solids.append(Cylinder(rp, length, Origin([ray_start + length / 2, ray_y[f], 0.0], _ALONG_X)))
    palm = Link("palm", _segment_inertial(tuple(palm_solids), density), tuple(palm_solids))

    links: list[Link] = [palm]
    joints: list[Joint] = []

    # Thumb.
    cmc = Origin([carpal + 0.2 * rp, 4 * rp, -rp], [_deg(a) for a in _THUMB_REST_RPY_DEG])
    links += [_virtual("thumb_cmc_virtual1"), _virtual("thumb_cmc_virtual2")]
    chain = [
        ("thumb_cmc_flexion", "palm", "thumb_cmc_virtual1", cmc, (0, 1, 0)),
        ("thumb_cmc_abduction", "thumb_cmc_virtual1", "thumb_cmc_virtual2", Origin(), (0, 0, 1)),
        ("thumb_cmc_rotation", "thumb_cmc_virtual2", "thumb_metacarpal", Origin(), (1, 0, 0)),
    ]
    for name, parent, child, origin, axis in chain:
        joints.append(Joint(name, parent, child, origin, np.array(axis, float), *_limits(name)))
    previous = None
    for seg, joint in (("metacarpal", None), ("proximal", "thumb_mcp_flexion"), ("distal", "thumb_ip_flexion")):
        name = f"thumb_{seg}"
        links.append(_bone(name, dims.lengths[name], dims.radii[name], density))
        if joint is not None:
            L = dims.lengths[previous]
            joints.append(Joint(joint, previous, name, Origin([L, 0, 0]), np.array([0.0, 1, 0]), *_limits(joint)))
        previous = name

    # Fingers.
    for f in FINGERS:
        virtual = f"{f}_mcp_virtual"
        links.append(_virtual(virtual))
        mcp = Origin([mcp_x[f], ray_y[f], dims.mcp_dorsal_offset], [0.0, 0.0, _deg(_SPREAD_DEG[f])])
        joints.append(Joint(f"{f}_mcp_abduction", "palm", virtual, mcp, np.array([0.0, 0, 1]),
                            *_limits(f"{f}_mcp_abduction")))
        parent = virtual
        for seg, key in (("proximal", "mcp_flexion"), ("middle", "pip_flexion"), ("distal", "dip_flexion")):
            name = f"{f}_{seg}"
            links.append(_bone(name, dims.lengths[name], dims.radii[name], density))
            offset = [0.0, 0.0, 0.0] if parent == virtual else [dims.lengths[parent], 0.0, 0.0]
            joint_name = f"{f}_{key}"
            joints.append(Joint(joint_name, parent, name, Origin(offset), np.array([0.0, 1, 0]),
                                *_limits(joint_name)))
            parent = name

    description = HandDescription(f"handkin_{dims.side}_hand", tuple(links), tuple(joints))
    return _mirror(description) if dims.side == "left" else description


def _mirror(d: HandDescription) -> HandDescription:
    M = np.diag([1.0, -1.0, 1.0])

    def origin(o: Origin) -> Origin:
        return Origin.from_matrix(M @ o.xyz, M @ o.rotation @ M)

    links = tuple(
        Link(
            link.name,
            Inertial(link.inertial.mass, origin(link.inertial.origin), link.inertial.inertia),
            tuple(Cylinder(c.radius, c.length, origin(c.origin)) for c in link.collisions),
            link.color,
        )
        for link in d.links
    )
    joints = tuple(
        Joint(j.name, j.parent, j.child, origin(j.origin), -M @ j.axis + 0.0, j.lower, j.upper, j.effort, j.velocity)
        for j in d.joints
    )
    return HandDescription(d.name.replace("right", "left"), links, joints)


def with_limits(d: HandDescription, limits: JointLimits) -> HandDescription:
    """The same hand with other joint limits: each joint of ``limits`` (by URDF name) gets its range, radians;
    links, placements and axes are kept.

    Raises
    ------
    URDFError
        The description lacks one of the joints of ``limits``.
    """
    if not isinstance(limits, JointLimits):
        raise TypeError(f"limits must be a handkin.limits.JointLimits, got {type(limits).__name__}")
    names = {j.name for j in d.joints}
    missing = [n for n in limits if n not in names]
    if missing:
        raise URDFError(f"the hand has no joints {', '.join(missing)} to set limits on")
    joints = tuple(
        Joint(j.name, j.parent, j.child, j.origin, j.axis, *limits[j.name], j.effort, j.velocity)
        if j.name in limits else j
        for j in d.joints
    )
    return HandDescription(d.name, d.links, joints)


def scaled_description(d: HandDescription, factor: float) -> HandDescription:
    """The same hand ``factor`` times as large about the palm link's origin, made of the same tissue.

    Every length (joint and inertial origins, solids) is multiplied by ``factor``, each segment's mass by
    ``factor**3`` and its inertia by ``factor**5``; angles, axes and limits are kept. The virtual links keep their
    token inertial (it only lets simulators load them). A pose q of the original hand whose component centroids are
    scaled by ``factor`` about ``q[:3]`` is, unchanged, a pose of this one: what a tracker that estimated the hand's
    size has tracked.
    """
    factor = float(factor)
    if not (math.isfinite(factor) and factor > 0):
        raise ValueError(f"factor must be a positive finite number, got {factor!r}")

    def origin(o: Origin) -> Origin:
        return Origin(factor * o.xyz, o.rpy)

    links = tuple(
        link if not link.collisions else Link(
            link.name,
            Inertial(link.inertial.mass * factor**3, origin(link.inertial.origin), link.inertial.inertia * factor**5),
            tuple(Cylinder(c.radius * factor, c.length * factor, origin(c.origin)) for c in link.collisions),
            link.color,
        )
        for link in d.links
    )
    joints = tuple(
        Joint(j.name, j.parent, j.child, origin(j.origin), j.axis, j.lower, j.upper, j.effort, j.velocity)
        for j in d.joints
    )
    return HandDescription(d.name, links, joints)


# --------------------------------------------------------------------------------------------- XML


def _decimal(value: float, exponent: int) -> Decimal:
    """``value`` rounded to the nearest multiple of 10**exponent (half to even), exactly, in decimal."""
    if not math.isfinite(value):
        raise URDFError(f"cannot write a URDF number: expected a finite value, got {value!r}")
    return Decimal(value).quantize(Decimal(1).scaleb(exponent), rounding=ROUND_HALF_EVEN)


def _text(d: Decimal) -> str:
    """The shortest plain text of a decimal: ``0`` for zero (never ``-0``), fixed point down to 1e-3, else
    ``1.5e-7``."""
    if d.is_zero():
        return "0"
    d = d.normalize()
    return format(d, "f") if d.adjusted() >= -3 else format(d, "e")


def _fmt(values, precision: float) -> str:
    """Numbers to the nearest multiple of ``precision`` (a power of ten: LENGTH_PRECISION, ANGLE_PRECISION)."""
    exponent = round(math.log10(precision))
    return " ".join(_text(_decimal(float(v), exponent)) for v in np.atleast_1d(values))


def _significant(values) -> list[str]:
    """Numbers to SIGNIFICANT_DIGITS significant digits of the largest of them (a mass; an inertia tensor's
    entries, so that products of inertia that are rounding noise beside the moments are written as 0)."""
    values = [float(v) for v in np.atleast_1d(values)]
    largest = max(abs(v) for v in values)
    if not math.isfinite(largest):
        raise URDFError(f"cannot write a URDF number: expected finite values, got {values!r}")
    if largest == 0.0:
        return ["0"] * len(values)
    exponent = Decimal(largest).adjusted() - (SIGNIFICANT_DIGITS - 1)
    if _decimal(largest, exponent).adjusted() - (SIGNIFICANT_DIGITS - 1) > exponent:
        exponent += 1  # 9.9999999996e-6 rounds up to 1.00000000e-5: keep the digits a re-read would give
    return [_text(_decimal(v, exponent)) for v in values]


def _origin_xml(parent: ET.Element, o: Origin) -> None:
    ET.SubElement(parent, "origin", xyz=_fmt(o.xyz, LENGTH_PRECISION), rpy=_fmt(o.rpy, ANGLE_PRECISION))


def urdf_string(d: HandDescription) -> str:
    """The URDF text of a description, its numbers rounded as the module docstring says.

    The same description gives the same bytes, and so does one that differs from it by floating-point noise
    (a value within a few units of the last bit of a rounding boundary aside).
    """
    robot = ET.Element("robot", name=d.name)
    robot.append(ET.Comment(" Generated by handkin.urdf.build_description; do not edit by hand. "))
    mj = ET.SubElement(robot, "mujoco")
    ET.SubElement(mj, "compiler", fusestatic="false", discardvisual="false", balanceinertia="false")
    for link in d.links:
        el = ET.SubElement(robot, "link", name=link.name)
        inertial = ET.SubElement(el, "inertial")
        _origin_xml(inertial, link.inertial.origin)
        ET.SubElement(inertial, "mass", value=_significant(link.inertial.mass)[0])
        I = link.inertial.inertia
        keys = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
        entries = (I[0, 0], I[0, 1], I[0, 2], I[1, 1], I[1, 2], I[2, 2])
        ET.SubElement(inertial, "inertia", dict(zip(keys, _significant(entries), strict=True)))
        for k, solid in enumerate(link.collisions):
            for tag in ("visual", "collision"):
                g = ET.SubElement(el, tag, name=f"{link.name}_{k}" if tag == "collision" else f"{link.name}_{k}_visual")
                _origin_xml(g, solid.origin)
                geometry = ET.SubElement(g, "geometry")
                ET.SubElement(geometry, "cylinder", radius=_fmt(solid.radius, LENGTH_PRECISION),
                              length=_fmt(solid.length, LENGTH_PRECISION))
                if tag == "visual":
                    material = ET.SubElement(g, "material", name="skin" if link.collisions else "virtual")
                    ET.SubElement(material, "color", rgba=_fmt(link.color, ANGLE_PRECISION))
    for j in d.joints:
        el = ET.SubElement(robot, "joint", name=j.name, type="revolute")
        _origin_xml(el, j.origin)
        ET.SubElement(el, "parent", link=j.parent)
        ET.SubElement(el, "child", link=j.child)
        ET.SubElement(el, "axis", xyz=_fmt(j.axis, ANGLE_PRECISION))
        ET.SubElement(el, "limit", lower=_fmt(j.lower, ANGLE_PRECISION), upper=_fmt(j.upper, ANGLE_PRECISION),
                      effort=_fmt(j.effort, ANGLE_PRECISION), velocity=_fmt(j.velocity, ANGLE_PRECISION))
    ET.indent(robot, space="  ")
    return '<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode") + "\n"


def write_urdf(d: HandDescription, path: str | os.PathLike) -> Path:
    """Write the URDF to ``path`` atomically (a temporary file in the same folder, then renamed)."""
    from .io import atomic_write

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, urdf_string(d))
    return path


def _floats(el: ET.Element | None, attr: str, n: int, where: str, default=None) -> np.ndarray:
    if el is None or el.get(attr) is None:
        if default is not None:
            return np.asarray(default, float)
        raise URDFError(f"{where}: missing {attr!r}")
    try:
        values = np.array([float(v) for v in el.get(attr).split()])
    except ValueError as exc:
        raise URDFError(f"{where}: {attr}={el.get(attr)!r} is not {n} numbers") from exc
    if values.shape != (n,) or not np.all(np.isfinite(values)):
        raise URDFError(f"{where}: {attr}={el.get(attr)!r} is not {n} finite numbers")
    return values


def _origin(el: ET.Element | None, where: str) -> Origin:
    o = None if el is None else el.find("origin")
    return Origin(_floats(o, "xyz", 3, where, np.zeros(3)), _floats(o, "rpy", 3, where, np.zeros(3)))


def read_urdf(path: str | os.PathLike) -> HandDescription:
    """Read a URDF written by :func:`write_urdf` (or any URDF of revolute joints and cylinder solids).

    Raises
    ------
    URDFError
        The file is missing, is not XML, or lacks a link's inertial or a joint's limits.
    """
    path = Path(path)
    if not path.is_file():
        raise URDFError(f"{path}: no such URDF file")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise URDFError(f"{path}: not valid XML ({exc})") from exc
    if root.tag != "robot":
        raise URDFError(f"{path}: root element is <{root.tag}>, expected <robot>")
    links = []
    for el in root.findall("link"):
        name = el.get("name")
        where = f"{path}: link {name!r}"
        inertial = el.find("inertial")
        if inertial is None:
            raise URDFError(f"{where}: missing <inertial> (every link needs a positive mass)")
        mass = float(_floats(inertial.find("mass"), "value", 1, where)[0])
        i = inertial.find("inertia")
        if i is None:
            raise URDFError(f"{where}: missing <inertia>")
        v = {k: float(_floats(i, k, 1, where)[0]) for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")}
        I = np.array([[v["ixx"], v["ixy"], v["ixz"]], [v["ixy"], v["iyy"], v["iyz"]], [v["ixz"], v["iyz"], v["izz"]]])
        solids = []
        for c in el.findall("collision"):
            cyl = c.find("geometry/cylinder")
            if cyl is None:
                raise URDFError(f"{where}: only cylinder collision geometry is supported")
            solids.append(Cylinder(float(_floats(cyl, "radius", 1, where)[0]),
                                   float(_floats(cyl, "length", 1, where)[0]), _origin(c, where)))
        links.append(Link(name, Inertial(mass, _origin(inertial, where), I), tuple(solids)))
    joints = []
    for el in root.findall("joint"):
        name = el.get("name")
        where = f"{path}: joint {name!r}"
        if el.get("type") not in ("revolute",):
            raise URDFError(f"{where}: type {el.get('type')!r}, expected 'revolute'")
        parent, child, limit = el.find("parent"), el.find("child"), el.find("limit")
        if parent is None or child is None or limit is None:
            raise URDFError(f"{where}: needs <parent>, <child> and <limit>")
        joints.append(Joint(
            name, parent.get("link"), child.get("link"), _origin(el, where),
            _floats(el.find("axis"), "xyz", 3, where, [1.0, 0.0, 0.0]),
            float(_floats(limit, "lower", 1, where)[0]), float(_floats(limit, "upper", 1, where)[0]),
            float(_floats(limit, "effort", 1, where, [1.0])[0]), float(_floats(limit, "velocity", 1, where, [10.0])[0]),
        ))
    if not links:
        raise URDFError(f"{path}: no <link> elements")
    return HandDescription(root.get("name", ""), tuple(links), tuple(joints))
