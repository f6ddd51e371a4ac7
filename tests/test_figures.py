"""estimation.figures: every figure rendered to PNG at the expected pixel size, curves that are the metrics'.

Figures are drawn at a small dpi to keep the file fast; a PNG of ``size`` inches at ``dpi`` must be
``size * dpi`` pixels (width, height).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

import handkin
from estimation.figures import (
    _voxel_faces,
    make_report_figures,
    plot_errors,
    plot_joint_angles,
    plot_model_over_voxels,
    plot_progression,
    plot_silhouettes,
    plot_surface_bends,
)
from estimation.metrics import evaluate
from handkin.io import PoseTrack, VoxelImage, write_sequence
from handkin.sequences import make_sequence
from handkin.voxelize import voxelize

ROOT = Path(__file__).resolve().parent.parent
DPI = 30.0
FRAMES = 8


@pytest.fixture(scope="module")
def hand() -> handkin.HandModel:
    return handkin.HandModel()


@pytest.fixture(scope="module")
def truth_qs(hand) -> np.ndarray:
    return make_sequence("wave", hand, FRAMES)


@pytest.fixture(scope="module")
def estimate_qs(hand, truth_qs) -> np.ndarray:
    rng = np.random.default_rng(7)
    return np.array([hand.integrate(q, np.r_[rng.normal(0.0, 0.002, 3), rng.normal(0.0, 0.03, hand.nv - 3)])
                     for q in truth_qs])


@pytest.fixture(scope="module")
def images(hand, truth_qs) -> list[VoxelImage]:
    return [voxelize(hand, q, 0.006) for q in truth_qs]


def _track(hand, qs) -> PoseTrack:
    frames = [hand.segment_frames(q) for q in qs]
    return PoseTrack(qs, hand.joint_names, hand.segment_names, np.array([p for p, _ in frames]),
                     np.array([r for _, r in frames]))


def _check_png(path: Path, size: tuple[float, float], dpi: float = DPI) -> None:
    assert path.is_file() and path.stat().st_size > 1000, f"{path} is missing or nearly empty"
    pixels = matplotlib.image.imread(path)
    assert pixels.shape[:2] == (round(size[1] * dpi), round(size[0] * dpi))
    assert np.ptp(pixels[..., :3]) > 0.5, "the image is blank"
    assert not list(path.parent.glob(".*.tmp")), "a temporary file was left behind"


# --------------------------------------------------------------------------------------------- fig. 3


def test_model_over_voxels_png(hand, truth_qs, images, tmp_path):
    path = tmp_path / "fig3.png"
    fig = plot_model_over_voxels(hand, truth_qs[4], images[4], path=path, dpi=DPI, size=(5.0, 4.0), title="t")
    _check_png(path, (5.0, 4.0))
    assert fig.get_size_inches().tolist() == [5.0, 4.0]
    ax = fig.axes[0]
    assert ax.name == "3d"
    # 15 joints: 14 with axes (two segments each), one ball; 16 triads of three axes
    widths = sorted(len(c.get_segments()) for c in ax.collections if hasattr(c, "get_segments"))
    assert 14 in widths and 16 in widths


def test_model_without_voxels_and_into_given_axes(hand, truth_qs, tmp_path):
    fig = plot_model_over_voxels(hand, truth_qs[0], dpi=DPI, size=(3.0, 3.0), legend=False)
    assert fig.axes[0].name == "3d"
    from matplotlib.figure import Figure

    host = Figure(figsize=(4.0, 2.0), dpi=DPI)
    ax = host.add_subplot(1, 2, 2, projection="3d")
    assert plot_model_over_voxels(hand, truth_qs[0], ax=ax, path=tmp_path / "in_ax.png") is host
    _check_png(tmp_path / "in_ax.png", (4.0, 2.0))
    with pytest.raises(TypeError, match="3D axes"):
        plot_model_over_voxels(hand, truth_qs[0], ax=host.add_subplot(1, 2, 1))
    with pytest.raises(TypeError, match="VoxelImage"):
        plot_model_over_voxels(hand, truth_qs[0], voxels=np.zeros((3, 3)))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        plot_model_over_voxels(hand, truth_qs[0], path=tmp_path / "missing" / "x.png", dpi=DPI, size=(2, 2))


def test_voxel_faces_are_the_boundary_and_coarsen():
    one = VoxelImage(np.zeros((1, 3)), 0.01)
    faces, cube, k = _voxel_faces(one, 10)
    assert faces.shape == (6, 4, 3) and k == 1 and cube == 0.01
    np.testing.assert_allclose(np.abs(faces).max(), 0.005)
    two = VoxelImage(np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]]), 0.01)
    assert _voxel_faces(two, 10)[0].shape == (10, 4, 3)  # the shared face is hidden
    block = np.stack(np.meshgrid(*[np.arange(6)] * 3, indexing="ij"), -1).reshape(-1, 3) * 0.002
    faces, cube, k = _voxel_faces(VoxelImage(block, 0.002), 30)  # 216 voxels -> 27 cubes of 2 x 2 x 2
    assert k == 2 and cube == pytest.approx(0.004)
    assert faces.shape == (6 * 9, 4, 3)  # the surface of a 3 x 3 x 3 block of cubes
    np.testing.assert_allclose(faces.min(axis=(0, 1)), -0.001)
    np.testing.assert_allclose(faces.max(axis=(0, 1)), 0.011)


def test_fine_voxel_images_are_drawn_coarser(hand, truth_qs, tmp_path):
    fine = voxelize(hand, truth_qs[4], 0.003)
    path = tmp_path / "fine.png"
    plot_model_over_voxels(hand, truth_qs[4], fine, path=path, dpi=DPI, size=(3.0, 3.0), max_voxels=500)
    _check_png(path, (3.0, 3.0))
    assert _voxel_faces(fine, 500)[2] >= 2


# --------------------------------------------------------------------------------------------- fig. 6


def test_progression_png(hand, truth_qs, images, tmp_path):
    path = tmp_path / "fig6.png"
    fig = plot_progression(hand, truth_qs, images, path=path, dpi=DPI, panel_size=(2.0, 2.5), title="wave")
    assert [ax.get_title() for ax in fig.axes] == [f"frame {t}" for t in (0, 1, 3, 4, 6, 7)]
    _check_png(path, (12.0, 2.5))
    fig = plot_progression(hand, _track(hand, truth_qs), frames=[2, 5], path=path, dpi=DPI,
                           panel_size=(2.0, 2.5))
    assert len(fig.axes) == 2
    _check_png(path, (4.0, 2.5))


def test_progression_bad_input(hand, truth_qs, images):
    with pytest.raises(IndexError, match="out of range"):
        plot_progression(hand, truth_qs, frames=[FRAMES])
    with pytest.raises(ValueError, match="voxel_images has 2 frames"):
        plot_progression(hand, truth_qs, images[:2])
    with pytest.raises(handkin.ConfigurationError):
        plot_progression(hand, truth_qs[:, :5])


# --------------------------------------------------------------------------------------------- fig. 7


def test_errors_png_and_curves(hand, truth_qs, estimate_qs, tmp_path):
    est, true = _track(hand, estimate_qs), _track(hand, truth_qs)
    accuracy = evaluate(est.positions, est.rotations, true.positions, true.rotations)
    path = tmp_path / "fig7.png"
    fig = plot_errors(accuracy, path=path, dpi=DPI, size=(6.0, 4.0))
    _check_png(path, (6.0, 4.0))
    translational, angular = fig.axes
    assert "[mm]" in translational.get_title(loc="left") and "geodesic" in angular.get_title(loc="left")
    for ax, curves in ((translational, accuracy.frame_distance_mm), (angular, accuracy.frame_geodesic_deg)):
        lines = {line.get_label().lower(): line.get_ydata() for line in ax.get_lines()}
        assert set(lines) == {"max", "mean", "min", "rms"}
        for name, values in lines.items():
            np.testing.assert_allclose(values, getattr(curves, name), rtol=0, atol=1e-12)
    assert np.all(accuracy.frame_distance_mm.max >= accuracy.frame_distance_mm.rms)
    with pytest.raises(TypeError, match="Accuracy"):
        plot_errors({"rms_deg": 1.0})


# --------------------------------------------------------------------------------------------- joint angles


def test_joint_angles_png(hand, truth_qs, estimate_qs, tmp_path):
    path = tmp_path / "angles.png"
    fig = plot_joint_angles(hand, _track(hand, estimate_qs), truth=truth_qs, path=path, dpi=DPI, size=(6.0, 6.0))
    _check_png(path, (6.0, 6.0))
    assert len(fig.axes) == 5
    lines = [line for ax in fig.axes for line in ax.get_lines()]
    assert len(lines) == 2 * len(hand.joint_names)
    assert sum(line.get_linestyle() == "--" for line in lines) == len(hand.joint_names)
    index_ax = fig.axes[1]
    pip = next(line for line in index_ax.get_lines() if line.get_label() == "pip flexion")
    np.testing.assert_allclose(pip.get_ydata(), np.degrees(estimate_qs[:, hand.joint_index("index_pip_flexion")]))
    with pytest.raises(ValueError, match="truth has 3 frames"):
        plot_joint_angles(hand, estimate_qs, truth=truth_qs[:3])


def test_silhouettes_png(tmp_path):
    from estimation.depth import SilhouetteAgreement

    def agreement(shift):
        yy, xx = np.mgrid[:60, :80]
        model, data = (xx > 20 + shift) & (xx < 50 + shift) & (yy > 10), (xx > 20) & (xx < 50) & (yy > 10)
        union = (model | data).sum()
        return SilhouetteAgreement((model & data).sum() / union, model & data, model & ~data, data & ~model)

    path = tmp_path / "silhouettes.png"
    fig = plot_silhouettes([agreement(0), agreement(5), agreement(10)], frames=[3, 4, 5], path=path, dpi=DPI,
                           panel=2.0)
    _check_png(path, (6.0, 2.5))
    titles = [ax.get_title() for ax in fig.axes if ax.get_title()]
    assert titles == ["frame 3: IoU 1.00", "frame 4: IoU 0.71", "frame 5: IoU 0.49"]  # 24/34, 19/39 columns
    with pytest.raises(ValueError, match="no silhouette"):
        plot_silhouettes([])
    with pytest.raises(ValueError, match="2 frame numbers for 3"):
        plot_silhouettes([agreement(0)] * 3, frames=[0, 1])


def test_surface_bends_png(tmp_path):
    seen = [{"index": 2.0, "ring": 20.0}, {"index": -3.0, "ring": float("nan")}]
    model = [{"index": -10.0, "ring": 25.0}, {"index": -12.0, "ring": 9.0}]
    path = tmp_path / "bends.png"
    fig = plot_surface_bends(seen, model, frames=[4, 5], fingers=("index", "ring"), path=path, dpi=DPI)
    _check_png(path, (5.6, 2.8))
    axes = [ax for ax in fig.axes if ax.get_title()]
    assert [ax.get_title() for ax in axes] == ["index", "ring"]
    lines = axes[1].get_lines()
    assert list(lines[0].get_xdata()) == [4, 5] and lines[0].get_ydata()[0] == 20.0  # seen, then the model's
    assert np.isnan(lines[0].get_ydata()[1]) and list(lines[1].get_ydata()) == [25.0, 9.0]
    with pytest.raises(ValueError, match="as many model bends"):
        plot_surface_bends(seen, model[:1])
    with pytest.raises(ValueError, match="3 frame numbers for 2"):
        plot_surface_bends(seen, model, frames=[0, 1, 2], fingers=("index",))
    with pytest.raises(ValueError, match="no bend of the middle"):
        plot_surface_bends(seen, model, fingers=("middle",))


# --------------------------------------------------------------------------------------------- report


def test_make_report_figures(hand, truth_qs, estimate_qs, images, tmp_path):
    sequence = write_sequence(tmp_path / "seq", images, {"name": "wave", "voxel_size": 0.006, "hand_scale": 1.0,
                                                         "source": "test"})
    out = tmp_path / "report" / "figures"
    paths = make_report_figures(hand, _track(hand, estimate_qs), out, truth=_track(hand, truth_qs),
                                sequence=sequence, dpi=DPI)
    assert set(paths) == {"fig3", "fig6_progression", "fig7_errors", "joint_angles"}
    assert {p.name for p in paths.values()} == {"fig3.png", "fig6_progression.png", "fig7_errors.png",
                                                "joint_angles.png"}
    _check_png(paths["fig3"], (6.0, 6.0))
    _check_png(paths["fig6_progression"], (18.0, 3.2))
    _check_png(paths["fig7_errors"], (8.0, 6.0))
    _check_png(paths["joint_angles"], (9.0, 9.0))


def test_unseen_segments_are_drawn_in_red(hand, truth_qs, images, tmp_path):
    """Segments no data back (a depth track's ``extras["support"]``) are marked: red ellipsoids and centroids, and
    a legend entry; make_report_figures takes them from the track."""
    from matplotlib.colors import to_rgba

    def red_surfaces(fig):
        return sum(1 for c in fig.axes[0].collections if hasattr(c, "get_facecolor") and len(c.get_facecolor())
                   and np.allclose(c.get_facecolor()[0][:3], to_rgba((0.85, 0.15, 0.1))[:3]))

    plain = plot_model_over_voxels(hand, truth_qs[4], images[4], dpi=DPI)
    marked = plot_model_over_voxels(hand, truth_qs[4], images[4], dpi=DPI,
                                    unseen=["thumb_distal", "index_distal"])
    assert red_surfaces(plain) == 0 and red_surfaces(marked) >= 3  # two ellipsoids and the centroids' crosses
    assert "no data behind it" in [t.get_text() for t in marked.axes[0].get_legend().get_texts()]
    with pytest.raises(handkin.UnknownJointError):
        plot_model_over_voxels(hand, truth_qs[4], unseen=["sixth_finger"])
    track = _track(hand, truth_qs[:3])
    support = np.full((3, 16), 100)
    support[1, hand.segment_index("ring_distal")] = 3
    support[2] = 0  # a frame without a hand: nothing was fitted there, nothing is called unseen
    object.__setattr__(track, "extras", {"support": support})
    from estimation.figures import _unseen

    assert _unseen(hand, track, 3) == [[], ["ring_distal"], []]  # what make_report_figures marks, frame by frame
    assert _unseen(hand, truth_qs[:3], 3) == [[], [], []]  # bare poses carry no support
    paths = make_report_figures(hand, track, tmp_path, dpi=DPI, every_frame=True)
    assert {"frame_0000", "frame_0001", "frame_0002"} <= set(paths)
    assert paths["frame_0001"].stat().st_size > 0


def test_make_report_figures_without_truth(hand, estimate_qs, tmp_path):
    paths = make_report_figures(hand, estimate_qs, tmp_path, dpi=DPI, frame=1)
    assert set(paths) == {"fig3", "fig6_progression", "joint_angles"}
    assert all(p.stat().st_size > 0 for p in paths.values())
    with pytest.raises(ValueError, match="truth has 2 frames"):
        make_report_figures(hand, estimate_qs, tmp_path, truth=estimate_qs[:2], dpi=DPI)
    with pytest.raises(ValueError, match="voxel sequence has 1 frames"):
        make_report_figures(hand, estimate_qs, tmp_path, sequence=[None], dpi=DPI)


def test_import_has_no_matplotlib_side_effects():
    code = ("import sys; import estimation.figures; "
            "print(any(m == 'matplotlib' or m.startswith('matplotlib.') for m in sys.modules))")
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "False"
