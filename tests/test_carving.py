"""Shape-from-silhouette: the carved hull of a sphere, the lattice, the rules, re-projection."""

from __future__ import annotations

import numpy as np
import pytest

from estimation.cameras import Camera, CameraRig, ring_rig
from estimation.carving import (
    CarvingError,
    EmptyHullError,
    VoxelCarver,
    component_sizes,
    largest_component,
    mask_iou,
    reproject,
)
from handkin.io import VoxelImage

CENTER = np.array([0.02, -0.01, 0.15])
RADIUS = 0.08
BOUNDS = [CENTER - 0.15, CENTER + 0.15]  # a 30 cm cube


def sphere_silhouette(cam: Camera, center=CENTER, radius=RADIUS) -> np.ndarray:
    """Exact silhouette: pixels whose centre's ray meets the sphere."""
    v, u = np.mgrid[0 : cam.height, 0 : cam.width]
    origins, dirs = cam.pixel_to_ray(np.column_stack([u.ravel(), v.ravel()]).astype(float))
    w = center - origins
    along = np.sum(w * dirs, axis=1)
    miss2 = np.sum(w * w, axis=1) - along**2
    return ((miss2 <= radius**2) & (along > 0)).reshape(cam.shape)


@pytest.fixture(scope="module")
def rig4():
    return ring_rig(CENTER, 1.0, n=4, width=320, height=240, fov_deg=50.0, elevation_deg=30.0)


@pytest.fixture(scope="module")
def masks4(rig4):
    return [sphere_silhouette(cam) for cam in rig4]


def _inside(points, radius):
    return np.linalg.norm(points - CENTER, axis=1) <= radius


def test_hull_of_a_sphere_contains_it_and_shrinks_as_cameras_are_added(rig4, masks4):
    vs = 0.006
    # a voxel centre deeper than ~1.5 pixels inside the sphere must survive every camera
    f = rig4[0].K[0, 0]
    margin = 1.5 * (1.0 + 0.15 * np.sqrt(3)) / f
    volumes = []
    for n in range(1, 5):
        carver = VoxelCarver(rig4[:n], BOUNDS, vs, min_views=1)
        vi = carver.carve(masks4[:n])
        lattice = carver.voxel_centres(np.arange(int(np.prod(carver.shape))))
        must = _inside(lattice, RADIUS - margin)
        kept = vi.grid.ravel()
        assert kept[must].all(), f"{n} cameras carved away {np.count_nonzero(must & ~kept)} voxels of the sphere"
        volumes.append(len(vi.points) * vs**3)
    sphere = 4.0 / 3.0 * np.pi * RADIUS**3
    print("hull / sphere volume with 1..4 cameras:", [round(v / sphere, 3) for v in volumes])
    assert all(a >= b for a, b in zip(volumes, volumes[1:], strict=False))
    assert volumes[0] > 2.0 * volumes[-1]
    assert 1.0 < volumes[-1] / sphere < 1.25


def test_many_views_carve_close_to_the_analytic_sphere_volume():
    # 14 cameras: two rings of six and two near the poles; the hull's volume tends to the sphere's
    cams = list(ring_rig(CENTER, 1.0, n=6, width=240, height=240, fov_deg=40.0, elevation_deg=35.0))
    cams += list(ring_rig(CENTER, 1.0, n=6, width=240, height=240, fov_deg=40.0, elevation_deg=-25.0,
                          azimuth0_deg=15.0))
    cams += list(ring_rig(CENTER, 1.0, n=2, width=240, height=240, fov_deg=40.0, elevation_deg=80.0))
    rig = CameraRig(tuple(cams))
    vs = 0.004
    carver = VoxelCarver(rig, BOUNDS, vs)
    vi = carver.carve([sphere_silhouette(cam) for cam in rig])
    ratio = len(vi.points) * vs**3 / (4.0 / 3.0 * np.pi * RADIUS**3)
    print(f"14-view hull / sphere volume: {ratio:.4f}")
    assert 0.98 < ratio < 1.06


def _reference_carve(carver, masks, rule="all", k=None):
    """Brute force: every lattice centre projected into every camera, the rule applied voxel by voxel."""
    centres = carver.voxel_centres(np.arange(int(np.prod(carver.shape))))
    votes, seen_by = np.zeros(len(centres), int), np.zeros(len(centres), int)
    outside = np.zeros(len(centres), bool)
    for cam, mask in zip(carver.rig, masks, strict=True):
        uv, seen = cam.project_visible(centres)
        u = np.floor(uv[seen, 0] + 0.5).astype(int)
        v = np.floor(uv[seen, 1] + 0.5).astype(int)
        inside = np.zeros(len(centres), bool)
        inside[seen] = mask[v, u]
        votes += inside
        seen_by += seen
        outside |= seen & ~inside
    keep = ~outside if rule == "all" else votes >= k
    return (keep & (seen_by >= carver.min_views)).reshape(carver.shape)


