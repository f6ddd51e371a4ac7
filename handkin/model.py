"""The 27-DOF hand over Pinocchio: configurations, segment frames, Gaussian components, Jacobians, joint specs.

The URDF (see :mod:`handkin.urdf`) is loaded with a free-flyer root, so ``q`` is Pinocchio's configuration:
``q[0:3]`` the palm link's position (metres), ``q[3:7]`` its orientation as a quaternion (x, y, z, w), then one
angle (radians) per revolute joint in Pinocchio's (tree) order, :attr:`HandModel.joint_names`. Velocities and
Jacobian columns are Pinocchio's tangent space, ``nv = 27``: the palm's linear and angular velocity in its
own (local) frame, then the 21 joint rates. Always go from one configuration to the next with
:meth:`HandModel.integrate` (``pin.integrate``) and :meth:`HandModel.difference`, never by adding vectors.

Each segment's Gaussian component sits in the segment's inertial frame ("component frame"): its centroid is
the inertial origin and its covariance ``R Lambda R^T`` with ``Lambda`` the second moments of the segment's
solids, recovered from the URDF's mass and inertia as ``Lambda = (tr(I)/2 - I) / m`` (for any body,
``int x x^T dm = tr(I)/2 * 1 - I``).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import pinocchio as pin

from .dimensions import HandDimensions
from .exceptions import ConfigurationError, HandMismatchError, JointLimitError, UnknownJointError, URDFError
from .joints import JointSpec, JointType
from .limits import JointLimits
from .rotations import chain_angles, euler_to_matrix, matrix_to_euler
from .urdf import (
    SEGMENT_NAMES,
    HandDescription,
    build_description,
    read_urdf,
    scaled_description,
    urdf_string,
    with_limits,
)

__all__ = ["HandModel", "Solid", "read_component_frames", "read_component_jacobians"]


def read_component_frames(data: pin.Data, frame_ids) -> tuple[np.ndarray, np.ndarray]:
    """Positions (n, 3) metres and rotations (n, 3, 3) of the frames ``frame_ids`` in ``data`` after Pinocchio has
    placed them (``framesForwardKinematics`` or ``updateFramePlacements``)."""
    oMf = data.oMf
    # One 4x4 matrix per frame: reading translation and rotation separately costs twice the Python calls.
    H = np.array([oMf[f].homogeneous for f in frame_ids])
    return np.ascontiguousarray(H[:, :3, 3]), np.ascontiguousarray(H[:, :3, :3])


def read_component_jacobians(model: pin.Model, data: pin.Data, frame_ids) -> np.ndarray:
    """(n, 6, nv) ``LOCAL_WORLD_ALIGNED`` Jacobians of the frames ``frame_ids`` after ``computeJointJacobians``
    and ``updateFramePlacements`` on ``data``."""
    return np.array([pin.getFrameJacobian(model, data, f, pin.LOCAL_WORLD_ALIGNED) for f in frame_ids])

# Anatomical joints -> (type, URDF chain). Order here is the order of HandModel.joint_specs.
_JOINT_CHAINS: tuple[tuple[str, JointType, tuple[str, ...]], ...] = (
    ("thumb_cmc", JointType.BALL, ("thumb_cmc_flexion", "thumb_cmc_abduction", "thumb_cmc_rotation")),
    ("thumb_mcp", JointType.REVOLUTE, ("thumb_mcp_flexion",)),
    ("thumb_ip", JointType.REVOLUTE, ("thumb_ip_flexion",)),
) + tuple(
    item
    for f in ("index", "middle", "ring", "little")
    for item in (
        (f"{f}_mcp", JointType.HARDY_SPICER, (f"{f}_mcp_abduction", f"{f}_mcp_flexion")),
        (f"{f}_pip", JointType.REVOLUTE, (f"{f}_pip_flexion",)),
        (f"{f}_dip", JointType.REVOLUTE, (f"{f}_dip_flexion",)),
    )
)
_FINGERTIP_SEGMENTS = ("thumb_distal", "index_distal", "middle_distal", "ring_distal", "little_distal")

#: Radians by which a joint angle given to :meth:`HandModel.configuration` may pass its limits (rounding).
_LIMIT_TOL = 1e-9
#: Tolerance of a rotation matrix's orthonormality and determinant.
_ROTATION_TOL = 1e-6


def _finite(value, shape: tuple, label: str, expected: str) -> np.ndarray:
    """``value`` as a float array of ``shape``, or :class:`ConfigurationError` saying what was expected."""
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigurationError(f"{label} must be {expected}, got {value!r}") from None
    if array.shape != shape:
        raise ConfigurationError(f"{label} must be {expected}, got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ConfigurationError(f"{label} must be finite, got {array.tolist()}")
    return array


def _quaternion(rotation) -> np.ndarray:
    """The unit quaternion (x, y, z, w) of a proper rotation matrix (3, 3) or of a non-zero quaternion (4,)."""
    shape = np.shape(rotation)
    if shape == (4,):
        quat = _finite(rotation, (4,), "rotation", "a (3, 3) rotation matrix or a (4,) quaternion (x, y, z, w)")
        norm = float(np.linalg.norm(quat))
        if norm < 1e-12:
            raise ConfigurationError(f"rotation quaternion must be non-zero, got {quat.tolist()}")
        return quat / norm
    R = _finite(rotation, (3, 3), "rotation", "a (3, 3) rotation matrix or a (4,) quaternion (x, y, z, w)")
    gap = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if gap > _ROTATION_TOL or abs(det - 1.0) > _ROTATION_TOL:
        raise ConfigurationError(f"rotation must be a proper rotation matrix (R^T R = 1 and det R = +1 to "
                                 f"{_ROTATION_TOL:g}), got |R^T R - 1| = {gap:.3g} and det R = {det:.6g}")
    quat = pin.Quaternion(R).coeffs()
    return quat / np.linalg.norm(quat)


@dataclass(frozen=True)
class Solid:
    """A cylinder of a segment, in that segment's component frame.

    Attributes
    ----------
    segment : int
        Index into :attr:`HandModel.segment_names`.
    radius, length : float, metres
    centre : (3,) float, metres
    axis : (3,) float, unit
    """

    segment: int
    radius: float
    length: float
    centre: np.ndarray
    axis: np.ndarray


class HandModel:
    """The hand: a Pinocchio model of 16 segments and 27 DOF with the paper's Gaussian components.

    Parameters
    ----------
    urdf : path-like, optional
        A hand URDF; default :data:`handkin.URDF_PATH`.
    description : HandDescription, optional
        Build from a description in memory instead (e.g. :meth:`from_dimensions`).

    Examples
    --------
    >>> hand = HandModel()
    >>> q = hand.neutral()
    >>> means, covariances = hand.gaussians(q)
    >>> means.shape, covariances.shape
    ((16, 3), (16, 3, 3))
    """

    def __init__(self, urdf: str | os.PathLike | None = None, *, description: HandDescription | None = None):
        if description is None:
            from . import URDF_PATH

            description = read_urdf(Path(urdf) if urdf is not None else URDF_PATH)
        self.description = description
        try:
            self.model = pin.buildModelFromXML(urdf_string(description), pin.JointModelFreeFlyer())
        except (RuntimeError, ValueError) as exc:  # Pinocchio's parser reports problems as RuntimeError
            raise URDFError(f"Pinocchio could not load the hand URDF: {exc}") from exc
        self.data = self.model.createData()
        names = set(self.model.names)
        for seg in SEGMENT_NAMES:
            if not self.model.existFrame(seg):
                raise URDFError(f"the URDF has no link {seg!r} (segments: {', '.join(SEGMENT_NAMES)})")
        for _, _, chain in _JOINT_CHAINS:
            for j in chain:
                if j not in names:
                    raise URDFError(f"the URDF has no joint {j!r}")

        self.segment_names: tuple[str, ...] = SEGMENT_NAMES
        self.joint_names: tuple[str, ...] = tuple(self.model.names[2:])
        self._joint_id = {n: self.model.getJointId(n) for n in self.joint_names}
        self._idx_q = {n: self.model.joints[i].idx_q for n, i in self._joint_id.items()}
        self._idx_v = {n: self.model.joints[i].idx_v for n, i in self._joint_id.items()}
        urdf_joint = {j.name: j for j in description.joints}

        # Component frames: the inertial frame of each segment link, added as operational frames.
        self._component_offsets = []  # (p, R) of the component frame in the link frame
        self._component_frames = []
        variances = []
        for seg in SEGMENT_NAMES:
            inertial = description.link(seg).inertial
            p, R = inertial.origin.xyz, inertial.origin.rotation
            self._component_offsets.append((p, R))
            body = self.model.getFrameId(seg, pin.BODY)
            fb = self.model.frames[body]
            frame = pin.Frame(f"{seg}_component", fb.parentJoint, body, fb.placement * pin.SE3(R, p), pin.OP_FRAME)
            self._component_frames.append(self.model.addFrame(frame, False))
            I = inertial.inertia
            variances.append(np.diag(np.trace(I) / 2.0 * np.eye(3) - I) / inertial.mass)
        self.data = self.model.createData()
        #: (16, 3) float, m^2: the diagonal of each component's Lambda (variances along its axes).
        self.component_variances = np.array(variances)
        self.component_variances.setflags(write=False)

        lower = self.model.lowerPositionLimit.copy()
        upper = self.model.upperPositionLimit.copy()
        lower[:3], upper[:3] = -np.inf, np.inf
        lower[3:7], upper[3:7] = -1.0, 1.0
        #: (nq,) lower and upper bounds of q (the palm position is unbounded, the quaternion in [-1, 1]).
        self.lower, self.upper = lower, upper
        self.joint_lower = np.array([lower[self._idx_q[n]] for n in self.joint_names])
        self.joint_upper = np.array([upper[self._idx_q[n]] for n in self.joint_names])

        # The first joint of each chain carries the rest rotation; the others must have none, so that the
        # relative rotation of the chain's end links is a product of rotations about its axes.
        self._chains = []
        for name, jtype, chain in _JOINT_CHAINS:
            for j in chain[1:]:
                if not np.allclose(urdf_joint[j].origin.rotation, np.eye(3), atol=1e-12):
                    raise URDFError(f"joint {j!r} inside the {name} chain must not rotate its frame")
            axes = []
            for j in chain:
                a = urdf_joint[j].axis
                k = int(np.argmax(np.abs(a)))
                if not np.isclose(abs(a[k]), 1.0, atol=1e-12):
                    raise URDFError(f"joint {j!r} axis {a} is not along a frame axis")
                axes.append((k, float(np.sign(a[k]))))
            parent = urdf_joint[chain[0]].parent
            child = urdf_joint[chain[-1]].child
            self._chains.append((name, jtype, chain, parent, child, urdf_joint[chain[0]].origin.rotation, axes))

    # ------------------------------------------------------------------ construction helpers

    @property
    def chains(self) -> tuple:
        """Per anatomical joint: (name, type, URDF joints, parent link, child link, rest rotation (3, 3) of the
        first joint in the parent link, axes [(k, sign)]). The data :mod:`handkin.constraints` builds from."""
        return tuple(self._chains)

    @property
    def component_offsets(self) -> tuple:
        """Per segment: (p (3,), R (3, 3)) of the component frame in the segment's link frame."""
        return tuple(self._component_offsets)

    @classmethod
    def from_dimensions(cls, dims: HandDimensions) -> HandModel:
        """A model of a hand of the given dimensions (scale, side), built in memory."""
        return cls(description=build_description(dims))

    def scaled(self, factor: float) -> HandModel:
        """This hand ``factor`` times as large about the palm link's origin (:func:`handkin.urdf.scaled_description`):
        the hand a tracker that estimated the size ``factor`` has tracked, to replay its joint trajectory on."""
        return self if factor == 1.0 else HandModel(description=scaled_description(self.description, factor))

    @cached_property
    def limits(self) -> JointLimits:
        """The hand's joint limits by URDF joint name, radians (:class:`handkin.limits.JointLimits`)."""
        return JointLimits.of(self.description)

    def with_limits(self, limits, *, degrees: bool = False) -> HandModel:
        """This hand with other joint limits: a new description (and URDF, :func:`handkin.urdf.urdf_string`) whose
        links and joint placements are this hand's.

        Parameters
        ----------
        limits : JointLimits or mapping of str to (float, float)
            All the limits, or joint name -> (lower, upper) for the joints to change (the others keep this
            hand's).
        degrees : bool
            The mapping's values are degrees (default radians).

        Raises
        ------
        InvalidLimitsError
            An unknown joint, lower above upper, or a limit outside what the joint allows
            (:func:`handkin.limits.allowed_range`); the message names the joint.

        Examples
        --------
        >>> stiff = HandModel().with_limits({"index_pip_flexion": (0.0, 30.0)}, degrees=True)
        >>> round(float(np.degrees(stiff.joint_upper[stiff.joint_names.index("index_pip_flexion")])), 6)
        30.0
        """
        new = self.limits.updated(limits, degrees=degrees)
        return HandModel(description=with_limits(self.description, new))

    @classmethod
    def adult(cls, *, side: str = "right", scale: float = 1.0) -> HandModel:
        """The default adult hand (:meth:`HandDimensions.adult`) of the given side and size.

        The right hand at scale 1 is read from the checked-in URDF (``urdf/hand.urdf``), any other is built in
        memory. Raises :class:`~handkin.exceptions.DimensionError` for a side other than "right" / "left" or a
        scale that is not a positive finite number.
        """
        dims = HandDimensions.adult(side=side, scale=scale)  # checks side and scale
        return cls() if side == "right" and scale == 1.0 else cls.from_dimensions(dims)

    @classmethod
    def for_track(cls, track, *, side: str | None = None, scale: float | None = None,
                  tol: float = 1e-4) -> HandModel:
        """The adult hand (:meth:`adult`) a pose file was made with, read from the file's q and centroids.

        A pose file holds, with each q, the component centroids its hand puts there. An adult hand of scale s puts
        them at s times the right or the left hand's, about the palm's origin ``q[:3]``, so the side is the one
        whose centroids match once scaled, and s is that factor (over the per-frame size refinement
        ``extras["scale"]`` of a voxel track that estimated it). Pose files do not record the hand; this reads
        it back, so that a figure is never drawn with the wrong one.

        Parameters
        ----------
        track : handkin.io.PoseTrack
        side : {"right", "left"}, optional
            Expected side; a file made with the other raises.
        scale : float, optional
            Expected scale; a file made with another (by more than 0.1 %) raises.
        tol : float, metres
            Largest distance of a stored centroid from where the hand puts it (the files store float64; 0.1 mm).

        Raises
        ------
        HandMismatchError
            The file's hand is not the expected side or scale, or no adult hand of either side puts the components
            where the file does (another URDF, or joint names of another model).
        """
        hands = {s: cls.adult(side=s) for s in ("right", "left")}
        if tuple(str(n) for n in track.joint_names) != tuple(hands["right"].joint_names):
            raise HandMismatchError("the pose file's joint names are not the adult hand's: it was made with "
                                    "another hand model")
        fits = {}
        for s, hand in hands.items():
            d, p, refine = hand._centroids_of(track)
            k = np.sum(d * p, axis=(1, 2)) / np.sum(d * d, axis=(1, 2))  # least-squares scale per frame
            off = np.linalg.norm(p - k[:, None, None] * d, axis=2).max()
            fits[s] = (float(off), k / refine)
        found = min(fits, key=lambda s: fits[s][0])
        off, sizes = fits[found]
        if off > tol or np.ptp(sizes) > 1e-3 * np.median(sizes):
            raise HandMismatchError(f"no adult hand puts the components where the pose file does (the nearest, a "
                                    f"{found} hand, is {off * 1e3:.1f} mm off): it was made with another hand model")
        found_scale = float(np.round(np.median(sizes), 6))
        if side is not None and side != found:
            raise HandMismatchError(f"the pose file was made with a {found} hand (scale {found_scale:g}), not a "
                                    f"{side} one")
        if scale is not None and abs(scale - found_scale) > 1e-3 * found_scale:
            raise HandMismatchError(f"the pose file was made with a hand of scale {found_scale:g} ({found}), not "
                                    f"{scale:g}")
        return hands[found] if found_scale == 1.0 else cls.adult(side=found, scale=found_scale)

    def check_track(self, track, *, tol: float = 1e-4) -> None:
        """Check that a pose file was made with this hand: that each stored q puts the component centroids where
        the file holds them (scaled about the palm's origin ``q[:3]`` by a voxel track's per-frame size refinement
        ``extras["scale"]``, when it has one). The test :meth:`for_track` makes of the adult hands, for a hand of
        one's own (a URDF of other dimensions, :meth:`HandDimensions.with_digit_lengths`).

        Parameters
        ----------
        track : handkin.io.PoseTrack
        tol : float, metres
            Largest distance of a stored centroid from where this hand puts it (0.1 mm).

        Raises
        ------
        HandMismatchError
            The file's joint names are another model's, or some centroid is more than ``tol`` from this hand's.
        """
        if tuple(str(n) for n in track.joint_names) != tuple(self.joint_names):
            raise HandMismatchError("the pose file's joint names are not this hand's: it was made with another "
                                    "hand model")
        d, p, refine = self._centroids_of(track)
        off = float(np.linalg.norm(p - refine[:, None, None] * d, axis=2).max())
        if off > tol:
            raise HandMismatchError(f"the pose file was not made with this hand: its components lie up to "
                                    f"{off * 1e3:.1f} mm from where this hand puts them")

    def _centroids_of(self, track) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """On up to 5 frames of a pose file, spread over it: where this hand puts the component centroids about
        the palm's origin ``q[:3]`` at the stored q, where the file has them, (F, 16, 3) each, and the file's
        per-frame size refinement ``extras["scale"]`` (F,) (ones without one)."""
        frames = np.unique(np.linspace(0, track.frames - 1, min(track.frames, 5)).round().astype(int))
        refine = np.asarray(track.extras.get("scale", np.ones(track.frames)), float)[frames]
        d = np.array([self.segment_frames(track.q[t])[0] - track.q[t, :3] for t in frames])
        return d, track.positions[frames] - track.q[frames, None, :3], refine

    @property
    def nq(self) -> int:
        """Length of q: 7 (palm position and quaternion) + 21 joint angles = 28."""
        return self.model.nq

    @property
    def nv(self) -> int:
        """Degrees of freedom: 6 (free-flying palm) + 21 = 27."""
        return self.model.nv

    def joint_index(self, name: str) -> int:
        """Index of a revolute joint's angle in q (Pinocchio order)."""
        try:
            return self._idx_q[name]
        except KeyError:
            raise UnknownJointError(name, self.joint_names) from None

    def velocity_index(self, name: str) -> int:
        """Index of a revolute joint's rate in v and of its column in the Jacobians."""
        try:
            return self._idx_v[name]
        except KeyError:
            raise UnknownJointError(name, self.joint_names) from None

    def segment_index(self, name: str) -> int:
        try:
            return self.segment_names.index(name)
        except ValueError:
            raise UnknownJointError(name, self.segment_names) from None

    # ------------------------------------------------------------------ configurations

    def validate(self, q) -> np.ndarray:
        """q as a float array, checked: shape (nq,), finite, unit quaternion (to 1e-6).

        Raises
        ------
        ConfigurationError
        """
        try:
            q = np.asarray(q, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ConfigurationError(f"q must be an array of {self.nq} floats, got {type(q).__name__}") from exc
        if q.shape != (self.nq,):
            raise ConfigurationError(f"q must have shape ({self.nq},), got {q.shape}")
        if not np.all(np.isfinite(q)):
            bad = np.flatnonzero(~np.isfinite(q)).tolist()
            raise ConfigurationError(f"q must be finite, got NaN or inf at indices {bad}")
        norm = np.linalg.norm(q[3:7])
        if abs(norm - 1.0) > 1e-6:
            raise ConfigurationError(f"q[3:7] must be a unit quaternion (x, y, z, w), got norm {norm:.6g}")
        return q

    def neutral(self) -> np.ndarray:
        """The paper's reference pose: palm at the origin, fingers straight and spread, thumb abducted."""
        return pin.neutral(self.model)

    def configuration(self, *, position=(0.0, 0.0, 0.0), rotation=None, joints: dict | None = None,
                      clip: bool = False) -> np.ndarray:
        """Build q from a palm pose and joint angles by name.

        Parameters
        ----------
        position : (3,) float, metres
            Palm link origin (the wrist centre).
        rotation : (3, 3) float or (4,) float, optional
            Palm link orientation in the world: a proper rotation matrix (orthonormal with determinant +1, to
            1e-6), or a quaternion (x, y, z, w) of any non-zero norm, normalised here; identity by default.
        joints : dict of str -> float, radians
            Joint angles by URDF joint name; the others are 0.
        clip : bool
            Clip angles outside the joint limits into them instead of raising :class:`JointLimitError`.

        Raises
        ------
        ConfigurationError
            For a position or angle that is not a finite number, or a rotation that is not a rotation.
        UnknownJointError
            For a joint name the hand does not have.
        JointLimitError
            For an angle outside its joint's limits (by more than 1e-9 rad) unless ``clip``.
        """
        q = self.neutral()
        q[:3] = _finite(position, (3,), "position", "(3,) float metres")
        if rotation is not None:
            q[3:7] = _quaternion(rotation)
        if joints is not None and not isinstance(joints, Mapping):
            raise ConfigurationError(f"joints must be a dict of joint name -> radians, got {type(joints).__name__}")
        for name, value in (joints or {}).items():
            i = self.joint_index(name)
            try:
                angle = float(value)
            except (TypeError, ValueError):
                raise ConfigurationError(f"joint {name!r} must be a number of radians, got {value!r}") from None
            if not np.isfinite(angle):
                raise ConfigurationError(f"joint {name!r} must be a finite number of radians, got {angle}")
            k = self.joint_names.index(name)
            lo, hi = float(self.joint_lower[k]), float(self.joint_upper[k])
            if not lo - _LIMIT_TOL <= angle <= hi + _LIMIT_TOL:
                if not clip:
                    raise JointLimitError(name, angle, lo, hi, hint="pass clip=True to clip it into them")
                angle = min(max(angle, lo), hi)
            q[i] = angle
        return q

    def joint_angles(self, q) -> dict[str, float]:
        """The 21 joint angles of q by name, radians."""
        q = self.validate(q)
        return {n: float(q[self._idx_q[n]]) for n in self.joint_names}

    def random_configuration(self, rng: np.random.Generator, *, position_range: float = 0.1,
                             margin: float = 0.0) -> np.ndarray:
        """A configuration with joint angles uniform within their limits.

        Parameters
        ----------
        rng : numpy.random.Generator
        position_range : float, metres
            The palm position is uniform in ``[-position_range, position_range]^3``; its orientation uniform.
        margin : float, radians
            Keep this far inside every joint limit.
        """
        q = self.neutral()
        q[:3] = rng.uniform(-position_range, position_range, 3)
        quat = rng.normal(size=4)
        q[3:7] = quat / np.linalg.norm(quat)
        for n, lo, hi in zip(self.joint_names, self.joint_lower, self.joint_upper, strict=True):
            q[self._idx_q[n]] = rng.uniform(lo + margin, hi - margin)
        return q

    def check_limits(self, q, *, tol: float = 1e-9) -> None:
        """Raise :class:`JointLimitError` for the first joint of q outside its limits (by more than ``tol``)."""
        q = self.validate(q)
        for n, lo, hi in zip(self.joint_names, self.joint_lower, self.joint_upper, strict=True):
            v = q[self._idx_q[n]]
            if v < lo - tol or v > hi + tol:
                raise JointLimitError(n, v, lo, hi)

    def within_limits(self, q, *, tol: float = 1e-9) -> bool:
        """True when every joint angle of q is within its limits (to ``tol``)."""
        try:
            self.check_limits(q, tol=tol)
        except JointLimitError:
            return False
        return True

    def clip_to_limits(self, q) -> np.ndarray:
        """A copy of q with every joint angle clipped into its limits."""
        q = np.array(self.validate(q))
        idx = [self._idx_q[n] for n in self.joint_names]
        q[idx] = np.clip(q[idx], self.joint_lower, self.joint_upper)
        return q

    def integrate(self, q, v) -> np.ndarray:
        """``q (+) v``: move along the tangent vector v (nv,) from q (``pin.integrate``)."""
        v = np.asarray(v, dtype=float)
        if v.shape != (self.nv,) or not np.all(np.isfinite(v)):
            raise ConfigurationError(f"v must be {self.nv} finite floats, shape ({self.nv},), got shape {v.shape}"
                                     + ("" if v.shape != (self.nv,) else " with NaN or inf"))
        return pin.integrate(self.model, self.validate(q), v)

    def difference(self, q0, q1) -> np.ndarray:
        """The tangent vector v with ``q0 (+) v = q1`` (``pin.difference``)."""
        return pin.difference(self.model, self.validate(q0), self.validate(q1))

    # ------------------------------------------------------------------ kinematics

    def segment_frames(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Component centroids and orientations of the 16 segments.

        Returns
        -------
        positions : (16, 3) float, metres
        rotations : (16, 3, 3) float
            World from component frame.
        """
        q = self.validate(q)
        pin.framesForwardKinematics(self.model, self.data, q)
        return self._read_components()

    def _read_components(self) -> tuple[np.ndarray, np.ndarray]:
        return read_component_frames(self.data, self._component_frames)

    @property
    def component_frame_ids(self) -> tuple[int, ...]:
        """Pinocchio frame ids of the 16 component frames, segment order (for :func:`read_component_frames`)."""
        return tuple(self._component_frames)

    def link_placements(self, q) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """World (position, rotation) of every URDF link frame, virtual links included, by link name."""
        q = self.validate(q)
        pin.framesForwardKinematics(self.model, self.data, q)
        out = {}
        for link in self.description.links:
            M = self.data.oMf[self.model.getFrameId(link.name, pin.BODY)]
            out[link.name] = (M.translation.copy(), M.rotation.copy())
        return out

    def gaussians(self, q) -> tuple[np.ndarray, np.ndarray]:
        """The 16 Gaussian components at q.

        Returns
        -------
        means : (16, 3) float, metres
        covariances : (16, 3, 3) float, m^2
            ``R_i Lambda_i R_i^T``.
        """
        mu, R = self.segment_frames(q)
        return mu, np.einsum("sij,sj,skj->sik", R, self.component_variances, R)

    def jacobians(self, q) -> np.ndarray:
        """Jacobians of the 16 component frames, (16, 6, nv).

        Rows 0-2 are d(centroid)/dv (metres per unit of v), rows 3-5 the world angular velocity; the frame is
        Pinocchio's ``LOCAL_WORLD_ALIGNED`` (origin at the centroid, axes of the world).
        """
        q = self.validate(q)
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        return read_component_jacobians(self.model, self.data, self._component_frames)

    def frames_and_jacobians(self, q) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``segment_frames(q)`` and ``jacobians(q)`` from one kinematics pass (what estimators need)."""
        q = self.validate(q)
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        mu, R = self._read_components()
        return mu, R, read_component_jacobians(self.model, self.data, self._component_frames)

    @cached_property
    def fingertip_links(self) -> tuple[tuple[str, np.ndarray], ...]:
        """(link name, tip point (3,) in that link's frame, metres) of thumb, index, middle, ring and little finger:
        the far end of each distal segment's cylinder axis, the point :meth:`fingertips` places."""
        out = []
        for seg in _FINGERTIP_SEGMENTS:
            c = self.description.link(seg).collisions[0]
            tip = c.origin.xyz + c.origin.rotation[:, 2] * c.length / 2
            tip.setflags(write=False)
            out.append((seg, tip))
        return tuple(out)

    @cached_property
    def _tip_offsets(self) -> list[tuple[int, np.ndarray]]:
        """(segment index, tip point in the component frame) of each fingertip."""
        out = []
        for seg, tip_link in self.fingertip_links:
            p, R = self._component_offsets[self.segment_index(seg)]
            out.append((self.segment_index(seg), R.T @ (tip_link - p)))
        return out

    def fingertips(self, q) -> np.ndarray:
        """(5, 3) world positions (metres) of the tips of thumb, index, middle, ring and little finger."""
        mu, R = self.segment_frames(q)
        return np.array([mu[s] + R[s] @ off for s, off in self._tip_offsets])

    @cached_property
    def solids(self) -> tuple[Solid, ...]:
        """The 20 cylinders of the hand (the URDF's collision solids) in their segments' component frames."""
        out = []
        for s, seg in enumerate(self.segment_names):
            p, R = self._component_offsets[s]
            for c in self.description.link(seg).collisions:
                out.append(Solid(s, c.radius, c.length, R.T @ (c.origin.xyz - p), R.T @ c.origin.rotation[:, 2]))
        return tuple(out)

    @cached_property
    def _solid_table(self) -> tuple[np.ndarray, ...]:
        """:attr:`solids` as arrays: segment (S,), radius (S,), length (S,), centre (S, 3), axis (S, 3)."""
        solids = self.solids
        return (np.array([s.segment for s in solids]), np.array([s.radius for s in solids]),
                np.array([s.length for s in solids]), np.array([s.centre for s in solids]),
                np.array([s.axis for s in solids]))

    def placed_solids(self, means: np.ndarray, rotations: np.ndarray, scale: float = 1.0
                      ) -> tuple[np.ndarray, ...]:
        """The 20 cylinders placed by the component frames of :meth:`segment_frames`, sized by ``scale`` about each
        component's centre (as a hand ``scale`` times this one's size puts them).

        Parameters
        ----------
        means : (16, 3) float, metres
        rotations : (16, 3, 3) float
        scale : float

        Returns
        -------
        segment (S,) int, radius (S,), half length (S,), centre (S, 3) and unit axis (S, 3), metres, world frame.
        """
        seg, radius, length, centre, axis = self._solid_table
        return (seg, scale * radius, 0.5 * scale * length,
                means[seg] + scale * np.einsum("sij,sj->si", rotations[seg], centre),
                np.einsum("sij,sj->si", rotations[seg], axis))

    # ------------------------------------------------------------------ the paper's maximal coordinates

    @cached_property
    def joint_specs(self) -> tuple[JointSpec, ...]:
        """The paper's E: 15 joints (1 ball, 4 Hardy-Spicer, 10 revolute), vectors in component frames."""
        q0 = self.neutral()
        mu, R = self.segment_frames(q0)
        pin.forwardKinematics(self.model, self.data, q0)
        urdf_joint = {j.name: j for j in self.description.joints}
        specs = []
        for name, jtype, chain, parent, child, _, _ in self._chains:
            i, j = self.segment_index(parent), self.segment_index(child)
            first, last = self.data.oMi[self._joint_id[chain[0]]], self.data.oMi[self._joint_id[chain[-1]]]
            centre = last.translation
            a_ij, a_ji = R[i].T @ (centre - mu[i]), R[j].T @ (centre - mu[j])
            if jtype is JointType.BALL:
                q_ij = q_ji = None
            else:
                q_ij = R[i].T @ (first.rotation @ urdf_joint[chain[0]].axis)
                q_ji = R[j].T @ (last.rotation @ urdf_joint[chain[-1]].axis)
            for v in (a_ij, a_ji, q_ij, q_ji):
                if v is not None:
                    v.setflags(write=False)
            specs.append(JointSpec(name, jtype, parent, child, i, j, a_ij, a_ji, q_ij, q_ji, chain))
        return tuple(specs)

    def to_maximal(self, q) -> np.ndarray:
        """The paper's maximal coordinates of q: (16, 6) rows ``(mu_x, mu_y, mu_z, theta_x, theta_y, theta_z)``.

        Metres and radians, ``R_i = Rz(theta_z) Ry(theta_y) Rx(theta_x)`` (eq. 1).
        """
        mu, R = self.segment_frames(q)
        return np.hstack([mu, matrix_to_euler(R)])

    def from_maximal(self, x) -> np.ndarray:
        """Reduced coordinates q from maximal coordinates, exact on the constraint manifold.

        The palm's pose is read from its own component; each joint's angles from the relative rotation of its
        two segments (positions of the other segments are implied by the kinematic chain). Off the manifold this
        is the q whose joint rotations best explain the relative orientations; joint angles are not clipped.

        Parameters
        ----------
        x : (16, 6) or (96,) float
        """
        x = np.asarray(x, dtype=float)
        if x.size != 96 or not np.all(np.isfinite(x)):
            raise ConfigurationError(f"maximal coordinates must be 96 finite floats ((16, 6)), got shape {x.shape}")
        return self.from_frames(x.reshape(16, 6)[:, :3], euler_to_matrix(x.reshape(16, 6)[:, 3:]))

    def from_frames(self, positions: np.ndarray, rotations: np.ndarray) -> np.ndarray:
        """Reduced coordinates q from component centroids (16, 3) and rotations (16, 3, 3); see from_maximal."""
        links = np.einsum("sij,skj->sik", rotations, np.array([R for _, R in self._component_offsets]))
        p0, _ = self._component_offsets[0]
        q = self.neutral()
        q[:3] = positions[0] - links[0] @ p0
        q[3:7] = pin.Quaternion(links[0]).normalized().coeffs()
        for _, _, chain, parent, child, rest, axes in self._chains:
            rel = rest.T @ links[self.segment_index(parent)].T @ links[self.segment_index(child)]
            for j, angle in zip(chain, chain_angles(rel, axes), strict=True):
                q[self._idx_q[j]] = angle
        return q
