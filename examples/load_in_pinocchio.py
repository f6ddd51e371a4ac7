"""Load the hand URDF in Pinocchio, with and without handkin, and check forward kinematics against hand geometry.

Run from the repository root::

    python examples/load_in_pinocchio.py

Prints the model's sizes and joint names, then fingertip positions computed three ways (plain Pinocchio on
the URDF file, :class:`handkin.HandModel`, and by hand from the segment lengths) for two poses whose answer is
known in closed form.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

import handkin
from handkin.dimensions import HandDimensions


def plain_pinocchio_tip(model: pin.Model, data: pin.Data, q: np.ndarray, link: str, length: float) -> np.ndarray:
    """Tip of a distal segment (its link frame x axis, ``length`` along) with nothing but Pinocchio."""
    pin.framesForwardKinematics(model, data, q)
    M = data.oMf[model.getFrameId(link, pin.BODY)]
    return M.translation + M.rotation[:, 0] * length


def main() -> None:
    # 1. Plain Pinocchio: the URDF with a free-flying palm.
    model = pin.buildModelFromUrdf(str(handkin.URDF_PATH), pin.JointModelFreeFlyer())
    data = model.createData()
    print(f"URDF: {handkin.URDF_PATH}")
    print(f"Pinocchio model {model.name!r}: nq = {model.nq} (expected 28), nv = {model.nv} (expected 27), "
          f"{model.njoints - 2} revolute joints (expected 21)")
    print("joints in Pinocchio (tree) order:", ", ".join(model.names[2:]))

    # 2. handkin on top of it: the same q layout, with names and Gaussian components.
    hand = handkin.HandModel()
    dims = HandDimensions.adult()
    print(f"handkin.HandModel: {len(hand.segment_names)} segments (expected 16), nv = {hand.nv} (expected 27)")

    # Pose A: q = 0. The middle finger is straight along the palm's x axis, so its tip lies at the hand length
    # from the wrist, on the middle metacarpal ray (y = palm radius), the MCP's dorsal offset above the palm.
    q = hand.neutral()
    expected = np.array([dims.hand_length, dims.palm_radius, dims.mcp_dorsal_offset])
    L = dims.lengths["middle_distal"]
    print("\npose A: neutral (fingers straight)")
    print(f"  middle fingertip expected  {np.round(expected, 9)} m")
    print(f"  plain Pinocchio            {np.round(plain_pinocchio_tip(model, data, q, 'middle_distal', L), 9)} m")
    print(f"  HandModel.fingertips       {np.round(hand.fingertips(q)[2], 9)} m")

    # Pose B: the palm turned and moved, the middle finger's PIP at 90 degrees and MCP at 0. Then the middle
    # and distal phalanges point along the palm's -z (toward the palm side): tip = MCP + proximal * x - (middle +
    # distal) * z, seen through the palm pose.
    palm = pin.SE3(pin.utils.rpyToMatrix(0.3, -0.2, 1.0), np.array([0.1, -0.05, 0.2]))
    q = hand.configuration(position=palm.translation, rotation=palm.rotation,
                           joints={"middle_pip_flexion": math.pi / 2})
    mcp = np.array([dims.carpal_length + dims.lengths["middle_metacarpal"], dims.palm_radius, dims.mcp_dorsal_offset])
    local = mcp + dims.lengths["middle_proximal"] * np.array([1.0, 0, 0]) - (
        dims.lengths["middle_middle"] + dims.lengths["middle_distal"]) * np.array([0, 0, 1.0])
    expected = palm.act(local)
    computed_plain = plain_pinocchio_tip(model, data, q, "middle_distal", L)
    computed = hand.fingertips(q)[2]
    print("\npose B: palm moved and turned, middle PIP flexed 90 degrees")
    print(f"  middle fingertip expected  {np.round(expected, 9)} m")
    print(f"  plain Pinocchio            {np.round(computed_plain, 9)} m")
    print(f"  HandModel.fingertips       {np.round(computed, 9)} m")
    worst = max(np.abs(computed_plain - expected).max(), np.abs(computed - expected).max())
    print(f"  largest difference: {worst:.2e} m")

    means, covariances = hand.gaussians(q)
    sd = np.sqrt(np.linalg.eigvalsh(covariances[0]))
    print(f"\npalm Gaussian at pose B: centroid {np.round(means[0], 4)} m, standard deviations {np.round(sd, 4)} m")
    if worst > 1e-8:  # the URDF keeps lengths to 1e-9 m (handkin.urdf.LENGTH_PRECISION)
        raise SystemExit(f"forward kinematics disagree with the closed form by {worst:.3g} m")


if __name__ == "__main__":
    main()
