"""The thumb: the ball CMC against Chang and Pollard's two offset axes, and the SR305 fits' thumb joints at a limit.

``--parts axes``: Chang and Pollard (2008) fit the thumb CMC of 24 subjects with two axes, flexion-extension then
abduction-adduction, 4.6 mm apart along their common perpendicular and at 87 deg. The model's CMC is the paper's
ball (three axes through one point). Random thumb poses within the limits are posed on the offset-axis thumb (the
flexion axis moved 4.6 mm proximal along the metacarpal, so that the rest poses agree; the abduction axis turned 3
deg about the metacarpal), and the ball's five thumb angles are fitted (least squares within the limits) to its
MCP, IP and tip: printed, how far the two thumbs lie apart at the same angles and after the fit (mm). The thumb
chain's forward kinematics is written out here for the offset axes (the model reads no such chain); it is checked
against Pinocchio's for the ball.

``--parts sr305``: the SR305 open-palm and bent-fingers folders (``../shared/data/sr305_hand_depth``) tracked by
``handpose track DIR --intrinsics readme.txt`` (the default depth path, the hand's size estimated), and with
``--calibrate`` also by the hand ``handpose calibrate`` makes of the open palm (``--urdf``): per thumb joint, the
frames at a limit (within half a degree), and the median IoU of the model's image against the hand's pixels.

Run: ``.venv/bin/python bench/bench_thumb.py [--parts axes sr305] [--calibrate] [--samples 500]``.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from handkin import HandModel

THUMB = ("thumb_cmc_flexion", "thumb_cmc_abduction", "thumb_cmc_rotation", "thumb_mcp_flexion", "thumb_ip_flexion")
#: Chang and Pollard (2008): the mean separation of the CMC's two axes (metres) and their skew off 90 deg (radians).
AXIS_OFFSET = 0.0046
AXIS_SKEW = math.radians(90.0 - 87.0)
SR305 = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "sr305_hand_depth"
FOLDERS = {"open palm": "20210326-230536", "fingers bent": "20210326-231615"}


def _rotation(axis, angle: float) -> np.ndarray:
    return Rotation.from_rotvec(np.asarray(axis, float) * angle).as_matrix()


class ThumbChain:
    """The thumb's MCP, IP and tip in the palm frame (metres) from its five angles, for the ball CMC
    (``offset=0, skew=0``) or two offset, skewed axes; the rest placement, lengths and tip are ``hand``'s."""

    def __init__(self, hand: HandModel):
        joints = {j.name: j for j in hand.description.joints}
        self.rest, self.origin = joints["thumb_cmc_flexion"].origin.rotation, joints["thumb_cmc_flexion"].origin.xyz
        self.metacarpal = joints["thumb_mcp_flexion"].origin.xyz[0]
        self.proximal = joints["thumb_ip_flexion"].origin.xyz[0]
        self.tip = dict(hand.fingertip_links)["thumb_distal"]

    def points(self, angles, offset: float = 0.0, skew: float = 0.0) -> np.ndarray:
        """(3, 3) MCP, IP and tip for ``angles`` (5,) radians in :data:`THUMB` order."""
        flexion, abduction, rotation, mcp, ip = angles
        R = self.rest @ _rotation([0, 1, 0], flexion)
        p = self.origin - offset * self.rest[:, 0] + R @ [offset, 0.0, 0.0]
        R = R @ _rotation([0, -math.sin(skew), math.cos(skew)], abduction) @ _rotation([1, 0, 0], rotation)
        p_mcp = p + R @ [self.metacarpal, 0.0, 0.0]
        R = R @ _rotation([0, 1, 0], mcp)
        p_ip = p_mcp + R @ [self.proximal, 0.0, 0.0]
        R = R @ _rotation([0, 1, 0], ip)
        return np.array([p_mcp, p_ip, p_ip + R @ self.tip])