@pytest.mark.parametrize("radius", [0.04, 0.1])  # small silhouettes take the sparse path, large the dense one
@pytest.mark.parametrize("rule, k", [("all", None), ("k-of-n", 3)])
def test_carving_matches_a_brute_force_reference(rig4, radius, rule, k):
    rng = np.random.default_rng(21)
    masks = []
    for cam in rig4:  # a sphere's silhouette with blocky holes and specks
        noise = np.kron(rng.random((cam.height // 8, cam.width // 8)), np.ones((8, 8))) < 0.03
        masks.append(sphere_silhouette(cam, radius=radius) ^ noise)
    carver = VoxelCarver(rig4, BOUNDS, 0.008, rule=rule, k=k, min_views=3)
    got = carver.carve_grid(masks)
    assert got.sum() > 100
    np.testing.assert_array_equal(got, _reference_carve(carver, masks, rule, k))


def test_lattice_and_voxel_image_format(rig4, masks4):
    vs = 0.006
    carver = VoxelCarver(rig4, BOUNDS, vs)
    assert carver.shape == (50, 50, 50)
    np.testing.assert_allclose(carver.origin + vs * (np.array(carver.shape) - 1) / 2, CENTER, atol=1e-12)
    vi = carver.carve(masks4)
    assert isinstance(vi, VoxelImage)
    assert vi.points.dtype == np.float64 and vi.points.shape[1] == 3
    assert vi.grid.dtype == np.bool_ and vi.grid.shape == carver.shape
    assert vi.voxel_size == vs
    np.testing.assert_allclose(vi.points, vi.origin + vs * np.argwhere(vi.grid), atol=1e-12)
    assert len(vi.points) == np.count_nonzero(vi.grid)
    # uint8 masks, an (n, H, W) stack and bool masks carve the same hull
    same = carver.carve(np.stack(masks4).astype(np.uint8) * 255)
    np.testing.assert_array_equal(same.grid, vi.grid)


def test_k_of_n_tolerates_a_missing_silhouette(rig4, masks4):
    broken = [m.copy() for m in masks4]
    broken[3][:] = False
    strict = VoxelCarver(rig4, BOUNDS, 0.006)
    assert not strict.carve_grid(broken).any()
    with pytest.raises(EmptyHullError, match=r"cameras \[3\]") as err:
        strict.carve(broken)
    assert err.value.empty_masks == (3,)
    tolerant = VoxelCarver(rig4, BOUNDS, 0.006, rule="k-of-n", k=3).carve(broken)
    three = VoxelCarver(rig4[:3], BOUNDS, 0.006).carve(masks4[:3])
    np.testing.assert_array_equal(tolerant.grid, three.grid)


def test_min_views_and_cleanup(rig4, masks4):
    noisy = [m.copy() for m in masks4]
    for m in noisy:  # a speck of false foreground in each view, not consistent between views
        m[5:8, 5:8] = True
    vs = 0.006
    raw = VoxelCarver(rig4, BOUNDS, vs, min_views=1).carve(noisy)
    sizes = component_sizes(raw.grid)
    clean = VoxelCarver(rig4, BOUNDS, vs, cleanup="largest", opening=1).carve(noisy)
    assert len(component_sizes(clean.grid)) == 1
    assert np.count_nonzero(clean.grid) <= sizes[0]
    np.testing.assert_array_equal(largest_component(raw.grid).sum(), sizes[0])


def test_compiled_cleanup_keeps_what_ndimage_labels_largest(rig4, masks4):
    """The carver's compiled labelling against largest_component (scipy.ndimage.label, 26-connected): random
    sparse grids with several components, equal-size ties (the first in raster order wins in both), diagonal
    contacts, the grid's faces; and a carve with cleanup against the raw hull's largest component, to the bit."""
    from estimation._carving_kernels import largest_component_of

    rng = np.random.default_rng(11)
    for density in (0.02, 0.05, 0.08):
        grid = rng.random((13, 9, 17)) < density
        flat = np.flatnonzero(grid)
        keep = largest_component_of(flat, np.array(grid.shape, dtype=np.int64))
        ref = np.flatnonzero(largest_component(grid))
        assert 0 < ref.size < flat.size  # more than one component
        np.testing.assert_array_equal(flat[keep], ref)
    ties = np.zeros((6, 6, 6), dtype=bool)
    ties[0, 0, 0] = ties[1, 1, 1] = True  # corner contact: one component of 2 under 26-connectivity
    ties[4, 4, 4] = ties[5, 5, 5] = True  # another of 2, later in raster order
    flat = np.flatnonzero(ties)
    keep = largest_component_of(flat, np.array(ties.shape, dtype=np.int64))
    np.testing.assert_array_equal(flat[keep], np.flatnonzero(largest_component(ties)))
    assert keep.tolist() == [True, True, False, False]
    assert largest_component_of(np.zeros(0, dtype=np.int64), np.array([2, 2, 2])).size == 0
    noisy = [m.copy() for m in masks4]
    for m in noisy:
        m[5:8, 5:8] = True
    raw = VoxelCarver(rig4, BOUNDS, 0.006, min_views=1).carve_grid(noisy)
    clean = VoxelCarver(rig4, BOUNDS, 0.006, min_views=1, cleanup="largest").carve(noisy)
    np.testing.assert_array_equal(clean.grid, largest_component(raw))
    np.testing.assert_allclose(clean.points, clean.origin + 0.006 * np.argwhere(clean.grid), atol=1e-12)


@pytest.mark.parametrize("cleanup", [None, "largest"])
def test_compiled_carve_gives_the_array_form(rig4, cleanup):
    """carve()'s one compiled pass against carve_grid()'s gathers (and largest_component), to the bit: masks with
    specks and holes (several components), a camera whose silhouette is the whole image, voxels some camera does
    not see (min_views below the cameras), uint8 and float masks, an (n, H, W) stack and its planes."""
    rng = np.random.default_rng(31)
    masks = []
    for cam in rig4:
        noise = np.kron(rng.random((cam.height // 8, cam.width // 8)), np.ones((8, 8))) < 0.04
        small = sphere_silhouette(cam, center=CENTER + np.array([0.11, -0.11, 0.1]), radius=0.012)
        masks.append((sphere_silhouette(cam) | small) ^ noise)  # a second, small component
    whole = [masks[0], masks[1], np.ones_like(masks[2]), masks[3]]
    for min_views in (4, 2):
        carver = VoxelCarver(rig4, BOUNDS, 0.006, min_views=min_views, cleanup=cleanup)
        for case in (masks, whole, [m.astype(np.uint8) * 255 for m in masks], [m * 0.5 for m in masks]):
            want = carver.carve_grid(case)
            if cleanup:
                want = largest_component(want)
                assert np.count_nonzero(want) < np.count_nonzero(carver.carve_grid(case))  # specks were dropped
            got = carver.carve(case)
            np.testing.assert_array_equal(got.grid, want)
            np.testing.assert_array_equal(got.points, carver.voxel_centres(np.flatnonzero(want)))
        stack = np.stack(masks)
        for case in (stack, list(stack)):  # read in place, not copied
            inside = carver._inside(case)
            assert np.shares_memory(inside, stack)
            np.testing.assert_array_equal(carver.carve(case).grid, carver.carve(masks).grid)
    assert not np.shares_memory(carver._inside(list(stack)[::-1]), stack)  # planes out of order: copied
    with pytest.raises(CarvingError, match=r"masks\[1\] must be \(240, 320\)"):
        carver.carve([masks[0], masks[1][:10], masks[2], masks[3]])


def test_reprojection_agrees_with_the_silhouettes(rig4, masks4):
    vi = VoxelCarver(rig4, BOUNDS, 0.004).carve(masks4)
    ious = [mask_iou(reproject(vi, cam), m) for cam, m in zip(rig4, masks4, strict=True)]
    print("sphere hull re-projection IoU per camera:", [round(x, 3) for x in ious])
    assert min(ious) > 0.9


def test_reprojected_voxel_matches_its_analytic_footprint():
    # one 5 cm voxel seen face-on from 1 m: its front face spans f * s / (d - s / 2) pixels a side
    cam = Camera.looking_at([0, 0, 1.0], [0, 0, 0], width=200, height=200, fov_deg=40.0, up=(0, 1, 0))
    s = 0.05
    vi = VoxelImage(points=np.zeros((1, 3)), voxel_size=s)
    side = cam.K[0, 0] * s / (1.0 - s / 2)
    area = np.count_nonzero(reproject(vi, cam))
    assert abs(area - side**2) < 2 * side + 4  # within the pixels the edges run through


def test_mask_iou():
    a = np.zeros((4, 4), bool)
    b = a.copy()
    assert mask_iou(a, b) == 1.0
    a[:2] = True
    b[1:3] = True
    assert mask_iou(a, b) == pytest.approx(1 / 3)
    with pytest.raises(CarvingError):
        mask_iou(a, np.zeros((3, 3)))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"bounds": [[0, 0, 0], [0, 1, 1]]}, "max > min"),
        ({"voxel_size": 0.0}, "voxel_size"),
        ({"rule": "any"}, "rule"),
        ({"k": 2}, "only used"),
        ({"rule": "k-of-n", "k": 9}, "k must be"),
        ({"min_views": 0}, "min_views"),
        ({"cleanup": "biggest"}, "cleanup"),
    ],
)
def test_bad_carver_arguments(rig4, kwargs, match):
    args = dict(bounds=BOUNDS, voxel_size=0.01)
    args.update(kwargs)
    with pytest.raises(CarvingError, match=match):
        VoxelCarver(rig4, **args)


def test_bad_masks(rig4, masks4):
    carver = VoxelCarver(rig4, BOUNDS, 0.01)
    with pytest.raises(CarvingError, match="4"):
        carver.carve(masks4[:3])
    with pytest.raises(CarvingError, match=r"\(240, 320\)"):
        carver.carve([m[:-1] for m in masks4])
