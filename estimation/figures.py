"""The paper's figures of a pose sequence, drawn headless with Matplotlib (Agg).

* :func:`plot_model_over_voxels` -- fig. 3: the hand model at one pose over its voxel image: an RGB triad of
  each component's frame axes (x red, y green, z blue) at its centroid, the joint axes ``q_ij`` (fixed in the
  parent segment, purple) and ``q_ji`` (fixed in the child, orange) through each joint centre, which coincide at
  a valid revolute joint and are at right angles at a Hardy-Spicer knuckle (the thumb's ball joint has none:
  a dot), the skeleton between the joint centres, each Gaussian component as a faint ellipsoid at two standard
  deviations, and the voxels as transparent cubes.
* :func:`plot_progression` -- fig. 6: a strip of panels of the same drawing at frames evenly spaced in time.
* :func:`plot_errors` -- fig. 7: maximum, mean, minimum and RMS over the components of (a) the translational
  error (centroid distance, mm) and (b) the angular error (geodesic angle between estimated and true component
  frames, degrees) per frame, from :class:`estimation.metrics.Accuracy`.
* :func:`plot_joint_angles` -- the joint angles over frames, degrees, one panel per digit; estimate solid,
  truth dashed.
* :func:`make_report_figures` -- all of them into a folder, as ``handpose plot`` and the demo's report write them.

Every function returns the :class:`matplotlib.figure.Figure` and, given ``path``, writes it as PNG atomically
(a temporary file in the same folder, then ``os.replace``); the PNG is ``size`` inches times ``dpi`` pixels. No
``pyplot`` is used and importing this module imports no Matplotlib: figures are built on
:class:`~matplotlib.figure.Figure` with the Agg canvas, so there is no global backend state. Lengths are drawn
in millimetres.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from handkin import HandModel, JointType
from handkin.dimensions import FINGERS
from handkin.io import PoseTrack, VoxelImage, atomic_write
from handkin.voxelize import unique_keys

from .export import _configurations
from .metrics import Accuracy, evaluate

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "CAMERA_VIEW",
    "make_report_figures",
    "plot_errors",
    "plot_joint_angles",
    "plot_model_over_voxels",
    "plot_progression",
    "plot_silhouettes",
    "plot_surface_bends",
]

logger = logging.getLogger(__name__)

_MM = 1e3  # drawing units per metre
_DIGITS = ("thumb", "index", "middle", "ring", "little")
_TRIAD_COLOURS = ("#d62728", "#2ca02c", "#1f77b4")  # x, y, z
_PARENT_AXIS_COLOUR = "#7b2cbf"  # q_ij, fixed in the parent segment
_CHILD_AXIS_COLOUR = "#ff8c00"  # q_ji, fixed in the child segment
_SKIN = (0.85, 0.65, 0.55)
_UNSEEN = (0.85, 0.15, 0.1)  # a segment no data back (estimation.depth.segment_support)
_VOXEL_FACE = (0.35, 0.55, 0.85, 0.10)
_VOXEL_EDGE = (0.20, 0.35, 0.60, 0.35)
_DEFAULT_VIEW = (28.0, -62.0)
#: (elevation, azimuth) that looks at camera-frame data (x right, y down, z away) from just above the camera, as
#: the depth camera saw it; for poses and voxels from :mod:`estimation.depth`.
CAMERA_VIEW = (-70.0, -90.0)


# --------------------------------------------------------------------------------------------- plumbing


def _new_figure(size: tuple[float, float], dpi: float) -> Figure:
    """A Figure on the Agg canvas (no pyplot, no global state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    size = (float(size[0]), float(size[1]))
    if not all(math.isfinite(v) and v > 0 for v in size) or not (math.isfinite(dpi) and dpi > 0):
        raise ValueError(f"size must be two positive inches and dpi a positive number, got {size}, {dpi}")
    fig = Figure(figsize=size, dpi=float(dpi))
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: str | os.PathLike | None) -> None:
    """Write ``fig`` as PNG at its own size and dpi, atomically; nothing when ``path`` is None."""
    if path is None:
        return
    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"{path}: folder {str(path.parent)!r} does not exist")
    if fig.canvas is None or not hasattr(fig.canvas, "print_png"):
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        FigureCanvasAgg(fig)
    atomic_write(path, lambda stream: fig.savefig(stream, format="png", dpi=fig.dpi))
    logger.debug("wrote %s", path)


def _add_3d(fig: Figure, *args) -> Axes:
    import mpl_toolkits.mplot3d  # noqa: F401  (registers the "3d" projection)

    return fig.add_subplot(*args, projection="3d")


