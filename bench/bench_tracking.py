"""Speed of tracking at 6 mm and 2.5 mm voxels, split into E-step, M-step and projection, and one ECM iteration
beside one EM iteration of scikit-learn's GaussianMixture(16, covariance_type="full") on the same voxels, and the
E-step compiled (what the ECM runs) beside its NumPy form.

Run: ``.venv/bin/python bench/bench_tracking.py [--frames 200] [--paper-frames 40]``. Prints figures; asserts
nothing (speed is measured here, never in a unit test).
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from estimation.ecm import ECM, ConvergenceWarning
from estimation.gmm import box_e_step, box_log_densities, e_step, quadratic_features
from handkin import HandModel
from handkin.sequences import make_sequence
from handkin.voxelize import voxelize


def track_timed(hand, ecm, images, q0):
    """Track like estimation.tracker.Tracker but keep each fit's stage timings."""
    q, scale = q0, 1.0
    totals = {"e_step": 0.0, "m_step": 0.0, "projection": 0.0}
    iters = 0
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        for image in images:
            fit = ecm.fit(image, q, q_prior=q, scale=scale)
            q, scale = fit.q, fit.scale
            iters += fit.n_iter
            for k in totals:
                totals[k] += fit.timings[k]
    wall = time.perf_counter() - t0
    return wall, totals, iters


def one_iteration_vs_sklearn(hand, image, q, repeats=50):
    from sklearn.mixture import GaussianMixture

    ecm = ECM(hand)
    points = image.points
    ref = points.mean(axis=0)
    features = quadratic_features(points - ref)
    mu, R = hand.segment_frames(q)
    cov = np.einsum("sij,sj,skj->sik", R, ecm.lam, R)
    log_w = np.log(ecm.volume_weights)
    t0 = time.perf_counter()
    for _ in range(repeats):  # the NumPy E-step of the default's membership densities
        log_dens = box_log_densities(points, mu, R, ecm.lam, ecm.box_beta)
        e_step(points, mu, cov, log_w, features=features, reference=ref, log_dens=log_dens)
    numpy_e = (time.perf_counter() - t0) / repeats
    centred = np.ascontiguousarray((points - ref).T)
    t0 = time.perf_counter()
    for _ in range(repeats):  # the compiled one the ECM uses, and its M-step
        E = box_e_step(points, mu, R, ecm.lam, log_w, ecm.box_beta, reference=ref, centred=centred)
    compiled_e = (time.perf_counter() - t0) / repeats
    t0 = time.perf_counter()
    for _ in range(repeats):
        ecm._joint_m_step(q, E, q)
    ours = compiled_e + (time.perf_counter() - t0) / repeats
    gm = GaussianMixture(16, covariance_type="full", max_iter=1, weights_init=ecm.volume_weights, means_init=mu,
                         precisions_init=np.linalg.inv(cov))
    gm._initialize_parameters(points, np.random.default_rng(0).integers(1 << 31))  # private: one clean iteration
    t0 = time.perf_counter()
    for _ in range(repeats):
        _, log_resp = gm._e_step(points)
        gm._m_step(points, log_resp)
    theirs = (time.perf_counter() - t0) / repeats
    return ours, theirs, compiled_e, numpy_e


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--paper-frames", type=int, default=40)
    args = parser.parse_args()
    hand = HandModel()
    qs = make_sequence("wave", hand, 200)
    print(f"{'voxels':>7} {'method':>14} {'frames':>6} {'N/frame':>8} {'fps':>7} {'it/frame':>8} "
          f"{'E ms':>7} {'M ms':>7} {'proj ms':>8}")
    for voxel_size in (0.006, 0.0025):
        images = [voxelize(hand, q, voxel_size) for q in qs[: args.frames]]
        n = np.mean([len(im.points) for im in images])
        for label, ecm, frames in (("joint", ECM(hand), args.frames),
                                   ("paper/newton", ECM(hand, method="paper"), args.paper_frames)):
            wall, totals, iters = track_timed(hand, ecm, images[:frames], qs[0])
            per = {k: 1000 * v / frames for k, v in totals.items()}
            print(f"{voxel_size * 1000:>5.1f}mm {label:>14} {frames:>6} {n:>8.0f} {frames / wall:>7.1f} "
                  f"{iters / frames:>8.1f} {per['e_step']:>7.2f} {per['m_step']:>7.2f} {per['projection']:>8.2f}")
        ours, theirs, compiled_e, numpy_e = one_iteration_vs_sklearn(hand, images[100 % len(images)],
                                                                     qs[100 % len(images)])
        print(f"{voxel_size * 1000:>5.1f}mm one iteration: joint-space ECM {1000 * ours:.3f} ms, "
              f"scikit-learn GaussianMixture(16, full) EM {1000 * theirs:.3f} ms ({theirs / ours:.1f}x); "
              f"its E-step compiled {1000 * compiled_e:.3f} ms, in NumPy {1000 * numpy_e:.3f} ms")


if __name__ == "__main__":
    main()
