"""Real footage: color silhouettes and shape-from-silhouette on the Utrecht 4-camera capture, thermal
silhouettes on FLIR radiometric JPEGs. The data live beside the repository in ``../shared/data`` and are
never copied into it; every test skips when they are absent. Run with ``pytest -s`` to see the figures."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from estimation.cameras import CameraRig
from estimation.carving import VoxelCarver, component_sizes, mask_iou, reproject
from estimation.silhouettes import HorprasertModel, Label, ThermalSilhouette, clean_mask, read_flir_jpeg

DATA = Path(__file__).parents[1].parent / "shared" / "data"
UU = DATA / "uu_4cam_person"
FLIR = DATA / "thermal_flir_people"

BACKGROUND_FRAMES = range(0, 128, 4)  # 32 of the background frames (some files decode fewer than 134)
FRAMES = (200, 300)  # frames of video.avi to segment and carve
# README: world = floor checkerboard, mm, -Z up; the person and chair sit near the origin
WORKSPACE = [[-2.0, -2.0, -2.0], [3.0, 3.0, 0.0]]  # metres
VOXEL = 0.03  # metres

needs_uu = pytest.mark.skipif(not UU.is_dir(), reason=f"Utrecht 4-camera data not found at {UU}")
needs_flir = pytest.mark.skipif(not FLIR.is_dir(), reason=f"FLIR radiometric JPEGs not found at {FLIR}")


def _read_frames(path: Path, wanted) -> dict[int, np.ndarray]:
    wanted = set(wanted)
    cap = cv2.VideoCapture(str(path))
    frames, i = {}, 0
    try:
        while i <= max(wanted):
            ok, frame = cap.read()
            if not ok:
                break
            if i in wanted:
                frames[i] = frame
            i += 1
    finally:
        cap.release()
    missing = wanted - set(frames)
    if missing:
        raise RuntimeError(f"{path}: could not decode frames {sorted(missing)}")
    return frames


@pytest.fixture(scope="module")
def uu():
    rig = CameraRig.load_folder(UU, width=644, height=486, scale=1e-3)
    views = []
    for cam in rig:
        bg = np.stack(list(_read_frames(UU / cam.name / "background.avi", BACKGROUND_FRAMES).values()))
        frames = _read_frames(UU / cam.name / "video.avi", FRAMES)
        # the two videos were encoded separately: their compression noise differs from the background's
        # spread, so the sigma floor is raised to 3 grey levels and the detection rate to 0.9999
        model = HorprasertModel(detection_rate=0.9999, min_std=3.0).fit(bg)
        views.append(dict(camera=cam, background=bg, frames=frames, model=model))
    return dict(rig=rig, views=views)


@needs_uu
def test_horprasert_beside_mog2_with_shadow_detection(uu):
    frame_no = FRAMES[0]
    print(f"\nHorprasert vs MOG2 (detectShadows), frame {frame_no}, {len(BACKGROUND_FRAMES)} background frames")
    for view in uu["views"]:
        frame = view["frames"][frame_no]
        labels = view["model"].classify(frame)
        mog = cv2.createBackgroundSubtractorMOG2(history=len(view["background"]), detectShadows=True)
        for bg in view["background"]:
            mog.apply(bg)
        mog_labels = mog.apply(frame, learningRate=0)  # 255 foreground, 127 shadow, 0 background
        h_fg, m_fg = labels == Label.FOREGROUND, mog_labels == 255
        h_sh, m_sh = labels == Label.SHADOW, mog_labels == 127
        agreement = float(np.mean(h_fg == m_fg))
        iou = mask_iou(h_fg, m_fg)
        mog_shadow_as = {lab.name: float(np.mean(labels[m_sh] == lab)) for lab in Label}
        print(
            f"  {view['camera'].name}: foreground agreement {agreement:.3f}, foreground IoU {iou:.3f}; "
            f"shadow pixels Horprasert {h_sh.mean():.3f} MOG2 {m_sh.mean():.3f}; MOG2's shadows labelled by "
            f"Horprasert: " + ", ".join(f"{k.lower()} {v:.3f}" for k, v in mog_shadow_as.items())
        )
        assert agreement > 0.9
        # the soft floor shadow under the chair is shadow, not foreground, for both methods
        assert mog_shadow_as["SHADOW"] > 0.6
        assert mog_shadow_as["FOREGROUND"] < 0.2
        # the person: what MOG2 calls foreground (minus its speckle) Horprasert mostly finds too
        m_person = clean_mask(m_fg)
        assert np.mean(h_fg[m_person]) > 0.8


def _object_iou(reprojection: np.ndarray, silhouette: np.ndarray) -> float:
    """IoU with the part of the silhouette the hull explains: its 8-connected blobs that the re-projection
    touches (a blob in one view only, such as a checkerboard leaning on a wall, is no part of the hull)."""
    n, labels = cv2.connectedComponents(silhouette.astype(np.uint8), connectivity=8)
    touched = np.unique(labels[reprojection & silhouette])
    return mask_iou(reprojection, np.isin(labels, touched[touched > 0]))


@needs_uu
def test_shape_from_silhouette_with_the_real_calibration(uu):
    rig = uu["rig"]
    carver = VoxelCarver(rig, WORKSPACE, VOXEL)  # a voxel must be inside all four silhouettes
    tidy = VoxelCarver(rig, WORKSPACE, VOXEL, cleanup="largest")
    print(f"\nshape-from-silhouette, {carver.shape} voxels of {VOXEL * 1000:.0f} mm, {carver.n_candidates} seen by all")
    for frame_no in FRAMES:
        masks = [clean_mask(v["model"].segment(v["frames"][frame_no])) for v in uu["views"]]
        hull = carver.carve(masks)
        sizes = component_sizes(hull.grid)
        dominant = sizes[0] / sizes.sum()
        person = tidy.carve(masks)
        lo, hi = person.points.min(axis=0) * 1000, person.points.max(axis=0) * 1000
        print(
            f"  frame {frame_no}: {len(hull.points)} voxels in {len(sizes)} components, the largest {dominant:.3f}; "
            f"extent x {lo[0]:.0f}..{hi[0]:.0f}, y {lo[1]:.0f}..{hi[1]:.0f}, z {lo[2]:.0f}..{hi[2]:.0f} mm"
        )
        assert dominant > 0.9
        # README's check (frame 200, 30 mm): x -50..700, y -560..580, z -1790..-20 mm, person plus chair
        np.testing.assert_allclose(lo, [-50, -560, -1790], atol=150)
        np.testing.assert_allclose(hi, [700, 580, -20], atol=150)
        for cam, mask in zip(rig, masks, strict=True):
            rp = reproject(person, cam)
            obj, whole = _object_iou(rp, mask), mask_iou(rp, mask)
            print(f"    {cam.name}: re-projection IoU {obj:.3f} with the person's silhouette, {whole:.3f} with all")
            assert obj >= 0.8


# ---------------------------------------------------------------------- thermal
SPOT_READOUTS = {  # the centre spot temperature burned into the camera's own rendering, degrees C
    "07_BillHotFlashThermography.jpg": 32.6,
    "25_Videocamera_Termica.jpg": 27.7,
}
PEOPLE_WINDOW = (29.0, 38.0)  # exposed skin reads 30-35 C here (emissivity 0.95-1, indoors)


@needs_flir
@pytest.mark.parametrize(
    "name, min_blobs, fraction",
    [
        ("07_BillHotFlashThermography.jpg", 1, (0.3, 0.7)),  # one face, close up
        ("09_Infrared_image_of_people_in_the_laboratory.jpg", 4, (0.02, 0.15)),  # four people
        ("25_Videocamera_Termica.jpg", 5, (0.05, 0.35)),  # a seated group
    ],
)
def test_people_by_a_temperature_window_on_raw_flir_counts(name, min_blobs, fraction):
    img = read_flir_jpeg(FLIR / name)
    cal = img.calibration
    silhouette = ThermalSilhouette(window=PEOPLE_WINDOW, to_celsius=cal.counts_to_celsius, compensate_gain=False)
    mask = silhouette.segment(img.raw)
    temp = img.celsius()
    h, w = temp.shape
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    blobs = np.sort(stats[1:, cv2.CC_STAT_AREA])[::-1]
    big = int(np.sum(blobs >= 200))
    skin = ThermalSilhouette(to_celsius=cal.counts_to_celsius, compensate_gain=False).segment(img.raw)  # 26-28 C
    rendered = cv2.cvtColor(cv2.imread(str(FLIR / name)), cv2.COLOR_BGR2GRAY)
    rendered = cv2.resize(rendered, (w, h), interpolation=cv2.INTER_AREA)
    print(
        f"\n{name}: {img.camera_model}, raw {w}x{h} uint16 ({img.raw_format}, '{img.byte_order}'), counts "
        f"{img.raw.min()}..{img.raw.max()}, E={cal.emissivity:.2f}, {temp.min():.1f}..{temp.max():.1f} C; "
        f"window {PEOPLE_WINDOW} C keeps {mask.mean():.3f} of the image in {big} blobs >= 200 px "
        f"(median {np.median(temp[mask]):.1f} C inside, {np.median(temp[~mask]):.1f} C outside); "
        f"the paper's 26-28 C keeps {skin.mean():.3f}"
    )
    assert img.raw.dtype == np.uint16
    assert fraction[0] < mask.mean() < fraction[1]
    assert big >= min_blobs
    # the camera's own false-colour rendering (iron palette: hot is bright) agrees with the silhouette
    assert rendered[mask].mean() > rendered[~mask].mean() + 50
    if name in SPOT_READOUTS:
        spot = float(np.median(temp[h // 2 - 1 : h // 2 + 1, w // 2 - 1 : w // 2 + 1]))
        print(f"  centre spot {spot:.2f} C, the camera's readout {SPOT_READOUTS[name]} C")
        assert abs(spot - SPOT_READOUTS[name]) < 1.0