def _voxels_of(voxels: Any) -> VoxelImage | None:
    if voxels is None or isinstance(voxels, VoxelImage):
        return voxels
    if hasattr(voxels, "points") and hasattr(voxels, "voxel_size"):
        return VoxelImage(np.asarray(voxels.points), float(voxels.voxel_size))
    raise TypeError(f"voxels must be a handkin.io.VoxelImage or None, got {type(voxels).__name__}")


# --------------------------------------------------------------------------------------------- fig. 3 parts


def _voxel_faces(image: VoxelImage, max_voxels: int) -> tuple[np.ndarray, float, int]:
    """The exposed faces of the voxels' cubes, (F, 4, 3) metres; coarsened to at most ``max_voxels`` cubes.

    Cubes are merged k x k x k on the voxel lattice (k the smallest integer that brings their number under
    ``max_voxels``), so a fine voxel image is drawn as a coarser one rather than with holes. Faces shared by two
    occupied cubes are left out: the transparent surface is the boundary of the voxel set.

    Returns
    -------
    faces : (F, 4, 3) float, metres
    cube_size : float, metres
    k : int
        The merge factor (1: every voxel drawn).
    """
    size = image.voxel_size
    base = image.points.min(axis=0)
    keys = np.rint((image.points - base) / size).astype(np.int64)
    k = 1
    while True:
        coarse = unique_keys(keys // k)
        if len(coarse) <= max_voxels:
            break
        k += 1
    centres = base + (coarse * k + (k - 1) / 2.0) * size
    cube = k * size
    grid = np.zeros(tuple(coarse.max(axis=0) + 3), dtype=bool)
    grid[tuple((coarse + 1).T)] = True
    corners = np.array([(-1, -1), (1, -1), (1, 1), (-1, 1)], dtype=float)
    faces = []
    eye = np.eye(3)
    for a in range(3):
        b, c = (a + 1) % 3, (a + 2) % 3
        for sign in (-1, 1):
            neighbour = coarse + 1 + sign * eye[a].astype(np.int64)
            exposed = ~grid[tuple(neighbour.T)]
            if not exposed.any():
                continue
            offsets = sign * eye[a] + corners[:, :1] * eye[b] + corners[:, 1:] * eye[c]  # (4, 3)
            faces.append(centres[exposed, None, :] + 0.5 * cube * offsets[None])
    return (np.concatenate(faces) if faces else np.empty((0, 4, 3))), cube, k


def _skeleton(hand: HandModel, placements: dict) -> list[np.ndarray]:
    """Polyline segments (2, 3) metres between joint centres (link origins) and to the fingertips."""
    segments = set(hand.segment_names)
    by_child = {j.child: j for j in hand.description.joints}
    lines = []
    for seg in hand.segment_names:
        if seg not in by_child:
            continue
        parent = by_child[seg].parent
        while parent not in segments:
            parent = by_child[parent].parent
        lines.append(np.array([placements[parent][0], placements[seg][0]]))
    return lines


def _draw_model(ax: Axes, hand: HandModel, q: np.ndarray, image: VoxelImage | None, *, max_voxels: int,
                ellipsoids: bool, scale: float = 1.0, unseen: Sequence[int] = ()) -> np.ndarray:
    """Draw fig. 3 into a 3D axes; returns the (M, 3) millimetre points that bound the drawing. The segments
    ``unseen`` get red ellipsoids and centroids."""
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

    ax.computed_zorder = False  # draw in this order: voxels, ellipsoids, skeleton, triads, joint axes
    mu, R = hand.segment_frames(q)
    placements = hand.link_placements(q)
    tips = hand.fingertips(q)
    bounds = [mu, tips, np.array([p for p, _ in placements.values()])]

    if image is not None:
        faces, cube, k = _voxel_faces(image, max_voxels)
        if k > 1:
            logger.debug("drawing %d voxels of %.1f mm as %.1f mm cubes", image.n_points, image.voxel_size * _MM,
                         cube * _MM)
        ax.add_collection3d(Poly3DCollection(faces * _MM, facecolors=[_VOXEL_FACE], edgecolors=[_VOXEL_EDGE],
                                             linewidths=0.3, zorder=1))
        bounds.append(image.points)

    if ellipsoids:
        u = np.linspace(0.0, 2.0 * np.pi, 16)
        v = np.linspace(0.0, np.pi, 9)
        sphere = np.stack([np.outer(np.cos(u), np.sin(v)), np.outer(np.sin(u), np.sin(v)),
                           np.outer(np.ones_like(u), np.cos(v))], axis=-1)  # (16, 9, 3)
        for s in range(len(mu)):
            radii = 2.0 * np.sqrt(hand.component_variances[s])
            surface = (mu[s] + np.einsum("ij,uvj->uvi", R[s], sphere * radii)) * _MM
            ax.plot_surface(surface[..., 0], surface[..., 1], surface[..., 2],
                            color=_UNSEEN if s in unseen else _SKIN, alpha=0.35 if s in unseen else 0.18,
                            linewidth=0, shade=False, zorder=2)

    skeleton = _skeleton(hand, placements)
    for seg, tip in zip(("thumb_distal", "index_distal", "middle_distal", "ring_distal", "little_distal"), tips,
                        strict=True):
        skeleton.append(np.array([placements[seg][0], tip]))
    ax.add_collection3d(Line3DCollection([s * _MM for s in skeleton], colors="0.15", linewidths=1.6 * scale,
                                         zorder=3))

    # Component triads: length a fraction of the component's half-length, 4-15 mm.
    triads = [[], [], []]
    for s in range(len(mu)):
        half = math.sqrt(3.0 * float(np.max(hand.component_variances[s])))
        length = min(max(0.7 * half, 0.006), 0.02)
        for axis in range(3):
            triads[axis].append(np.array([mu[s], mu[s] + length * R[s][:, axis]]) * _MM)
    for axis in range(3):
        ax.add_collection3d(Line3DCollection(triads[axis], colors=_TRIAD_COLOURS[axis], linewidths=2.0 * scale,
                                             zorder=4))
    ax.scatter(*(mu * _MM).T, s=6 * scale, color="k", depthshade=False, zorder=4)
    if len(unseen):
        ax.scatter(*(mu[list(unseen)] * _MM).T, s=40 * scale, color=_UNSEEN, marker="x", depthshade=False,
                   zorder=5)

    # Joint axes through the joint centres.
    parent_axes, child_axes, balls = [], [], []
    for spec in hand.joint_specs:
        i, j = spec.parent_index, spec.child_index
        centre = mu[i] + R[i] @ spec.a_ij
        if spec.type is JointType.BALL or spec.q_ij is None:
            balls.append(centre)
            continue
        half = 0.009
        a, b = R[i] @ spec.q_ij, R[j] @ spec.q_ji
        parent_axes.append(np.array([centre - half * a, centre + half * a]) * _MM)
        child_axes.append(np.array([centre - 0.8 * half * b, centre + 0.8 * half * b]) * _MM)
    ax.add_collection3d(Line3DCollection(parent_axes, colors=_PARENT_AXIS_COLOUR, linewidths=2.6 * scale,
                                         zorder=5))
    ax.add_collection3d(Line3DCollection(child_axes, colors=_CHILD_AXIS_COLOUR, linewidths=1.3 * scale, zorder=6))
    if balls:
        ax.scatter(*(np.array(balls) * _MM).T, s=22 * scale, color=_PARENT_AXIS_COLOUR, depthshade=False, zorder=6)
    return np.concatenate(bounds) * _MM


def _frame_axes(ax: Axes, points_mm: np.ndarray, *, view: tuple[float, float], labels: bool = True) -> None:
    """Limits around the points at one scale on all three axes (the box takes their proportions), a view."""
    lo, hi = points_mm.min(axis=0), points_mm.max(axis=0)
    ranges = 1.08 * (hi - lo)
    ranges = np.maximum(ranges, 0.35 * float(ranges.max()) + 1e-9)
    centre = (lo + hi) / 2.0
    ax.set_xlim(centre[0] - ranges[0] / 2, centre[0] + ranges[0] / 2)
    ax.set_ylim(centre[1] - ranges[1] / 2, centre[1] + ranges[1] / 2)
    ax.set_zlim(centre[2] - ranges[2] / 2, centre[2] + ranges[2] / 2)
    ax.set_box_aspect(tuple(float(r) for r in ranges), zoom=1.05)
    ax.view_init(elev=view[0], azim=view[1])
    if labels:
        ax.set_xlabel("x [mm]", fontsize=7, labelpad=-2)
        ax.set_ylabel("y [mm]", fontsize=7, labelpad=-2)
        ax.set_zlabel("z [mm]", fontsize=7, labelpad=-2)
        ax.tick_params(labelsize=6, pad=-1)
    else:
        ax.tick_params(labelsize=5, pad=-2)


def _legend_3d(ax: Axes, unseen: bool = False) -> None:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [Line2D([], [], color=c, lw=1.4, label=f"component {a}") for c, a in zip(_TRIAD_COLOURS, "xyz",
                                                                                        strict=True)]
    handles += [Line2D([], [], color=_PARENT_AXIS_COLOUR, lw=2.2, label="joint axis $q_{ij}$ (parent)"),
                Line2D([], [], color=_CHILD_AXIS_COLOUR, lw=1.2, label="joint axis $q_{ji}$ (child)"),
                Line2D([], [], color="0.15", lw=1.6, label="skeleton"),
                Patch(facecolor=_VOXEL_FACE, edgecolor=_VOXEL_EDGE, label="voxels")]
    if unseen:
        handles.append(Line2D([], [], color=_UNSEEN, marker="x", lw=0, label="no data behind it"))
    ax.legend(handles=handles, loc="upper left", fontsize=6, frameon=False)


# --------------------------------------------------------------------------------------------- figures


def plot_model_over_voxels(hand: HandModel, q, voxels: VoxelImage | None = None, *, ax: Axes | None = None,
                           path: str | os.PathLike | None = None, dpi: float = 100.0,
                           size: tuple[float, float] = (6.0, 6.0), title: str | None = None,
                           max_voxels: int = 4000, ellipsoids: bool = True,
                           view: tuple[float, float] = _DEFAULT_VIEW, legend: bool = True,
                           unseen: Sequence[str] = ()) -> Figure:
    """The paper's fig. 3: the hand model at pose q over a voxel image.

    Parameters
    ----------
    hand : HandModel
    q : (nq,) float
        The pose (Pinocchio order; metres, radians).
    voxels : VoxelImage, optional
        Drawn as transparent cubes (only the faces on the boundary of the voxel set).
    ax : 3D Axes, optional
        Draw into this axes (``projection="3d"``) of an existing figure; ``size`` and ``dpi`` are then ignored.
    path : path-like, optional
        Write the figure as PNG here, atomically; its folder must exist.
    dpi : float
        Pixels per inch of the new figure (and of the PNG).
    size : (float, float), inches
        Width and height of the new figure.
    title : str, optional
    max_voxels : int
        At most this many cubes are drawn; a larger image is drawn on a coarser lattice (k x k x k voxels a
        cube), which keeps rendering fast.
    ellipsoids : bool
        Draw each Gaussian component as a faint ellipsoid at two standard deviations.
    view : (elevation, azimuth), degrees
    legend : bool
    unseen : sequence of str
        Segments that no data back at this pose (:func:`estimation.depth.segment_support`), drawn in red.

    Returns
    -------
    matplotlib.figure.Figure

    Raises
    ------
    ConfigurationError
        q is malformed.
    TypeError
        ``voxels`` is not a VoxelImage.
    UnknownJointError
        ``unseen`` names a segment the hand does not have.
    """
    q = hand.validate(q)
    unseen_ids = [hand.segment_index(name) for name in unseen]
    image = _voxels_of(voxels)
    if int(max_voxels) < 1:
        raise ValueError(f"max_voxels must be a positive int, got {max_voxels!r}")
    if ax is None:
        fig = _new_figure(size, dpi)
        ax = _add_3d(fig)
        fig.subplots_adjust(left=0.0, right=0.93, bottom=0.02, top=0.97)
    else:
        if getattr(ax, "name", None) != "3d":
            raise TypeError("ax must be a 3D axes (projection='3d')")
        fig = ax.figure
    bounds = _draw_model(ax, hand, q, image, max_voxels=int(max_voxels), ellipsoids=ellipsoids, unseen=unseen_ids)
    _frame_axes(ax, bounds, view=view)
    if legend:
        _legend_3d(ax, unseen=bool(unseen_ids))
    if title is not None:
        ax.set_title(title, fontsize=9)
    _save(fig, path)
    return fig


def _frame_indices(frames: Sequence[int] | None, count: int, panels: int) -> list[int]:
    if frames is None:
        n = max(1, min(int(panels), count))
        return sorted({int(round(v)) for v in np.linspace(0, count - 1, n)})
    out = []
    for f in frames:
        if isinstance(f, (bool, np.bool_)) or not isinstance(f, (int, np.integer)):
            raise TypeError(f"frames must be ints, got {type(f).__name__}")
        if not 0 <= int(f) < count:
            raise IndexError(f"frame {f} out of range for {count} frames")
        out.append(int(f))
    if not out:
        raise ValueError("frames must name at least one frame")
    return out


def plot_progression(hand: HandModel, qs, voxel_images=None, frames: Sequence[int] | None = None, *,
                     path: str | os.PathLike | None = None, panels: int = 6, dpi: float = 100.0,
                     panel_size: tuple[float, float] = (3.0, 3.2), title: str | None = None,
                     max_voxels: int = 2500, view: tuple[float, float] = _DEFAULT_VIEW) -> Figure:
    """The paper's fig. 6: a strip of panels showing the pose estimate at several frames of a sequence.

    Parameters
    ----------
    hand : HandModel
    qs : PoseTrack or (T, nq) float
    voxel_images : indexable of VoxelImage, optional
        ``voxel_images[t]`` the voxel image of frame t: a list, or a :class:`handkin.io.Sequence`.
    frames : sequence of int, optional
        The frames to draw, one panel each; default ``panels`` frames evenly spaced from first to last.
    path : path-like, optional
        Write the PNG here, atomically.
    panels : int
        Number of panels when ``frames`` is not given.
    dpi : float
    panel_size : (float, float), inches
        Of one panel; the figure is ``(N * width, height)``.
    title : str, optional
        A title over the strip.
    max_voxels : int
        Per panel, as in :func:`plot_model_over_voxels`.
    view : (elevation, azimuth), degrees

    Returns
    -------
    matplotlib.figure.Figure

    Raises
    ------
    ConfigurationError
        A configuration is malformed.
    IndexError, TypeError, ValueError
        A frame is out of range or not an int; ``voxel_images`` is shorter than the sequence.
    """
    qs = _configurations(hand, qs)
    chosen = _frame_indices(frames, len(qs), panels)
    if voxel_images is not None and len(voxel_images) < len(qs):
        raise ValueError(f"voxel_images has {len(voxel_images)} frames but qs has {len(qs)}")
    fig = _new_figure((panel_size[0] * len(chosen), panel_size[1]), dpi)
    fig.subplots_adjust(left=0.0, right=1.0, bottom=0.02, top=0.86 if title else 0.92, wspace=0.0)
    axes, bounds = [], []
    for k, t in enumerate(chosen):
        ax = _add_3d(fig, 1, len(chosen), k + 1)
        image = None if voxel_images is None else _voxels_of(voxel_images[t])
        bounds.append(_draw_model(ax, hand, qs[t], image, max_voxels=int(max_voxels), ellipsoids=True, scale=0.7))
        ax.set_title(f"frame {t}", fontsize=8, pad=0)
        axes.append(ax)
    everything = np.concatenate(bounds)  # one scale for all panels
    for ax in axes:
        _frame_axes(ax, everything, view=view, labels=False)
    if title is not None:
        fig.suptitle(title, fontsize=10)
    _save(fig, path)
    return fig


def plot_errors(accuracy: Accuracy, *, path: str | os.PathLike | None = None, dpi: float = 100.0,
                size: tuple[float, float] = (8.0, 6.0), title: str | None = None) -> Figure:
    """The paper's fig. 7: max, mean, min and RMS over components of the per-frame errors.

    Panel (a) is the translational error, the distance between estimated and true component centroids (mm);
    panel (b) the angular error, the geodesic angle between estimated and true component frames (degrees), which
    unlike per-Euler-angle errors has no gimbal-lock artefacts. Lost frames
    (:attr:`Accuracy.lost`) are shaded.

    Parameters
    ----------
    accuracy : Accuracy
        From :func:`estimation.metrics.evaluate` or :func:`~estimation.metrics.evaluate_tracks`.
    path : path-like, optional
    dpi : float
    size : (float, float), inches
    title : str, optional

    Returns
    -------
    matplotlib.figure.Figure

    Raises
    ------
    TypeError
        ``accuracy`` is not an Accuracy.
    """
    if not isinstance(accuracy, Accuracy):
        raise TypeError(f"accuracy must be an estimation.metrics.Accuracy, got {type(accuracy).__name__}")
    fig = _new_figure(size, dpi)
    axes = fig.subplots(2, 1, sharex=True)
    frames = np.arange(accuracy.frames)
    panels = (
        (axes[0], accuracy.frame_distance_mm, "(a) translational error: centroid distance [mm]", "error [mm]"),
        (axes[1], accuracy.frame_geodesic_deg, "(b) angular error: geodesic angle between frames [deg]",
         "error [deg]"),
    )
    styles = (("max", "#d62728", "-"), ("rms", "#9467bd", "--"), ("mean", "#1f77b4", "-"), ("min", "#2ca02c", "-"))
    for ax, curves, heading, ylabel in panels:
        for name, colour, line in styles:
            values = getattr(curves, name)
            ax.plot(frames, values, line, color=colour, lw=1.2, label=f"{name.upper() if name == 'rms' else name}")
        for t in np.flatnonzero(accuracy.lost):
            ax.axvspan(t - 0.5, t + 0.5, color="0.85", lw=0, zorder=0)
        ax.set_title(heading, fontsize=9, loc="left")
        ax.set_ylabel(ylabel, fontsize=8)
        ax.set_ylim(bottom=0.0)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=7, ncols=4, loc="upper right", frameon=False)
    axes[1].set_xlabel("frame", fontsize=8)
    axes[1].set_xlim(-0.5, max(accuracy.frames - 0.5, 0.5))
    summary = (f"RMS {accuracy.rms_distance_mm:.2f} mm, {accuracy.rms_geodesic_deg:.2f} deg (geodesic) over "
               f"{accuracy.frames} frames; {accuracy.lost_frames} lost")
    fig.suptitle(title if title is not None else summary, fontsize=9)
    fig.subplots_adjust(left=0.09, right=0.98, top=0.9, bottom=0.08, hspace=0.3)
    _save(fig, path)
    return fig


