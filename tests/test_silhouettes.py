"""Silhouettes: the Horprasert color model, thermal windows with gain compensation, the FLIR reader."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest

from estimation.silhouettes import (
    FlirFormatError,
    HorprasertModel,
    Label,
    PlanckCalibration,
    SilhouetteError,
    ThermalSilhouette,
    border_mask,
    clean_mask,
    estimate_gain,
    read_flir_jpeg,
)

H, W = 96, 128


# ---------------------------------------------------------------------- Horprasert
def _background(rng) -> np.ndarray:
    """A colored, textured scene (H, W, 3) float in [40, 180]: wall above, green floor below."""
    yy, xx = np.mgrid[0:H, 0:W] / np.array([H, W])[:, None, None]
    wall = np.stack([150 + 20 * xx, 155 + 15 * yy, 160 - 10 * xx], axis=-1)
    floor = np.stack([60 + 20 * xx, 140 - 20 * yy, 70 + 10 * xx], axis=-1)
    scene = np.where((yy < 0.4)[..., None], wall, floor)
    return np.clip(scene + rng.uniform(-15, 15, (H, W, 3)), 40, 180)


def _noisy(rng, img, sigma=2.5) -> np.ndarray:
    return np.clip(np.rint(img + rng.normal(0, sigma, img.shape)), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(7)
    bg = _background(rng)
    train = np.stack([_noisy(rng, bg) for _ in range(40)])
    model = HorprasertModel(detection_rate=0.999).fit(train)
    yy, xx = np.mgrid[0:H, 0:W]
    shadow = ((yy - 70) / 12.0) ** 2 + ((xx - 40) / 25.0) ** 2 < 1  # cast shadow on the floor
    obj = (np.abs(yy - 40) < 18) & (np.abs(xx - 90) < 14)  # a red-ish object, other chromaticity
    frame = bg.copy()
    frame[shadow] *= 0.55
    frame[obj] = [50.0, 60.0, 170.0]
    return dict(rng=rng, bg=bg, train=train, model=model, shadow=shadow, obj=obj, frame=frame)


def test_distortions_match_a_per_pixel_least_squares_reference(scene):
    model, rng = scene["model"], np.random.default_rng(1)
    frame = _noisy(rng, scene["bg"] * rng.uniform(0.6, 1.3, (H, W, 1)))
    alpha, cd = model.distortions(frame)
    for y, x in rng.integers(0, [H, W], (25, 2)):
        e = model.mean_[y, x].astype(np.float64)
        s = model.std_[y, x].astype(np.float64)
        i = frame[y, x].astype(np.float64)
        a_ref, *_ = np.linalg.lstsq((e / s)[:, None], i / s, rcond=None)  # argmin_a |(I - a E) / s|
        cd_ref = np.linalg.norm((i - a_ref[0] * e) / s)
        np.testing.assert_allclose(alpha[y, x], a_ref[0], rtol=1e-5)
        np.testing.assert_allclose(cd[y, x], cd_ref, rtol=1e-4, atol=1e-4)


def test_fit_statistics_and_thresholds_follow_the_method(scene):
    model, train = scene["model"], scene["train"]
    np.testing.assert_allclose(model.mean_, train.mean(axis=0), atol=1e-3)
    np.testing.assert_allclose(model.std_, np.maximum(train.std(axis=0), model.min_std), atol=1e-3)
    # a and b are the RMS of (alpha - 1) and CD over the training frames (where the floors do not bind)
    alphas, cds = zip(*(model.distortions(f) for f in train), strict=True)
    a = np.sqrt(np.mean((np.stack(alphas) - 1.0) ** 2, axis=0))
    b = np.sqrt(np.mean(np.stack(cds) ** 2, axis=0))
    np.testing.assert_allclose(model.a_, np.maximum(a, model.a_), rtol=1e-4)
    free = model.b_ > b * (1 - 1e-4)
    assert free.mean() > 0.5
    np.testing.assert_allclose(model.b_[free], b[free], rtol=1e-4)
    # thresholds: detection rate r of the normalised training distortions
    hats = [model.normalized_distortions(f) for f in train]
    alpha_hat = np.stack([h[0] for h in hats])
    cd_hat = np.stack([h[1] for h in hats])
    r = model.detection_rate
    assert abs(np.mean(cd_hat <= model.tau_cd_) - r) < 1e-4
    inside = (alpha_hat > model.tau_alpha2_) & (alpha_hat < model.tau_alpha1_)
    assert abs(np.mean(inside) - r) < 2e-4
    assert model.tau_alpha2_ < 0 < model.tau_alpha1_  # tau_alpha1 is the upper threshold, as in the paper
    background_rate = np.mean([np.mean(model.classify(f) == Label.BACKGROUND) for f in train])
    print(f"training frames labelled background: {background_rate:.5f} (r = {r})")
    assert background_rate > 1 - 2.5 * (1 - r)


def test_cast_shadow_is_shadow_not_foreground(scene):
    model, rng = scene["model"], scene["rng"]
    labels = model.classify(_noisy(rng, scene["frame"]))
    shadow, obj = scene["shadow"], scene["obj"]
    rest = ~shadow & ~obj
    print("shadow region labels:", {lab.name: round(float(np.mean(labels[shadow] == lab)), 4) for lab in Label})
    assert np.mean(labels[shadow] == Label.SHADOW) > 0.97
    assert np.mean(labels[shadow] == Label.FOREGROUND) < 0.01
    assert np.mean(labels[obj] == Label.FOREGROUND) > 0.99
    assert np.mean(labels[rest] == Label.BACKGROUND) > 0.99
    assert labels.dtype == np.uint8


@pytest.mark.parametrize("gain", [0.75, 1.25])
def test_foreground_holds_under_a_global_brightness_change(scene, gain):
    model, rng, obj = scene["model"], scene["rng"], scene["obj"]
    frame = _noisy(rng, scene["frame"] * gain)
    fg = model.segment(frame)
    labels = model.classify(frame)
    assert np.mean(fg[obj]) > 0.99
    assert np.mean(fg[~obj]) < 0.005  # the rest turns shadow or highlight, not foreground
    expected = Label.SHADOW if gain < 1 else Label.HIGHLIGHT
    assert np.mean(labels[~obj & ~scene["shadow"]] == expected) > 0.95


def test_dark_pixels_are_foreground_not_shadow_with_the_guard(scene):
    rng, bg, obj = scene["rng"], scene["bg"], scene["obj"]
    frame = bg.copy()
    frame[obj] *= 0.12  # a dark object with the background's chromaticity
    frame = _noisy(rng, frame)
    unguarded = HorprasertModel(min_brightness=None).fit(scene["train"])
    assert np.mean(unguarded.classify(frame)[obj] == Label.SHADOW) > 0.9
    assert np.mean(scene["model"].classify(frame)[obj] == Label.FOREGROUND) > 0.99  # min_brightness = 0.3
    tau_lo = float((0.3 - 1.0) / np.median(unguarded.a_))
    paper_guard = HorprasertModel(min_brightness=None, tau_alpha_lo=tau_lo).fit(scene["train"])
    assert np.mean(paper_guard.classify(frame)[obj] == Label.FOREGROUND) > 0.95


def test_horprasert_errors():
    with pytest.raises(SilhouetteError, match=r"\(K, H, W, 3\)"):
        HorprasertModel().fit(np.zeros((5, 10, 10)))
    with pytest.raises(SilhouetteError, match="at least 2"):
        HorprasertModel().fit(np.zeros((1, 10, 10, 3)))
    with pytest.raises(SilhouetteError, match="not fitted"):
        HorprasertModel().classify(np.zeros((10, 10, 3)))
    with pytest.raises(SilhouetteError, match="detection_rate"):
        HorprasertModel(detection_rate=1.0)
    model = HorprasertModel().fit(np.full((3, 10, 10, 3), 100, np.uint8))
    with pytest.raises(SilhouetteError, match="like the training frames"):
        model.classify(np.zeros((10, 12, 3)))
    assert not model.segment(np.full((10, 10, 3), 100, np.uint8)).any()  # a static scene, quantisation floors


def test_clean_mask_removes_speckle_and_fills_holes():
    m = np.zeros((60, 60), bool)
    m[10:50, 10:40] = True
    m[25:30, 20:25] = False  # a hole
    m[2, 55] = True  # speckle
    out = clean_mask(m, opening=3, min_area=20, closing=3)
    assert out[27, 22] and not out[2, 55]
    assert out[10:50, 10:40].all()


def _clean_mask_reference(m, opening, min_area, closing):
    """clean_mask's steps with OpenCV's labelling with statistics (what it did before it counted the areas
    itself)."""
    out = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_OPEN, np.ones((opening, opening), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(out, connectivity=8)
    keep = np.zeros(n, dtype=bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_area
    out = keep[labels].astype(np.uint8)
    return cv2.morphologyEx(out, cv2.MORPH_CLOSE, np.ones((closing, closing), np.uint8)).astype(bool)


def test_clean_mask_drops_the_blobs_labelling_with_statistics_drops():
    rng = np.random.default_rng(8)
    one = np.zeros((50, 70), bool)
    one[10:30, 20:45] = True  # 500 pixels: kept at 300, dropped at 600
    cases = [(one, 300), (one, 600), (np.zeros((50, 70), bool), 10)]
    for density in (0.03, 0.1, 0.3):
        blocks = np.kron(rng.random((10, 14)) < density, np.ones((5, 5), bool))
        cases += [(blocks, 30), (blocks, 60), (blocks, 1)]
    for m, area in cases:
        got = clean_mask(m, opening=3, min_area=area, closing=5, fill_holes=False)
        np.testing.assert_array_equal(got, _clean_mask_reference(m, 3, area, 5))


def test_window_bounds_decide_as_the_division_does():
    """The compiled window compares t with two bounds instead of dividing it by the gain: the same decision as
    ``lo <= t / m <= hi`` at every float64 within 60 ulps of either edge, for random gains and windows."""
    from estimation.silhouettes._kernels import _window_bounds

    rng = np.random.default_rng(12)
    bounds = _window_bounds.py_func
    for m in rng.uniform(0.3, 3.0, 100):
        for lo, hi in ((26.0, 28.0), (2200.0, 2300.0), (0.1, 0.3)):
            a, b = bounds(m, lo, hi)
            edges = np.array([lo * m, hi * m])
            t = (edges[:, None] + np.arange(-60, 61)[None, :] * np.spacing(edges)[:, None]).ravel()
            np.testing.assert_array_equal((a <= t) & (t <= b), (lo <= t / m) & (t / m <= hi))


# ---------------------------------------------------------------------- thermal
def _thermal_scene(rng, shape=(120, 160)):
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    bg = 60 + 120 * (xx / w) + 30 * np.sin(yy / 9.0) + rng.uniform(-5, 5, shape)
    bg[:10, :14] = 255.0  # a saturated lamp in the border
    hand = ((yy - h / 2) / (h * 0.3)) ** 2 + ((xx - w / 2) / (w * 0.22)) ** 2 < 1
    return np.clip(bg, 0, 255), hand


@pytest.mark.parametrize("m", [0.82, 1.15])
def test_gain_is_recovered_within_one_percent_with_a_hand_in_the_middle(m):
    rng = np.random.default_rng(11)
    bg, hand = _thermal_scene(rng)
    current = m * bg + rng.normal(0, 1.0, bg.shape)
    current[hand] = 230.0  # the hot hand
    current = np.clip(np.rint(current), 0, 255).astype(np.uint8)
    background = np.clip(np.rint(bg + rng.normal(0, 1.0, bg.shape)), 0, 255).astype(np.uint8)
    est = estimate_gain(background, current)
    print(f"true gain {m}, estimated {est:.4f} (error {abs(est - m) / m:.2%})")
    assert abs(est - m) / m < 0.01
    whole = estimate_gain(background, current, mask=np.ones(bg.shape, bool))
    assert abs(whole - m) / m > 0.02  # the hand biases a fit over the whole image: hence the border mask


def test_gain_fit_is_least_squares_through_the_origin():
    rng = np.random.default_rng(2)
    a = rng.uniform(10, 200, (50, 60))
    b = 0.9 * a + rng.normal(0, 2, a.shape)
    mask = border_mask(a.shape, 5)
    ref, *_ = np.linalg.lstsq(a[mask][:, None], b[mask], rcond=None)
    np.testing.assert_allclose(estimate_gain(a, b, border_width=5), ref[0], rtol=1e-12)
    assert mask.sum() == 50 * 60 - 40 * 50


def test_window_segmentation_recovers_the_hand_only_with_gain_compensation():
    rng = np.random.default_rng(5)
    h, w = 120, 160
    yy, xx = np.mgrid[0:h, 0:w]
    temp = 18.0 + 6.0 * xx / w + rng.normal(0, 0.1, (h, w))  # room, 18-24 C
    hand = ((yy - 60) / 30.0) ** 2 + ((xx - 80) / 25.0) ** 2 < 1
    current_temp = temp.copy()
    current_temp[hand] = 27.0 + rng.normal(0, 0.2, hand.sum())
    to_counts = lambda t: 2000.0 + 100.0 * t  # noqa: E731 - a linear sensor
    to_celsius = lambda c: (c - 2000.0) / 100.0  # noqa: E731
    gain = 0.9  # automatic gain control dimmed the frame when the hand came in
    frame = gain * to_counts(current_temp)
    plain = ThermalSilhouette(to_celsius=to_celsius)
    assert np.mean(plain.segment(frame)[hand]) < 0.01  # 27 C reads as 22.5 C
    agc = ThermalSilhouette(to_celsius=to_celsius, saturation=1e9).fit(to_counts(temp))
    np.testing.assert_allclose(agc.estimate_gain(frame), gain, rtol=1e-3)
    mask = agc.segment(frame)
    iou = np.sum(mask & hand) / np.sum(mask | hand)
    print(f"thermal window IoU with gain compensation: {iou:.4f}")
    assert iou > 0.98


def test_thermal_errors():
    with pytest.raises(SilhouetteError, match="lo < hi"):
        ThermalSilhouette(window=(28.0, 26.0))
    with pytest.raises(SilhouetteError, match="fit"):
        ThermalSilhouette().estimate_gain(np.zeros((4, 4)))
    with pytest.raises(SilhouetteError, match="usable"):
        estimate_gain(np.zeros((20, 20)), np.zeros((20, 20)))
    with pytest.raises(SilhouetteError, match="same shape"):
        estimate_gain(np.zeros((20, 20)), np.zeros((20, 21)))


# ---------------------------------------------------------------------- Planck model and the FLIR reader
CAL = PlanckCalibration(R1=15401.146, B=1406.3, F=1.0, O=-6063.0, R2=0.0111986, emissivity=0.95,
                        reflected_c=20.0, atmosphere_c=20.0, distance_m=1.0, humidity=0.5)


def test_planck_model_round_trip_and_reference():
    rng = np.random.default_rng(3)
    t = rng.uniform(-10, 120, 1000)
    np.testing.assert_allclose(CAL.counts_to_celsius(CAL.celsius_to_counts(t)), t, atol=1e-9)
    # no atmosphere (distance 0): the textbook emissivity correction
    bare = PlanckCalibration(R1=CAL.R1, B=CAL.B, F=CAL.F, O=CAL.O, R2=CAL.R2, emissivity=0.95, distance_m=0.0)
    assert bare.transmission() == pytest.approx(1.0, abs=1e-12)
    raw = rng.uniform(15000, 22000, 1000)
    refl = CAL.R1 / (CAL.R2 * (np.exp(CAL.B / (20.0 + 273.15)) - CAL.F)) - CAL.O
    obj = (raw - 0.05 * refl) / 0.95
    ref = CAL.B / np.log(CAL.R1 / (CAL.R2 * (obj + CAL.O)) + CAL.F) - 273.15
    np.testing.assert_allclose(bare.counts_to_celsius(raw), ref, rtol=0, atol=1e-9)
    assert 0.99 < CAL.transmission() < 1.0


def _fake_flir_jpeg(raw: np.ndarray, order: str, kind: str, model: str = "FLIR T0") -> bytes:
    """A minimal FLIR radiometric JPEG: a visible JPEG with the FFF block split over two APP1 segments."""
    h, w = raw.shape
    if kind == "PNG":
        blob = cv2.imencode(".png", raw.byteswap() if order == "<" else raw)[1].tobytes()
    else:
        blob = raw.astype(order + "u2").tobytes()
    raw_rec = struct.pack(order + "HHH", 2, w, h) + bytes(0x20 - 6) + blob
    cam = bytearray(0x400)
    struct.pack_into(order + "H", cam, 0, 2)
    fields = {0x20: CAL.emissivity, 0x24: CAL.distance_m, 0x28: CAL.reflected_c + 273.15,
              0x2C: CAL.atmosphere_c + 273.15, 0x30: CAL.window_c + 273.15, 0x34: CAL.window_transmission,
              0x3C: CAL.humidity, 0x58: CAL.R1, 0x5C: CAL.B, 0x60: CAL.F, 0x70: CAL.alpha1, 0x74: CAL.alpha2,
              0x78: CAL.beta1, 0x7C: CAL.beta2, 0x80: CAL.x, 0x30C: CAL.R2}
    for off, val in fields.items():
        struct.pack_into(order + "f", cam, off, val)
    struct.pack_into(order + "i", cam, 0x308, int(CAL.O))
    cam[0xD4 : 0xD4 + len(model)] = model.encode()
    records = [(1, bytes(raw_rec)), (0x20, bytes(cam))]
    n_dir = 3  # one empty entry, as cameras leave
    offset = 0x40 + 32 * n_dir
    header = b"FFF\x00" + bytes(16) + struct.pack(">IIII", 100, 0x40, n_dir, 3) + bytes(0x40 - 0x24)
    directory, body = b"", b""
    for rtype, rec in records:
        directory += struct.pack(">HHIIII", rtype, 1, 100, 1, offset + len(body), len(rec)) + bytes(12)
        body += rec
    directory += bytes(32)
    fff = header + directory + body
    half = len(fff) // 2
    parts = [fff[:half], fff[half:]]
    app1 = b"".join(
        b"\xff\xe1" + struct.pack(">H", len(p) + 10) + b"FLIR\x00\x01" + bytes([i, len(parts) - 1]) + p
        for i, p in enumerate(parts)
    )
    visible = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))[1].tobytes()
    return visible[:2] + app1 + visible[2:]


@pytest.mark.parametrize("order, kind", [("<", "PNG"), (">", "PNG"), ("<", "RAW")])
def test_flir_reader_decodes_raw_counts_and_calibration(tmp_path, order, kind):
    rng = np.random.default_rng(8)
    raw = rng.integers(15000, 22000, (24, 32)).astype(np.uint16)
    path = tmp_path / "flir.jpg"
    path.write_bytes(_fake_flir_jpeg(raw, order, kind))
    img = read_flir_jpeg(path)
    np.testing.assert_array_equal(img.raw, raw)
    assert (img.raw_format, img.byte_order, img.camera_model) == (kind, order, "FLIR T0")
    got, want = img.calibration, CAL
    for name in ("R1", "B", "F", "O", "R2", "emissivity", "reflected_c", "humidity", "x"):
        assert getattr(got, name) == pytest.approx(getattr(want, name), rel=1e-6, abs=1e-4), name
    np.testing.assert_allclose(img.celsius(), CAL.counts_to_celsius(raw), atol=1e-3)


def test_flir_reader_rejects_other_files(tmp_path):
    plain = tmp_path / "plain.jpg"
    plain.write_bytes(cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))[1].tobytes())
    with pytest.raises(FlirFormatError, match="no FLIR APP1"):
        read_flir_jpeg(plain)
    png = tmp_path / "x.png"
    png.write_bytes(cv2.imencode(".png", np.zeros((8, 8), np.uint8))[1].tobytes())
    with pytest.raises(FlirFormatError, match="not a JPEG"):
        read_flir_jpeg(png)
    with pytest.raises(FlirFormatError, match="cannot read"):
        read_flir_jpeg(tmp_path / "missing.jpg")
    assert issubclass(FlirFormatError, ValueError)
