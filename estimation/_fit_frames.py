"""The hand's component frames as a fit asks for them: from Pinocchio directly, remembered for the last few poses.

A joint-space ECM fit asks for the 16 component frames (and their Jacobians) some 20 times a frame, and for the
frames of one pose several times (the M-step's accepted trial, the next E-step, the settled-pose test, the scale
update). :meth:`handkin.model.HandModel.segment_frames` checks q again on every call, and reading the frames back
from Pinocchio costs more than the forward kinematics themselves (3 microseconds). Here the poses come from the fit
itself (checked once, at its start) and the last few poses' frames are kept. The frames and Jacobians are read as
the hand reads them (:func:`handkin.model.read_component_frames`, :func:`~handkin.model.read_component_jacobians`),
``integrate`` and the joint limits are Pinocchio's and the hand's; this class owns a Pinocchio ``Data`` of its own,
so it does not disturb the hand's.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from handkin.exceptions import ConfigurationError
from handkin.model import HandModel, read_component_frames, read_component_jacobians

__all__ = ["FitFrames"]


class FitFrames:
    """Component frames and Jacobians of ``hand`` at poses a fit has already checked.

    Parameters
    ----------
    hand : HandModel
    kept : int
        How many poses' frames are remembered.
    """

    def __init__(self, hand: HandModel, kept: int = 4):
        self.model = hand.model
        self.data = hand.model.createData()
        self.frame_ids = hand.component_frame_ids
        self.nv = hand.nv
        self.joint_q = np.array([hand.joint_index(n) for n in hand.joint_names])
        self.lower, self.upper = np.asarray(hand.joint_lower), np.asarray(hand.joint_upper)
        self.kept = int(kept)
        self._cache: dict[bytes, tuple] = {}

    def __getstate__(self):  # Pinocchio's Data is rebuilt, the remembered poses dropped
        state = self.__dict__.copy()
        state["data"], state["_cache"] = None, {}
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self.data = self.model.createData()

    def frames(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centroids (16, 3) metres and rotations (16, 3, 3) at q, read-only (``segment_frames``)."""
        key = q.tobytes()
        hit = self._cache.get(key)
        if hit is None:
            pin.framesForwardKinematics(self.model, self.data, q)
            hit = self._remember(key, (*read_component_frames(self.data, self.frame_ids), None))
        return hit[0], hit[1]

    def frames_and_jacobians(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``frames(q)`` and the frames' Jacobians (16, 6, nv), ``LOCAL_WORLD_ALIGNED`` as
        :meth:`HandModel.jacobians`, read-only."""
        key = q.tobytes()
        hit = self._cache.get(key)
        if hit is None or hit[2] is None:
            pin.computeJointJacobians(self.model, self.data, q)
            pin.updateFramePlacements(self.model, self.data)
            mu, R = read_component_frames(self.data, self.frame_ids)
            hit = self._remember(key, (mu, R, read_component_jacobians(self.model, self.data, self.frame_ids)))
        return hit

    def step(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """``q (+) v`` (``pin.integrate``) with every joint clipped into its limits."""
        if not np.all(np.isfinite(v)):
            raise ConfigurationError(f"v must be {self.nv} finite floats, got NaN or inf")
        out = pin.integrate(self.model, q, v)
        out[self.joint_q] = np.clip(out[self.joint_q], self.lower, self.upper)
        return out

    def _remember(self, key: bytes, entry: tuple) -> tuple:
        for a in entry:
            if a is not None:
                a.setflags(write=False)
        cache = self._cache
        cache.pop(key, None)
        cache[key] = entry
        while len(cache) > self.kept:
            cache.pop(next(iter(cache)))
        return entry