def _digit_joints(hand: HandModel) -> dict[str, list[str]]:
    """URDF joint names by digit, proximal first (URDF file order)."""
    out: dict[str, list[str]] = {d: [] for d in _DIGITS}
    for joint in hand.description.joints:
        digit = joint.name.split("_", 1)[0]
        out.setdefault(digit, []).append(joint.name)
    return {d: names for d, names in out.items() if names}


def plot_joint_angles(hand: HandModel, track, *, truth=None, path: str | os.PathLike | None = None,
                      dpi: float = 100.0, size: tuple[float, float] = (9.0, 9.0), title: str | None = None) -> Figure:
    """The 21 joint angles over frames, degrees: one panel per digit, estimate solid and truth dashed.

    Parameters
    ----------
    hand : HandModel
    track : PoseTrack or (T, nq) float
        The estimate.
    truth : PoseTrack or (T, nq) float, optional
        Ground truth with the same number of frames.
    path : path-like, optional
    dpi : float
    size : (float, float), inches
    title : str, optional

    Returns
    -------
    matplotlib.figure.Figure

    Raises
    ------
    ConfigurationError
        A configuration is malformed.
    ValueError
        ``truth`` has a different number of frames.
    """
    qs = _configurations(hand, track)
    true_qs = None if truth is None else _configurations(hand, truth)
    if true_qs is not None and len(true_qs) != len(qs):
        raise ValueError(f"truth has {len(true_qs)} frames but track has {len(qs)}")
    groups = _digit_joints(hand)
    fig = _new_figure(size, dpi)
    axes = fig.subplots(len(groups), 1, sharex=True, squeeze=False)[:, 0]
    frames = np.arange(len(qs))
    colours = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#8c564b")
    for ax, (digit, names) in zip(axes, groups.items(), strict=True):
        for name, colour in zip(names, colours * 2, strict=False):
            k = hand.joint_index(name)
            label = name[len(digit) + 1:].replace("_", " ")
            ax.plot(frames, np.degrees(qs[:, k]), "-", color=colour, lw=1.2, label=label)
            if true_qs is not None:
                ax.plot(frames, np.degrees(true_qs[:, k]), "--", color=colour, lw=1.0, alpha=0.8)
        ax.set_ylabel(f"{digit} [deg]", fontsize=8)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=6, loc="center left", bbox_to_anchor=(1.0, 0.5), frameon=False)
    axes[-1].set_xlabel("frame", fontsize=8)
    heading = "joint angles: estimate (solid)" + (", truth (dashed)" if true_qs is not None else "")
    fig.suptitle(title if title is not None else heading, fontsize=9)
    fig.subplots_adjust(left=0.08, right=0.84, top=0.94, bottom=0.06, hspace=0.15)
    _save(fig, path)
    return fig


