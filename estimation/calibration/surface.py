"""The hand's surface as a function of its proportions and pose, in CasADi: what a calibration fits.

The surface is the rendered hand's (:class:`estimation.render.HandSurface`): a capsule per digit segment, its
radius :data:`RADIUS_SCALE` of the segment's cylinder and its caps reaching :data:`CAP_OVERHANG` of a radius past
the cylinder's ends, and one ellipsoid for the palm with the second moments of the palm's five cylinders. A
surface with rounded ends rather than the URDF's flat cylinders because a hand is rounded: the lengths a
calibration recovers are joint centre to joint centre, the flesh past the last joint the convention's.

Forward kinematics is written here as CasADi expressions, because ``pinocchio.casadi`` is not in the PyPI wheel
and the proportions enter the joint placements: :func:`handkin.urdf.build_description` places every joint and
solid at positions that are affine in the parameters of :mod:`~estimation.calibration.parameters` (sums of
lengths and multiples of the palm's radius) and turns them by constant rotations, so the description's numbers
are read off as ``v0 + G theta`` (``G`` by differences of descriptions, the affinity and the constant rotations
checked on a second hand) and the chain is composed symbolically, joint by joint, in the description's order.
The test checks the placements against Pinocchio's at the prior and at other proportions.

Pose variables of one frame, ``x`` (27,): the palm's translation (3, metres, world) and a rotation increment (3,
radians, world, about the current palm rotation ``R0``, a parameter: the Jacobian is exact at zero increment,
where it is evaluated), then the 21 joint angles in :attr:`handkin.HandModel.joint_names` order.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np

from handkin.dimensions import HandDimensions
from handkin.model import HandModel
from handkin.urdf import HandDescription, build_description

from .parameters import DIGIT_SEGMENTS, PARAMETER_NAMES, dimensions_from, parameter_vector

__all__ = ["CAP_OVERHANG", "N_CAPSULES", "N_PRIMITIVE_VALUES", "RADIUS_SCALE", "PALM_SCALE", "HandSurfaceModel",
           "Primitives"]

#: Capsule radius over cylinder radius: :class:`estimation.render.HandSurface`'s default.
RADIUS_SCALE = 0.95
#: How far each cap reaches past its cylinder's end, in capsule radii: :class:`~estimation.render.HandSurface`'s.
CAP_OVERHANG = 0.5
#: Scale of the palm's second-moment ellipsoid: :class:`~estimation.render.HandSurface`'s.
PALM_SCALE = 1.0
#: The digit segments' capsules, one each.
N_CAPSULES = len(DIGIT_SEGMENTS)
#: Length of the primitives' vector: per capsule its two axis ends and radius (7), then the ellipsoid's centre
#: (3), axes (3 x 3, columns, column-major) and semi-axes (3).
N_PRIMITIVE_VALUES = 7 * N_CAPSULES + 15


@dataclass(frozen=True)
class Primitives:
    """The surface of one frame, world frame, metres.

    Attributes
    ----------
    a, b : (15, 3) float
        Each digit capsule's axis ends.
    r : (15,) float
        Capsule radii.
    centre : (3,) float
        The palm ellipsoid's centre.
    axes : (3, 3) float
        Its axes (columns).
    semi : (3,) float
        Its semi-axes.
    """

    a: np.ndarray
    b: np.ndarray
    r: np.ndarray
    centre: np.ndarray
    axes: np.ndarray
    semi: np.ndarray

    @classmethod
    def from_vector(cls, v: np.ndarray) -> Primitives:
        v = np.asarray(v, dtype=float).reshape(-1)
        n = N_CAPSULES
        caps = v[: 7 * n].reshape(n, 7)
        e = v[7 * n:]
        return cls(caps[:, 0:3], caps[:, 3:6], caps[:, 6], e[0:3], e[3:12].reshape(3, 3, order="F"), e[12:15])


def _description_values(d: HandDescription, digit_links: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """The numbers of a description that the parameters move (joint origins; each digit's and the palm's solids'
    centres, lengths and radii), (V,), and those that must not move (rotations, axes), (W,)."""
    moving, fixed = [], []
    for j in d.joints:
        moving.append(j.origin.xyz)
        fixed += [j.origin.rotation.ravel(), j.axis]
    for name in digit_links + ("palm",):
        for c in d.link(name).collisions:
            moving += [c.origin.xyz, [c.length, c.radius]]
            fixed.append(c.origin.rotation[:, 2])
    return np.concatenate(moving), np.concatenate(fixed)


def _rotation_about(axis: np.ndarray, angle) -> ca.SX:
    """Rotation by ``angle`` (CasADi) about a constant unit ``axis`` (3,), Rodrigues' formula."""
    k = ca.DM(np.asarray(axis, float))
    K = ca.DM(np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]]))
    return ca.DM.eye(3) + ca.sin(angle) * K + (1.0 - ca.cos(angle)) * (k @ k.T - ca.DM.eye(3))


