"""The streaming rig pipeline and the silhouettes' view terms: threaded stages give what the serial ones give, a
stage's error reaches the consumer, and the view's residuals and gradients against direct computations."""

from __future__ import annotations

import numpy as np
import pytest

from estimation.ecm import ECM
from estimation.multiview import SilhouetteView
from estimation.pipeline import MultiFrame, RigPipeline
from estimation.rig import SilhouettePipeline, SyntheticRig
from handkin import HandModel
from handkin.sequences import make_sequence


@pytest.fixture(scope="module")
def hand():
    return HandModel()


@pytest.fixture(scope="module")
def setting(hand):
    """A small rendered rig (192 x 144), its fitted silhouettes, three frames of the wave and their poses."""
    rig = SyntheticRig(seed=0, width=192, height=144)
    rng = np.random.default_rng(1)
    sil = SilhouettePipeline().fit(*rig.backgrounds(rng, 5))
    qs = make_sequence("wave", hand, 200)[[0, 5, 10]]
    qs = np.array([rig.place(hand, q) for q in qs])
    frames = list(rig.frames(hand, qs, rng))
    return rig, sil, qs, frames


def test_threaded_stages_give_the_serial_observations(setting, hand):
    rig, sil, qs, frames = setting
    pipe = RigPipeline(rig.rig, sil, rig.bounds, voxel_size=0.006)
    serial = list(pipe.observations(frames, threads=False))
    threaded = list(pipe.observations(frames, threads=True, queue_size=1))
    assert len(serial) == len(threaded) == 3
    for a, b in zip(serial, threaded, strict=True):
        np.testing.assert_array_equal(a.image.points, b.image.points)
        assert a.view.cameras == b.view.cameras == (0, 1, 2, 3)
        assert {"silhouettes", "carving", "view"} <= set(b.timings) and not b.flags
    track = pipe.track(frames, qs[0], hand=hand)
    assert track.frames == 3 and track.extras["cameras"].all()


def test_a_stage_error_reaches_the_consumer(setting):
    rig, sil, _, frames = setting
    pipe = RigPipeline(rig.rig, sil, rig.bounds, voxel_size=0.006)
    bad = MultiFrame(frames[0].color[:3], frames[0].thermal[:3], index=1, name="three cameras")
    with pytest.raises(ValueError, match="three cameras has 3 cameras' images, the rig 4"):
        list(pipe.observations([frames[0], bad, frames[1]], threads=True))

    def broken_source():
        yield frames[0]
        raise OSError("the capture card went away")

    with pytest.raises(OSError, match="capture card"):
        list(pipe.observations(broken_source(), threads=True))


def test_frame_without_any_camera_has_no_hand(setting):
    rig, sil, _, frames = setting
    pipe = RigPipeline(rig.rig, sil, rig.bounds, voxel_size=0.006)
    empty = MultiFrame((None,) * 4, (None,) * 4, index=7)
    obs = pipe.observation(empty)
    assert obs.image is None and obs.flags == {"camera-missing"}
    one = MultiFrame((frames[0].color[0], None, None, None), (frames[0].thermal[0], None, None, None))
    obs = pipe.observation(one)
    assert obs.flags == {"camera-missing"} and obs.view.cameras == (0,) and list(obs.data.cameras) == [1, 0, 0, 0]


def test_view_gradients_against_finite_differences(setting, hand):
    rig, sil, qs, frames = setting
    masks = sil.masks(frames[0].color, frames[0].thermal)
    view = SilhouetteView(rig.rig, masks, sigma=0.002, inset=0.5, robust=1e9)
    rng = np.random.default_rng(3)
    mu, _ = hand.segment_frames(qs[0])
    points = mu[rng.integers(0, 16, 40)] + rng.normal(0.0, 0.01, (40, 3))
    radii = np.full(40, 0.007)
    r, G = view.residuals(points, radii)
    assert r.shape == (40, 4) and np.count_nonzero(r) > 10  # some points off the silhouettes, some inside
    def numeric(h):
        out = np.zeros(r.shape + (3,))
        for axis in range(3):
            step = np.zeros(3)
            step[axis] = h
            plus, minus = view.residuals(points + step, radii)[0], view.residuals(points - step, radii)[0]
            out[..., axis] = (plus - minus) / (2 * h)
        return out

    fine, coarse = numeric(1e-4), numeric(3e-4)  # metres: a tenth and a third of a pixel here
    # where the distance transform is smooth (both steps agree: not on its ridges, not at the outline)
    size = np.linalg.norm(fine, axis=-1)
    smooth = (r > 0.5) & (np.linalg.norm(fine - coarse, axis=-1) < 0.05 * size) & (size > 0)
    assert np.count_nonzero(smooth) > 0.6 * np.count_nonzero(r > 0.5)
    # Sobel's 3 x 3 differences of OpenCV's distance transform against the interpolant's own slope: the same
    # direction, and a size within a half (the transform's approximate L2 and Sobel's smoothing at corners)
    g, n = G[smooth], fine[smooth]
    cosine = np.einsum("ij,ij->i", g, n) / (np.linalg.norm(g, axis=1) * np.linalg.norm(n, axis=1))
    ratio = np.linalg.norm(g, axis=1) / np.linalg.norm(n, axis=1)
    assert np.mean(cosine > 0.95) > 0.9 and np.all(cosine > 0.5)
    assert np.mean((ratio > 0.5) & (ratio < 1.5)) > 0.9