def plot_silhouettes(agreements, *, frames: Sequence[int] | None = None, path: str | os.PathLike | None = None,
                     dpi: float = 100.0, panel: float = 2.6) -> Figure:
    """The model's image over the hand's pixels, one panel a frame (:func:`estimation.depth.silhouette_agreement`):
    grey where both are, blue where only the model is, red where only the hand is; the IoU in each title.

    Parameters
    ----------
    agreements : sequence of SilhouetteAgreement
    frames : sequence of int, optional
        Frame numbers for the titles (default 0, 1, ...).
    path : path-like, optional
    dpi : float
    panel : float, inches
        Width and height of one panel.

    Returns
    -------
    matplotlib.figure.Figure
    """
    agreements = list(agreements)
    if not agreements:
        raise ValueError("no silhouette agreements to draw")
    frames = list(range(len(agreements))) if frames is None else list(frames)
    if len(frames) != len(agreements):
        raise ValueError(f"{len(frames)} frame numbers for {len(agreements)} agreements")
    cols = min(4, len(agreements))
    rows = -(-len(agreements) // cols)
    height = panel * rows + 0.5
    fig = _new_figure((panel * cols, height), dpi)
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax in axes:
        ax.set_axis_off()
    for ax, k, a in zip(axes, frames, agreements, strict=False):
        ys, xs = np.nonzero(a.overlap | a.model_only | a.data_only)
        if len(ys) == 0:
            ax.set_title(f"frame {k}: nothing", fontsize=8)
            continue
        window = (slice(max(ys.min() - 4, 0), ys.max() + 5), slice(max(xs.min() - 4, 0), xs.max() + 5))
        rgb = np.ones(a.overlap[window].shape + (3,))
        rgb[a.overlap[window]] = (0.72, 0.72, 0.72)
        rgb[a.model_only[window]] = (0.20, 0.45, 0.90)
        rgb[a.data_only[window]] = (0.90, 0.15, 0.15)
        ax.imshow(rgb, interpolation="nearest")
        ax.set_title(f"frame {k}: IoU {a.iou:.2f}", fontsize=8)
    fig.suptitle("the model's image (blue) over the hand's pixels (red), both grey", fontsize=9,
                 y=1.0 - 0.1 / height, va="top")
    fig.subplots_adjust(left=0.01, right=0.99, top=1.0 - 0.5 / height, bottom=0.01, wspace=0.05, hspace=0.2)
    _save(fig, path)
    return fig


def plot_surface_bends(seen, model, *, frames: Sequence[int] | None = None,
                       fingers: Sequence[str] = FINGERS,
                       path: str | os.PathLike | None = None, dpi: float = 100.0) -> Figure:
    """Each finger's seen surface bend at the PIP over the frames against the model's at the fit
    (:func:`estimation.depth.surface_bends`, :func:`~estimation.depth.model_surface_bends`), one panel a finger.

    Parameters
    ----------
    seen, model : sequence of dict
        Per frame, finger -> bend in degrees (NaN where the measure has too few points).
    frames : sequence of int, optional
        Frame numbers (default 0, 1, ...).
    fingers : sequence of str
    path : path-like, optional
    dpi : float

    Returns
    -------
    matplotlib.figure.Figure
    """
    seen, model = list(seen), list(model)
    if not seen or len(seen) != len(model):
        raise ValueError(f"need as many model bends as seen ones, at least one: got {len(seen)} and {len(model)}")
    frames = list(range(len(seen))) if frames is None else list(frames)
    if len(frames) != len(seen):
        raise ValueError(f"{len(frames)} frame numbers for {len(seen)} frames of bends")
    fig = _new_figure((2.6 * len(fingers) + 0.4, 2.8), dpi)
    axes = fig.subplots(1, len(fingers), sharey=True, squeeze=False).ravel()
    for ax, finger in zip(axes, fingers, strict=True):
        try:
            a = np.array([[b[finger] for b in seen], [b[finger] for b in model]], dtype=float)
        except KeyError:
            raise ValueError(f"no bend of the {finger} finger in every frame") from None
        ax.axhspan(-18.0, 18.0, color="0.92", zorder=0)  # a PIP within 15 deg of straight (bend about 1.2 x PIP)
        ax.plot(frames, a[0], "o-", color="#d62728", ms=3, lw=1, label="seen surface")
        ax.plot(frames, a[1], "s--", color="#1f77b4", ms=3, lw=1, label="model at the fit")
        ax.axhline(0.0, color="0.6", lw=0.6)
        ax.set_title(finger, fontsize=9)
        ax.set_xlabel("frame", fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0].set_ylabel("bend at the PIP, deg", fontsize=8)
    axes[0].legend(fontsize=7, loc="best")
    fig.suptitle("how far each finger's surface bends at the PIP (about 1.2 x the PIP flexion)", fontsize=9)
    fig.subplots_adjust(left=0.07, right=0.99, top=0.82, bottom=0.17, wspace=0.08)
    _save(fig, path)
    return fig


def _component_frames(hand: HandModel, track, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, 16, 3) centroids and (T, 16, 3, 3) frames in the hand's segment order."""
    if isinstance(track, PoseTrack) and set(track.segment_names) == set(hand.segment_names):
        order = [track.segment_names.index(n) for n in hand.segment_names]
        return track.positions[:, order], track.rotations[:, order]
    frames = [hand.segment_frames(q) for q in qs]
    return np.array([p for p, _ in frames]), np.array([r for _, r in frames])


def _unseen(hand: HandModel, track, frames: int) -> list[list[str]]:
    """Per frame, the segments a depth track's ``extras["support"]`` has below
    :data:`estimation.depth.MIN_SUPPORT` (none without it, or in a frame without a hand, where all are 0)."""
    from .depth import unseen_segments

    support = getattr(track, "extras", {}).get("support")
    if support is None or np.shape(support) != (frames, len(hand.segment_names)):
        return [[] for _ in range(frames)]
    return unseen_segments(hand, support)


def make_report_figures(hand: HandModel, track, out_dir: str | os.PathLike, *, truth=None, sequence=None,
                        frame: int | None = None, dpi: float = 100.0, every_frame: bool = False,
                        view: tuple[float, float] | None = None) -> dict[str, Path]:
    """Write the report's figures of a pose sequence into a folder (``handpose plot``, the demo's report).

    Parameters
    ----------
    hand : HandModel
    track : PoseTrack or (T, nq) float
        The estimate (or any pose sequence).
    out_dir : path-like
        Created if missing.
    truth : PoseTrack or (T, nq) float, optional
        Ground truth with the same number of frames; enables fig. 7 and the dashed truth curves.
    sequence : handkin.io.Sequence, path-like, or indexable of VoxelImage, optional
        The voxel images (``sequence[t]``), drawn under the model; a path is opened with
        :func:`handkin.io.open_sequence`.
    frame : int, optional
        The frame of fig. 3; default the middle one.
    dpi : float
    every_frame : bool
        Also draw the model over its voxels for every frame (the paper's fig. 9 on real data), as
        ``frames/frame_0000.png`` ... A depth track's segments that its data do not back (``extras["support"]``,
        :func:`estimation.depth.segment_support`) are drawn in red in these and fig. 3.
    view : (elevation, azimuth), degrees, optional
        Of the 3D figures (default the figures' oblique view); :data:`CAMERA_VIEW` for camera-frame poses from
        depth images.

    Returns
    -------
    dict of str -> pathlib.Path
        ``fig3`` (``fig3.png``), ``fig6_progression``, ``fig7_errors`` (only with truth) and ``joint_angles``;
        with ``every_frame`` also ``frame_0000``, ``frame_0001``, ...

    Raises
    ------
    ValueError
        ``truth`` or ``sequence`` has a different number of frames than ``track``.
    """
    qs = _configurations(hand, track)
    t_count = len(qs)
    if isinstance(sequence, (str, os.PathLike)):
        from handkin.io import open_sequence

        sequence = open_sequence(sequence)
    if sequence is not None and len(sequence) != t_count:
        raise ValueError(f"the voxel sequence has {len(sequence)} frames but the track has {t_count}")
    true_qs = None if truth is None else _configurations(hand, truth)
    if true_qs is not None and len(true_qs) != t_count:
        raise ValueError(f"truth has {len(true_qs)} frames but the track has {t_count}")
    frame = t_count // 2 if frame is None else _frame_indices([frame], t_count, 1)[0]
    view = _DEFAULT_VIEW if view is None else view
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}

    paths["fig3"] = out / "fig3.png"
    voxels = None if sequence is None else sequence[frame]
    unseen = _unseen(hand, track, t_count)
    plot_model_over_voxels(hand, qs[frame], voxels, path=paths["fig3"], dpi=dpi, view=view, unseen=unseen[frame],
                           title=f"estimate at frame {frame}" + ("" if voxels is None else " over its voxels"))
    paths["fig6_progression"] = out / "fig6_progression.png"
    plot_progression(hand, qs, sequence, path=paths["fig6_progression"], dpi=dpi, view=view,
                     title="pose estimate over the sequence")
    if every_frame:
        (out / "frames").mkdir(exist_ok=True)
        for t in range(t_count):
            voxels = None if sequence is None else sequence[t]
            key = f"frame_{t:04d}"
            paths[key] = out / "frames" / f"{key}.png"
            plot_model_over_voxels(hand, qs[t], voxels, path=paths[key], dpi=dpi, view=view, unseen=unseen[t],
                                   title=f"frame {t}" + (": no usable voxels" if voxels is None else ""))
    if true_qs is not None:
        est_p, est_r = _component_frames(hand, track, qs)
        true_p, true_r = _component_frames(hand, truth, true_qs)
        accuracy = evaluate(est_p, est_r, true_p, true_r)
        paths["fig7_errors"] = out / "fig7_errors.png"
        plot_errors(accuracy, path=paths["fig7_errors"], dpi=dpi)
    paths["joint_angles"] = out / "joint_angles.png"
    plot_joint_angles(hand, track, truth=truth, path=paths["joint_angles"], dpi=dpi)
    logger.info("report figures in %s: %s", out, ", ".join(p.name for p in paths.values()))
    return paths