class HandSurfaceModel:
    """The calibration's surface model of a hand of one side: CasADi Functions of (parameters, pose).

    Parameters
    ----------
    side : {"right", "left"}

    Attributes
    ----------
    function : casadi.Function
        ``primitives(theta[36], x[27], R0[3x3]) -> v[N_PRIMITIVE_VALUES]`` (see :class:`Primitives`).
    jacobian_function : casadi.Function
        ``(theta, x, R0) -> (v, dv/dx [N x 27], dv/dtheta [N x 36])``.
    joint_names : tuple of str
        The order of the joint angles in ``x`` (Pinocchio's, :attr:`handkin.HandModel.joint_names`).
    """

    def __init__(self, side: str = "right"):
        self.side = side
        adult = HandDimensions.adult(side=side)
        self._adult = adult
        theta0 = parameter_vector(adult)
        d0 = build_description(adult)
        v0, w0 = _description_values(d0, DIGIT_SEGMENTS)
        P = len(PARAMETER_NAMES)
        G = np.empty((len(v0), P))
        for i in range(P):  # affine, so any step gives the exact column; a tenth of the value keeps it well inside
            step = np.zeros(P)
            step[i] = 0.1 * theta0[i]
            v, w = _description_values(build_description(dimensions_from(adult, theta0 + step)), DIGIT_SEGMENTS)
            G[:, i] = (v - v0) / step[i]
        check = theta0 * np.random.default_rng(0).uniform(0.85, 1.15, P)
        v, w = _description_values(build_description(dimensions_from(adult, check)), DIGIT_SEGMENTS)
        if np.abs(v - (v0 + G @ (check - theta0))).max() > 1e-9 or np.abs(w - w0).max() > 1e-9:
            raise RuntimeError("handkin.urdf.build_description no longer places the joints and solids affinely in "
                               "the calibration's parameters with constant rotations: the calibration's surface "
                               "model must be rebuilt for it")
        self._v0, self._G, self._theta0 = v0, G, theta0
        self.joint_names = HandModel.from_dimensions(adult).joint_names
        self._build(d0)

    @cached_property
    def _model(self) -> HandModel:
        return HandModel.from_dimensions(self._adult)

    def _build(self, d: HandDescription) -> None:
        theta = ca.SX.sym("theta", len(PARAMETER_NAMES))
        x = ca.SX.sym("x", 27)
        R0 = ca.SX.sym("R0", 3, 3)
        values = ca.DM(self._v0) + ca.DM(self._G) @ (theta - ca.DM(self._theta0))
        cursor = 0

        def take(n):
            nonlocal cursor
            out = values[cursor:cursor + n]
            cursor += n
            return out

        w = x[3:6]
        hat_w = ca.vertcat(ca.horzcat(0, -w[2], w[1]), ca.horzcat(w[2], 0, -w[0]), ca.horzcat(-w[1], w[0], 0))
        # First order in the increment: exact value and Jacobian at w = 0, where the fit evaluates it.
        frames = {"palm": ((ca.DM.eye(3) + hat_w) @ R0, x[0:3])}
        angle = {n: x[6 + k] for k, n in enumerate(self.joint_names)}
        for j in d.joints:
            xyz = take(3)
            Rp, pp = frames[j.parent]
            R = Rp @ ca.DM(j.origin.rotation)
            frames[j.child] = (R @ _rotation_about(j.axis, angle[j.name]), pp + Rp @ xyz)
        caps = []
        for name in DIGIT_SEGMENTS:
            (c,) = d.link(name).collisions
            centre, (length, radius) = take(3), ca.vertsplit(take(2))
            direction = ca.DM(c.origin.rotation[:, 2])
            rad = RADIUS_SCALE * radius
            half = 0.5 * length - (1.0 - CAP_OVERHANG) * rad
            R, p = frames[name]
            caps += [p + R @ (centre - half * direction), p + R @ (centre + half * direction), rad]
        # The palm ellipsoid: the second moments of its (non-overlapping) cylinders in closed form, in the palm frame.
        volume, first, second = 0, 0, 0
        for c in d.link("palm").collisions:
            centre, (length, radius) = take(3), ca.vertsplit(take(2))
            u = ca.DM(c.origin.rotation[:, 2])
            vol = np.pi * radius**2 * length
            spread = (length**2 / 12.0) * (u @ u.T) + (radius**2 / 4.0) * (ca.DM.eye(3) - u @ u.T)
            volume += vol
            first += vol * centre
            second += vol * (spread + centre @ centre.T)
        mean = first / volume
        cov = second / volume - mean @ mean.T
        # The palm's cylinders lie in its x-y plane (checked below), so the principal axes are a turn in that plane
        # and z: the 2 x 2 eigenproblem in closed form.
        cxx, cyy, cxy, czz = cov[0, 0], cov[1, 1], cov[0, 1], cov[2, 2]
        phi = 0.5 * ca.atan2(2.0 * cxy, cxx - cyy)
        half_sum, root = 0.5 * (cxx + cyy), ca.sqrt((0.5 * (cxx - cyy)) ** 2 + cxy**2)
        axes_local = ca.vertcat(ca.horzcat(ca.cos(phi), -ca.sin(phi), 0), ca.horzcat(ca.sin(phi), ca.cos(phi), 0),
                                ca.horzcat(0, 0, 1))
        semi = PALM_SCALE * ca.sqrt(5.0 * ca.vertcat(half_sum + root, half_sum - root, czz))
        R, p = frames["palm"]
        ell = [p + R @ mean, ca.reshape(R @ axes_local, 9, 1), semi]
        v = ca.vertcat(*caps, *ell)
        if cursor != len(self._v0) or v.shape[0] != N_PRIMITIVE_VALUES:
            raise RuntimeError("the surface model read the description's numbers out of step")
        self.function = ca.Function("primitives", [theta, x, R0], [v], ["theta", "x", "R0"], ["v"])
        self.jacobian_function = ca.Function(
            "primitives_jacobian", [theta, x, R0], [v, ca.jacobian(v, x), ca.jacobian(v, theta)],
            ["theta", "x", "R0"], ["v", "dv_dx", "dv_dtheta"])
        self._check_palm_plane(d)

    def _check_palm_plane(self, d: HandDescription) -> None:
        for c in d.link("palm").collisions:
            if abs(c.origin.xyz[2]) > 1e-12 or abs(c.origin.rotation[2, 2]) > 1e-12:
                raise RuntimeError("the palm's cylinders no longer lie along its x-y plane: the surface model's "
                                   "closed-form palm ellipsoid does not hold for them")

    # ------------------------------------------------------------------ poses

    def pose_of(self, hand: HandModel, q) -> tuple[np.ndarray, np.ndarray]:
        """The pose variables of a configuration q (nq,) of ``hand``: ``x`` (27,) with zero rotation increment, and
        the palm rotation ``R0`` (3, 3)."""
        import pinocchio as pin

        q = hand.validate(q)
        x = np.zeros(27)
        x[0:3] = q[0:3]
        x[6:] = [q[hand.joint_index(n)] for n in self.joint_names]
        return x, pin.Quaternion(q[3:7]).toRotationMatrix()

    def configuration(self, hand: HandModel, x: np.ndarray, R0: np.ndarray) -> np.ndarray:
        """The configuration q (nq,) of ``hand`` at pose variables ``x`` (rotation increment applied) and ``R0``."""
        import pinocchio as pin

        q = hand.neutral()
        q[0:3] = x[0:3]
        R = pin.exp3(np.asarray(x[3:6], float)) @ R0
        q[3:7] = pin.Quaternion(R).normalized().coeffs()
        for k, n in enumerate(self.joint_names):
            q[hand.joint_index(n)] = x[6 + k]
        return q

    def primitives(self, theta, x, R0) -> Primitives:
        """The surface at parameters ``theta`` (36,) and pose ``x`` (27,), ``R0`` (3, 3)."""
        return Primitives.from_vector(np.asarray(self.function(theta, x, R0)))