def test_rays_at_the_true_pose_and_far_from_it(setting, hand):
    rig, sil, qs, frames = setting
    masks = sil.masks(frames[0].color, frames[0].thermal)
    view = SilhouetteView(rig.rig, masks, rays_per_camera=100, robust=1e9)  # no Huber: plain distances
    assert view.n_rays > 200
    ecm = ECM(hand)
    costs = []
    for shift in (0.0, 0.02):
        q = qs[0].copy()
        q[1] += shift
        mu, R = hand.segment_frames(q)
        seg, local, normal = view.correspondences(hand, mu, R)
        closest = mu[seg] + np.einsum("nij,nj->ni", R[seg], local)
        n_world = np.einsum("nij,nj->ni", R[seg], normal)
        r, _ = view.point_residuals(closest, n_world)
        # each unexplained ray's residual is its distance from the matched solid's surface, over sigma
        gap = np.linalg.norm(view.points - closest, axis=1)
        np.testing.assert_allclose(np.abs(r) * view.sigma, gap, rtol=1e-6)
        # ... the least over the solids, brute force: each axis sampled at 401 points, each ray's nearest sample
        _, radius, half, centre, axis = hand.placed_solids(mu, R)
        t = np.linspace(-1.0, 1.0, 401)
        o, d = view._ray_o, view._ray_d
        least = np.full(len(o), np.inf)
        for s_ in range(len(radius)):
            samples = centre[s_] + (t * half[s_])[:, None] * axis[s_]  # (T, 3)
            w = samples[None] - o[:, None]  # (M, T, 3)
            off = np.linalg.norm(w - np.einsum("mtk,mk->mt", w, d)[..., None] * d[:, None], axis=2)
            least = np.minimum(least, off.min(axis=1) - radius[s_])
        assert abs(len(seg) - np.count_nonzero(least > 0)) <= 2  # a sample's error can tip a grazing ray
        np.testing.assert_allclose(np.sort(gap), np.sort(least[least > 0])[-len(gap):], atol=3e-4)
        costs.append(float(r @ r) + float(np.sum(ecm._view_residuals(view, q, mu, R, None, 1.0) ** 2)))
        if shift == 0.0:
            assert len(seg) < 0.3 * view.n_rays  # at the true pose most rays meet the model
    assert costs[1] > 3 * costs[0]  # a hand 2 cm off leaves many silhouette pixels unexplained


def test_view_input_checks(setting):
    rig, sil, _, frames = setting
    masks = sil.masks(frames[0].color, frames[0].thermal)
    with pytest.raises(ValueError, match="one mask"):
        SilhouetteView(rig.rig, masks[:3])
    with pytest.raises(ValueError, match="mask 1 must be the camera's"):
        SilhouetteView(rig.rig, [masks[0], masks[1][:10], masks[2], masks[3]])
    with pytest.raises(ValueError, match="inset"):
        SilhouetteView(rig.rig, masks, inset=2.0)
    view = SilhouetteView(rig.rig, [masks[0], None, np.zeros_like(masks[2]), masks[3]])
    assert view.cameras == (0, 3)


