"""Forward kinematics of many configurations at once: (N, nq) in, (N, points, 3) out, without a Python loop per
configuration.

Pinocchio's Python wheel has no batched forward kinematics: ``pin.forwardKinematics`` takes one configuration
per call, so 100,000 configurations are 100,000 calls from Python (``bench/bench_limits.py`` times both).
:class:`BatchKinematics` is written by hand for that reason. It reads every joint's parent, placement and axis
from the Pinocchio model itself (the same kinematics by construction; a test holds it to Pinocchio's numbers to
1e-12 m), then walks the tree once, joint by joint, each step a few elementwise array operations over all N
configurations: each joint, about a frame axis of its frame, turns two columns of its parent's rotation.

>>> import numpy as np, handkin
>>> from handkin.kinematics import BatchKinematics
>>> hand = handkin.HandModel()
>>> fk = BatchKinematics(hand)
>>> qs = np.array([hand.random_configuration(np.random.default_rng(k)) for k in range(3)])
>>> fk.fingertips(qs).shape
(3, 5, 3)
"""

from __future__ import annotations

import numpy as np

from .exceptions import ConfigurationError, UnknownJointError
from .model import HandModel

__all__ = ["CHUNK", "BatchKinematics", "pinocchio_fingertips"]

#: Configurations computed together by :meth:`BatchKinematics.frame_points`: a chunk's arrays (a 3 x 3 rotation
#: and a position per joint, 8192 configurations: 6 MB for the 22 joints) stay in the processor's cache from one
#: joint to the next, where those of 100,000 configurations at once do not (``docs/benchmarks.md``).
CHUNK = 8192