def axes_part(samples: int, seed: int = 0) -> None:
    hand = HandModel()
    chain = ThumbChain(hand)
    idx = [hand.joint_index(n) for n in THUMB]
    lo = np.array([hand.limits[n][0] for n in THUMB])
    hi = np.array([hand.limits[n][1] for n in THUMB])
    rng = np.random.default_rng(seed)
    x = rng.uniform(lo, hi)
    q = hand.neutral()
    q[idx] = x
    links = hand.link_placements(q)
    pinocchio = np.array([links["thumb_proximal"][0], links["thumb_distal"][0], hand.fingertips(q)[0]])
    check = np.abs(chain.points(x) - pinocchio).max()
    same, fitted, moved = [], [], []
    for _ in range(samples):
        x = rng.uniform(lo, hi)
        target = chain.points(x, AXIS_OFFSET, AXIS_SKEW)
        same.append(np.linalg.norm(chain.points(x) - target, axis=1).max())
        fit = least_squares(lambda y, t=target: (chain.points(y) - t).ravel(), x, bounds=(lo, hi))
        fitted.append(np.linalg.norm(fit.fun.reshape(3, 3), axis=1).max())
        moved.append(np.degrees(np.abs(fit.x - x)).max())
    same, fitted = 1000 * np.array(same), 1000 * np.array(fitted)
    print(f"Offset CMC axes ({AXIS_OFFSET * 1000:.1f} mm, {90 - math.degrees(AXIS_SKEW):.0f} deg) against the ball, "
          f"{samples} thumb poses within the limits (hand-written chain vs Pinocchio: {check:.1e} m)")
    print("| ball's thumb | median [mm] | 95 % [mm] | max [mm] |\n| --- | ---: | ---: | ---: |")
    for label, v in (("at the same angles", same), ("its angles fitted", fitted)):
        print(f"| {label} | {np.median(v):.2f} | {np.percentile(v, 95):.2f} | {v.max():.2f} |")
    print(f"the fit moves the angles by {np.median(moved):.1f} deg (median of each pose's largest), "
          f"{np.max(moved):.1f} at most")


def _at_limits(poses: Path, folder: Path, urdf: Path | None, intrinsics) -> tuple[float, dict, int]:
    from estimation.depth import folder_observations, silhouette_agreement
    from handkin.io import load_poses

    track = load_poses(poses)
    hand = HandModel(urdf) if urdf is not None else HandModel()
    scale = track.extras.get("scale")
    ious = []
    for k, (q, obs) in enumerate(zip(track.q, folder_observations(folder, intrinsics), strict=True)):
        if obs.data is not None:
            sized = hand.scaled(float(scale[k])) if scale is not None else hand
            ious.append(silhouette_agreement(sized, q, obs.data, intrinsics).iou)
    counts = {}
    for name in THUMB:
        angle = np.degrees(track.q[:, hand.joint_index(name)])
        lo, hi = hand.limits.degrees()[name]
        counts[name] = (int(np.sum(angle <= lo + 0.5)), int(np.sum(angle >= hi - 0.5)))
    return float(np.median(ious)), counts, track.frames


def sr305_part(calibrate: bool) -> None:
    from estimation.cli import main as handpose
    from estimation.depth import load_intrinsics

    if not SR305.is_dir():
        print(f"SR305 frames not found at {SR305}: part sr305 skipped")
        return
    readme = SR305 / "readme.txt"
    intrinsics = load_intrinsics(readme)
    limits = HandModel().limits.degrees()
    print("Thumb CMC limits [deg]: " + ", ".join(f"{n[6:]} {lo:g}..{hi:g}" for n, (lo, hi) in limits.items()
                                                 if n.startswith("thumb")))
    print("| hand | frames | median IoU | " + " | ".join(n[6:] for n in THUMB) + " | seconds |")
    print("| --- | --- | ---: | " + " | ".join("---:" for _ in THUMB) + " | ---: |")
    with tempfile.TemporaryDirectory() as tmp:
        hands: dict[str, Path | None] = {"adult, size estimated": None}
        if calibrate:
            own = Path(tmp) / "own.urdf"
            start = time.perf_counter()
            handpose(["calibrate", str(SR305 / FOLDERS["open palm"]), "--intrinsics", str(readme), "--out", str(own),
                      "-q"])
            print(f"(calibrated on the open palm in {time.perf_counter() - start:.0f} s)")
            hands["calibrated"] = own
        for label, urdf in hands.items():
            for name, sub in FOLDERS.items():
                poses = Path(tmp) / f"{sub}.npz"
                start = time.perf_counter()
                handpose(["track", str(SR305 / sub), "--intrinsics", str(readme), "--out", str(poses), "-q"]
                         + (["--urdf", str(urdf)] if urdf is not None else []))
                seconds = time.perf_counter() - start
                iou, counts, frames = _at_limits(poses, SR305 / sub, urdf, intrinsics)
                cells = " | ".join(f"{lo} / {hi}" for lo, hi in counts.values())
                print(f"| {label} | {name}, {frames} | {iou:.3f} | {cells} | {seconds:.0f} |")
    print("(each thumb joint: frames at its lower / upper limit, within 0.5 deg)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--parts", nargs="+", choices=("axes", "sr305"), default=["axes", "sr305"])
    ap.add_argument("--calibrate", action="store_true", help="sr305: also track with the calibrated hand")
    ap.add_argument("--samples", type=int, default=500, help="axes: thumb poses")
    args = ap.parse_args()
    if "axes" in args.parts:
        axes_part(args.samples)
    if "sr305" in args.parts:
        sr305_part(args.calibrate)


if __name__ == "__main__":
    main()