def test_compiled_term_against_opencv_projection(setting, hand):
    """The compiled model-to-data term against its NumPy form on OpenCV's projectPoints, with lens distortion."""
    from estimation.cameras import Camera, CameraRig

    rig, sil, qs, frames = setting
    masks = sil.masks(frames[0].color, frames[0].thermal)
    cams = CameraRig(tuple(Camera(K=c.K, dist=[-0.1, 0.02, 0.001, -0.002, 0.003, 0.01, 0.0, 0.002], R=c.R, t=c.t,
                                  width=c.width, height=c.height, name=c.name) for c in rig.rig))
    rng = np.random.default_rng(4)
    mu, _ = hand.segment_frames(qs[0])
    points = mu[rng.integers(0, 16, 100)] + rng.normal(0.0, 0.02, (100, 3))
    radii = rng.uniform(0.005, 0.01, 100)
    for cameras in (rig.rig, cams):
        view = SilhouetteView(cameras, masks, sigma=0.001, inset=0.8)
        assert view._compiled
        r, G = view.residuals(points, radii)
        view._compiled = False
        r_cv, G_cv = view.residuals(points, radii)
        assert np.count_nonzero(r) > 50 and np.count_nonzero(r > view.robust) > 5  # quadratic and Huber parts
        np.testing.assert_allclose(r, r_cv, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(G, G_cv, rtol=1e-6, atol=1e-6 * np.abs(G_cv).max())


def assert_nearly_all_equal(got, want, *, fraction: float = 1e-4):
    """Equal masks but for at most ``fraction`` of the pixels (at least one): a pixel exactly at a threshold may
    fall either side when the compiled kernel and NumPy round an intermediate differently."""
    assert got.shape == want.shape and got.dtype == want.dtype == np.bool_
    differ = int(np.count_nonzero(got != want))
    assert differ <= max(1, int(fraction * got.size)), f"{differ} of {got.size} pixels differ"


def test_compiled_silhouettes_against_the_array_forms(setting):
    """Horprasert's compiled foreground against classify(); the compiled thermal gain and window against the
    window on temperature(); integer thermal counts with saturation too."""
    from estimation.silhouettes import Label, ThermalSilhouette

    rig, sil, _, frames = setting
    for c in range(4):
        model, thermal = sil.color_[c], sil.thermal_[c]
        for frame in frames:
            fg = model.segment(frame.color[c])
            assert fg.any()
            assert_nearly_all_equal(fg, model.classify(frame.color[c]) == Label.FOREGROUND)
            lo, hi = thermal.window
            temp = thermal.temperature(frame.thermal[c])
            assert_nearly_all_equal(thermal.segment(frame.thermal[c]), (temp >= lo) & (temp <= hi))
    for frame in frames:  # combined by AND, the color model tested only inside the thermal window: the same masks
        restricted = sil.masks(frame.color, frame.thermal)
        whole, color_masks, _ = sil.masks(frame.color, frame.thermal, details=True)
        assert all(np.array_equal(a, b) for a, b in zip(restricted, whole, strict=True))
        assert all(c.sum() > m.sum() for c, m in zip(color_masks, whole, strict=True))  # the raw ones are whole
    for frame in frames:  # the window and the foreground in one pass: the same mask as the two, and its box
        for c in range(4):
            model, thermal = sil.color_[c], sil.thermal_[c]
            mask, box = thermal.segment_with(frame.thermal[c], model, frame.color[c])
            tm = thermal.segment(frame.thermal[c])
            np.testing.assert_array_equal(mask, tm & model.segment(frame.color[c], where=tm))
            rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
            assert box.tolist() == [rows[0], rows[-1] + 1, cols[0], cols[-1] + 1]
        masks = sil.masks(frame.color, frame.thermal)  # the planes of one array, in order, as the carver reads them
        assert all(m.base is masks[0].base for m in masks) and masks[0].base.shape == (4, *masks[0].shape)
    celsius = ThermalSilhouette(window=sil.thermal_[0].window, to_celsius=lambda t: t).fit(
        sil.thermal_[0].background_)  # no compiled gain: the two calls
    frame = frames[0]
    mask, box = celsius.segment_with(frame.thermal[0], sil.color_[0], frame.color[0])
    tm = celsius.segment(frame.thermal[0])
    np.testing.assert_array_equal(mask, tm & sil.color_[0].segment(frame.color[0]))
    assert mask.any() and box[1] > box[0] and not mask[:box[0]].any() and not mask[box[1]:].any()
    empty, box = celsius.segment_with(np.full_like(frame.thermal[0], 21.0), sil.color_[0], frame.color[0])
    assert not empty.any() and box[1] <= box[0]
    rng = np.random.default_rng(5)
    background = rng.integers(1000, 3000, (60, 80)).astype(np.uint16)
    image = (background * 1.1).astype(np.uint16)
    image[20:40, 30:50] = 2500
    image[0, :10] = 65535  # saturated border pixels stay out of the gain
    window = ThermalSilhouette(window=(2200.0, 2300.0)).fit(background)
    temp = window.temperature(image)
    mask = window.segment(image)
    assert_nearly_all_equal(mask, (temp >= 2200.0) & (temp <= 2300.0))
    assert mask[25:35, 35:45].all()