def _quaternion_matrices(quat: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices of (N, 4) unit quaternions (x, y, z, w), Pinocchio's convention."""
    x, y, z, w = quat.T
    R = np.empty((len(quat), 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - z * w)
    R[:, 0, 2] = 2 * (x * z + y * w)
    R[:, 1, 0] = 2 * (x * y + z * w)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - x * w)
    R[:, 2, 0] = 2 * (x * z - y * w)
    R[:, 2, 1] = 2 * (y * z + x * w)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def _times(A: np.ndarray, M: np.ndarray) -> np.ndarray:
    """The rotations (3, 3, N) times one constant (3, 3) matrix, each (3, 3) product entry by entry over N
    (the zero entries of M skipped)."""
    out = np.zeros_like(A)
    for j in range(3):
        for k in range(3):
            if M[k, j] != 0.0:
                out[:, j] += M[k, j] * A[:, k]
    return out


def _apply(A: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The rotations (3, 3, N) applied to one constant vector (3,): (3, N)."""
    out = np.zeros(A.shape[::2])
    for k in range(3):
        if v[k] != 0.0:
            out += v[k] * A[:, k]
    return out


class BatchKinematics:
    """Batched forward kinematics of a :class:`HandModel` (its free-flyer root and revolute joints).

    Parameters
    ----------
    hand : HandModel

    Raises
    ------
    ValueError
        The model has a joint other than the free-flyer root and one-DOF revolute joints.
    """

    def __init__(self, hand: HandModel):
        self.hand = hand
        model = hand.model
        if model.joints[1].shortname() != "JointModelFreeFlyer":
            raise ValueError(f"expected a free-flyer root joint, got {model.joints[1].shortname()}")
        self._joints = []  # (joint id, parent id, idx_q, placement R (3, 3), placement p (3,), axis (3,))
        for i in range(2, model.njoints):
            jm = model.joints[i]
            if jm.nq != 1 or jm.nv != 1:
                raise ValueError(f"joint {model.names[i]!r} ({jm.shortname()}) is not a one-DOF revolute joint")
            data = jm.createData()
            jm.calc(data, np.zeros(model.nq))
            S = np.asarray(data.S).reshape(6)
            axis = S[3:]
            if np.abs(S[:3]).max() > 1e-12 or np.sort(np.abs(axis)).tolist() != [0.0, 0.0, 1.0]:
                raise ValueError(f"joint {model.names[i]!r} ({jm.shortname()}) is not a revolute joint about a frame "
                                 "axis (the hand's joints all are, HandModel checks it)")
            M = model.jointPlacements[i]
            self._joints.append((i, model.parents[i], jm.idx_q, M.rotation.copy(), M.translation.copy(), axis.copy()))
        self.njoints = model.njoints

    # ------------------------------------------------------------------ placements

    def _checked(self, qs) -> np.ndarray:
        try:
            qs = np.asarray(qs, dtype=float)
        except (TypeError, ValueError):
            raise ConfigurationError(f"configurations must be an (N, {self.hand.nq}) float array") from None
        if qs.ndim != 2 or qs.shape[1] != self.hand.nq:
            raise ConfigurationError(f"configurations must be (N, {self.hand.nq}) floats, got shape {qs.shape}")
        if not np.all(np.isfinite(qs)):
            raise ConfigurationError("configurations must be finite")
        norms = np.linalg.norm(qs[:, 3:7], axis=1)
        if np.any(np.abs(norms - 1.0) > 1e-6):
            bad = int(np.argmax(np.abs(norms - 1.0)))
            raise ConfigurationError(f"configuration {bad}: q[3:7] must be a unit quaternion, got norm "
                                     f"{norms[bad]:.6g}")
        return qs

    def joint_placements(self, qs) -> tuple[np.ndarray, np.ndarray]:
        """World placements of every joint frame (Pinocchio's ``data.oMi``) for N configurations.

        Parameters
        ----------
        qs : (N, nq) float
            Configurations in Pinocchio order (:class:`HandModel`).

        Returns
        -------
        R : (N, njoints, 3, 3) float
        p : (N, njoints, 3) float, metres
            Index 0 is the universe (identity), 1 the palm's free flyer, then the revolute joints by joint id.
        """
        Rs, ps = self._placements(self._checked(qs))
        return np.stack(Rs).transpose(3, 0, 1, 2), np.stack(ps).transpose(2, 0, 1)

    def _placements(self, qs: np.ndarray) -> tuple[list, list]:
        """Per joint id, the world rotations (3, 3, N) and positions (3, N): the configurations along the last
        axis, so that every step below is an elementwise operation on contiguous rows of N numbers."""
        n = len(qs)
        Rs: list = [np.broadcast_to(np.eye(3)[:, :, None], (3, 3, n))] + [None] * (self.njoints - 1)
        ps: list = [np.zeros((3, n))] + [None] * (self.njoints - 1)
        quat = qs[:, 3:7]
        Rs[1] = np.ascontiguousarray(
            _quaternion_matrices(quat / np.linalg.norm(quat, axis=1, keepdims=True)).transpose(1, 2, 0))
        ps[1] = np.ascontiguousarray(qs[:, :3].T)
        angles = np.ascontiguousarray(qs.T)
        for i, parent, iq, Rm, pm, axis in self._joints:
            Rp = Rs[parent]
            A = Rp if np.array_equal(Rm, np.eye(3)) else _times(Rp, Rm)
            theta = angles[iq]
            # A joint about +-axis k (a frame axis, checked on construction) turns two columns of A: with (k, b, d)
            # a cyclic order of (x, y, z), A R_k(t) has columns A_k, c A_b + s A_d, c A_d - s A_b.
            k = int(np.argmax(np.abs(axis)))
            c, s = np.cos(theta), np.sin(axis[k] * theta)
            b, d = (k + 1) % 3, (k + 2) % 3
            R = np.empty_like(A)
            R[:, k] = A[:, k]
            np.multiply(A[:, b], c, out=R[:, b])
            R[:, b] += s * A[:, d]
            np.multiply(A[:, d], c, out=R[:, d])
            R[:, d] -= s * A[:, b]
            Rs[i] = R
            ps[i] = ps[parent] + _apply(Rp, pm)
        return Rs, ps

    def frame_points(self, qs, frames, offsets=None) -> np.ndarray:
        """World positions of points fixed in some of the model's frames (links, component frames), for N
        configurations.

        Parameters
        ----------
        qs : (N, nq) float
        frames : sequence of str
            Pinocchio frame names: URDF links (``"index_distal"``), component frames (``"index_distal_component"``).
        offsets : (F, 3) float, metres, optional
            The point in each frame (default its origin).

        Returns
        -------
        (N, F, 3) float, metres
        """
        model = self.hand.model
        ids = []
        for name in frames:
            if not model.existFrame(name):
                raise UnknownJointError(str(name), tuple(f.name for f in model.frames))
            ids.append(model.getFrameId(name))
        offsets = np.zeros((len(ids), 3)) if offsets is None else np.asarray(offsets, float).reshape(len(ids), 3)
        joint = [model.frames[f].parentJoint for f in ids]
        # Each point in its parent joint's frame: the frame's placement applied to the offset.
        local = [model.frames[f].placement.act(o) for f, o in zip(ids, offsets, strict=True)]
        qs = self._checked(qs)
        out = np.empty((len(qs), len(ids), 3))
        for start in range(0, len(qs), CHUNK):
            Rs, ps = self._placements(qs[start:start + CHUNK])
            for f, (j, v) in enumerate(zip(joint, local, strict=True)):
                out[start:start + CHUNK, f] = (ps[j] + _apply(Rs[j], v)).T
        return out

    def link_positions(self, qs, links=None) -> np.ndarray:
        """World origins of URDF link frames (default all of the description's, in its order), (N, L, 3) metres."""
        links = [link.name for link in self.hand.description.links] if links is None else list(links)
        return self.frame_points(qs, links)

    def fingertips(self, qs) -> np.ndarray:
        """(N, 5, 3) world positions (metres) of the tips of thumb, index, middle, ring and little finger, as
        :meth:`HandModel.fingertips`: the far end of each distal segment's cylinder axis."""
        links = self.hand.fingertip_links
        return self.frame_points(qs, [name for name, _ in links], np.array([tip for _, tip in links]))


def pinocchio_fingertips(hand: HandModel, qs) -> np.ndarray:
    """The per-configuration reference of :meth:`BatchKinematics.fingertips`: one Pinocchio call per
    configuration (:meth:`HandModel.fingertips`), (N, 5, 3) metres."""
    return np.array([hand.fingertips(q) for q in np.asarray(qs, float)])

