"""Recorded rig folders: per camera a folder of color and/or thermal images, and the cameras' OpenCV calibrations.

The layout (``docs/design.md``, "Recorded rig folders")::

    RIG_DIR/
      rig.json                        optional: cameras (order), workspace, voxel_size, thermal units, ...
      truth.npz                       optional: the true poses (a pose file, world frame)
      <camera>/color/000000.png ...   8-bit 3-channel images (PNG or JPEG), one per frame
      <camera>/thermal/000000.tiff    single-channel images (32-bit float TIFF or 16-bit PNG), the camera's values
      <camera>/background/color/...   frames of the empty scene, for the color background model (at least 2)
      <camera>/background/thermal/... the same for the thermal gain reference
    CALIBRATION/<camera>/config.xml   OpenCV FileStorage per camera (estimation.cameras.Camera.load_opencv),
                                      or one rig JSON file (CameraRig.save_json)

Frames are numbered by their file names (``000000``, ``000001``, ...); a camera may have color, thermal or both.
Within a camera, color and thermal must hold the same frame numbers. A frame number that some cameras lack (in
all their modalities) is a camera dropping out: the frame is carved and tracked from the others and flagged
``camera-missing``. A number that every camera lacks is a hole in the recording, an error. ``rig.json`` keys, all
optional: ``cameras`` (list of folder names, the rig's order; default the camera folders sorted), ``workspace``
``[[xmin, ymin, zmin], [xmax, ymax, zmax]]`` metres (world frame of the calibration; required here or by the
caller), ``voxel_size`` (metres), ``thermal_window`` ``[lo, hi]`` and ``thermal_scale`` / ``thermal_offset``
(``celsius = value * scale + offset``; default 1 and 0, values in degrees C), ``name``, ``source``.

:func:`open_rig_folder` checks all of that before any frame is read and raises one :class:`RigFolderError` naming
the file or camera at fault; :meth:`RigFolder.frames` then reads each instant when it is reached.
:func:`write_rig_folder` writes one (the rendered rig does, :meth:`estimation.rig.SyntheticRig.write_folder`).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from handkin.exceptions import HandkinError
from handkin.io import atomic_write

from .cameras import Camera, CameraError, CameraRig
from .pipeline import MultiFrame

__all__ = [
    "RigFolder",
    "RigFolderError",
    "is_rig_folder",
    "open_rig_folder",
    "write_rig_folder",
]

log = logging.getLogger(__name__)

_COLOR_EXT = (".png", ".jpg", ".jpeg")
_THERMAL_EXT = (".tiff", ".tif", ".png")
_MODALITIES = ("color", "thermal")


class RigFolderError(HandkinError, ValueError):
    """A recorded rig folder or its calibration that cannot be used: missing or inconsistent files, holes."""


def is_rig_folder(folder) -> bool:
    """Whether ``folder`` looks like a recorded rig folder (a ``rig.json``, or a sub-folder with ``color/`` or
    ``thermal/``)."""
    folder = Path(folder)
    if (folder / "rig.json").is_file():
        return True
    return folder.is_dir() and any((d / m).is_dir() for d in folder.iterdir() if d.is_dir() for m in _MODALITIES)


def _numbered(folder: Path, exts: tuple[str, ...]) -> dict[int, Path]:
    """Frame number -> file of the images in ``folder`` (names are numbers)."""
    out: dict[int, Path] = {}
    for p in sorted(folder.iterdir()):
        if p.suffix.lower() not in exts or p.name.startswith("."):
            continue
        if not p.stem.isdigit():
            raise RigFolderError(f"{p}: frame files must be named by their number (000000{p.suffix}, ...)")
        k = int(p.stem)
        if k in out:
            raise RigFolderError(f"{folder}: two files for frame {k}: {out[k].name} and {p.name}")
        out[k] = p
    return out


def _ranges(numbers) -> str:
    """'3, 5-7' for [3, 5, 6, 7]."""
    numbers = sorted(numbers)
    parts, start = [], None
    for i, k in enumerate(numbers):
        if start is None:
            start = k
        if i + 1 == len(numbers) or numbers[i + 1] != k + 1:
            parts.append(f"{start}" if start == k else f"{start}-{k}")
            start = None
    return ", ".join(parts)


def _read(path: Path, modality: str, scale: float = 1.0, offset: float = 0.0) -> np.ndarray:
    data = np.fromfile(path, dtype=np.uint8)
    if modality == "color":
        img = cv2.imdecode(data, cv2.IMREAD_COLOR)
        if img is None:
            raise RigFolderError(f"{path}: not a readable color image")
        return img
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise RigFolderError(f"{path}: not a readable thermal image")
    if img.ndim != 2:
        raise RigFolderError(f"{path}: a thermal image must have one channel, got shape {img.shape}")
    img = img.astype(np.float32)
    if scale != 1.0 or offset != 0.0:
        img = img * np.float32(scale) + np.float32(offset)
    return img


def _image_size(path: Path) -> tuple[int, int]:
    img = cv2.imdecode(np.fromfile(path, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise RigFolderError(f"{path}: not a readable image")
    return img.shape[0], img.shape[1]


def _load_calibration(calibration, names: Sequence[str]) -> CameraRig:
    calibration = Path(calibration)
    if calibration.is_file():
        try:
            rig = CameraRig.load_json(calibration)
        except CameraError as exc:
            raise RigFolderError(f"{calibration}: {exc}") from None
        by_name = {c.name: c for c in rig}
        if set(by_name) != set(names):
            raise RigFolderError(f"{calibration} calibrates cameras {sorted(by_name)}, the rig folder has "
                                 f"{sorted(names)}")
        return CameraRig(tuple(by_name[n] for n in names))
    if not calibration.is_dir():
        raise RigFolderError(f"calibration {calibration}: no such file or folder")
    cams = []
    for name in names:
        path = calibration / name / "config.xml"
        if not path.is_file():
            raise RigFolderError(f"calibration {calibration}: no {name}/config.xml for camera {name}")
        try:
            cams.append(Camera.load_opencv(path, name=name))
        except CameraError as exc:
            raise RigFolderError(str(exc) if str(path) in str(exc) else f"{path}: {exc}") from None
    extra = sorted(d.name for d in calibration.iterdir() if (d / "config.xml").is_file() and d.name not in names)
    if extra:
        raise RigFolderError(f"calibration {calibration} has cameras {extra} that the rig folder does not")
    return CameraRig(tuple(cams))


@dataclass
class RigFolder:
    """A checked recorded rig folder (:func:`open_rig_folder`).

    Attributes
    ----------
    root : Path
    cameras : CameraRig, the calibrated cameras in the folder's order (named by their folders)
    frame_numbers : list of int, every frame of the recording, ascending
    files : list (per camera) of dict modality -> dict frame -> Path
    backgrounds : list (per camera) of dict modality -> list of Path
    meta : dict, ``rig.json``'s content (empty without one)
    workspace : (2, 3) float, metres
    """

    root: Path
    cameras: CameraRig
    frame_numbers: list
    files: list
    backgrounds: list
    meta: dict = field(default_factory=dict)
    workspace: np.ndarray | None = None

    @property
    def names(self) -> tuple[str, ...]:
        return self.cameras.names

    @property
    def path(self) -> Path:
        """The folder (as a sequence folder's ``path``)."""
        return self.root

    @property
    def thermal_units(self) -> tuple[float, float]:
        """(scale, offset): ``celsius = value * scale + offset``."""
        return float(self.meta.get("thermal_scale", 1.0)), float(self.meta.get("thermal_offset", 0.0))

    def dropouts(self) -> dict[str, list[int]]:
        """Camera name -> the frames it lacks (only cameras that lack some)."""
        out = {}
        for name, files in zip(self.names, self.files, strict=True):
            have = set(next(iter(files.values())))
            missing = [k for k in self.frame_numbers if k not in have]
            if missing:
                out[name] = missing
        return out

    def background_frames(self) -> tuple[list, list]:
        """Per camera, the (K, H, W, 3) color and (K, H, W) thermal background stacks (None for a modality the
        camera lacks), as :meth:`estimation.rig.SilhouettePipeline.fit` takes them."""
        scale, offset = self.thermal_units
        color, thermal = [], []
        for bg in self.backgrounds:
            color.append(np.stack([_read(p, "color") for p in bg["color"]]) if "color" in bg else None)
            thermal.append(np.stack([_read(p, "thermal", scale, offset) for p in bg["thermal"]])
                           if "thermal" in bg else None)
        return color, thermal

    def silhouettes(self, **options):
        """A :class:`~estimation.rig.SilhouettePipeline` fitted to the background frames (``rig.json``'s
        ``thermal_window`` unless ``options`` give ``window``)."""
        from .rig import SilhouettePipeline

        if "thermal_window" in self.meta:
            options.setdefault("window", tuple(self.meta["thermal_window"]))
        return SilhouettePipeline(**options).fit(*self.background_frames())

    def frames(self) -> Iterator[MultiFrame]:
        """The recording's instants, each read when it is reached; a camera's entries are None for a frame it
        lacks."""
        scale, offset = self.thermal_units
        for k in self.frame_numbers:
            color, thermal = [], []
            for files in self.files:
                c = files.get("color", {}).get(k)
                t = files.get("thermal", {}).get(k)
                color.append(None if c is None else self._checked(_read(c, "color"), c, len(color)))
                thermal.append(None if t is None else self._checked(_read(t, "thermal", scale, offset), t,
                                                                    len(thermal)))
            yield MultiFrame(tuple(color), tuple(thermal), index=k, name=f"{self.root.name} frame {k}")

    def _checked(self, img: np.ndarray, path: Path, c: int) -> np.ndarray:
        if img.shape[:2] != self.cameras[c].shape:
            raise RigFolderError(f"{path}: {img.shape[1]} x {img.shape[0]} pixels, its camera's calibration is "
                                 f"{self.cameras[c].width} x {self.cameras[c].height}")
        return img

    def pipeline(self, *, voxel_size: float | None = None, silhouettes=None, **options):
        """The :class:`~estimation.pipeline.RigPipeline` of this rig (``voxel_size`` default ``rig.json``'s, else
        2.5 mm)."""
        from .pipeline import RigPipeline

        if self.workspace is None:
            raise RigFolderError(f"{self.root}: no workspace to carve: give it, or 'workspace' in rig.json")
        voxel_size = voxel_size or float(self.meta.get("voxel_size", 0.0025))
        return RigPipeline(self.cameras, silhouettes or self.silhouettes(), self.workspace, voxel_size=voxel_size,
                           **options)

    @property
    def truth(self):
        """The true poses (``truth.npz``) or None."""
        from handkin.io import load_poses

        path = self.root / "truth.npz"
        return load_poses(path) if path.is_file() else None


def open_rig_folder(folder, calibration, *, workspace=None) -> RigFolder:
    """Check a recorded rig folder and its calibration (see the module notes) and return it, no frame read yet.

    Parameters
    ----------
    folder : path-like
    calibration : path-like
        A folder of ``<camera>/config.xml`` files or one rig JSON file.
    workspace : (2, 3) float, metres, optional
        The box to carve; default ``rig.json``'s.

    Raises
    ------
    RigFolderError
        One message naming what is wrong: a missing folder, camera, calibration or background; a calibration
        that does not match the cameras or their images; color and thermal frames of a camera that differ; frames
        that every camera lacks.
    """
    root = Path(folder)
    if not root.is_dir():
        raise RigFolderError(f"{root}: no such rig folder")
    meta: dict = {}
    if (root / "rig.json").is_file():
        try:
            meta = json.loads((root / "rig.json").read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise RigFolderError(f"{root / 'rig.json'}: {exc}") from None
        if not isinstance(meta, dict):
            raise RigFolderError(f"{root / 'rig.json'}: must be a JSON object")
    found = sorted(d.name for d in root.iterdir() if d.is_dir() and any((d / m).is_dir() for m in _MODALITIES))
    names = list(meta.get("cameras", found))
    if not names:
        raise RigFolderError(f"{root}: no camera folders (<camera>/color/ or <camera>/thermal/)")
    missing = [n for n in names if n not in found]
    if missing:
        raise RigFolderError(f"{root}: cameras {missing} of rig.json have no folder with color/ or thermal/")
    files, backgrounds = [], []
    for name in names:
        per, bg = {}, {}
        for modality, exts in zip(_MODALITIES, (_COLOR_EXT, _THERMAL_EXT), strict=True):
            sub = root / name / modality
            if not sub.is_dir():
                continue
            numbered = _numbered(sub, exts)
            if not numbered:
                raise RigFolderError(f"{sub}: no {modality} images")
            per[modality] = numbered
            bg_dir = root / name / "background" / modality
            bg_files = list(_numbered(bg_dir, exts).values()) if bg_dir.is_dir() else []
            if len(bg_files) < 2:
                raise RigFolderError(f"{bg_dir}: a background model needs at least 2 frames of the empty scene, "
                                     f"found {len(bg_files)}")
            bg[modality] = bg_files
        if len(per) == 2 and set(per["color"]) != set(per["thermal"]):
            c, t = set(per["color"]), set(per["thermal"])
            parts = [f"{name}/{m} lacks frames {_ranges(b - a)}" for m, a, b in (("thermal", t, c), ("color", c, t))
                     if b - a]
            raise RigFolderError(f"{root}: camera {name} has missing frames: " + "; ".join(parts))
        files.append(per)
        backgrounds.append(bg)
    numbers = sorted(set().union(*(set(next(iter(f.values()))) for f in files)))
    holes = sorted(set(range(numbers[0], numbers[-1] + 1)) - set(numbers))
    if holes:
        raise RigFolderError(f"{root}: frames {_ranges(holes)} are missing in every camera")
    cameras = _load_calibration(calibration, names)
    for c, (cam, per) in enumerate(zip(cameras, files, strict=True)):
        for numbered in per.values():
            first = numbered[min(numbered)]
            size = _image_size(first)
            if size != cam.shape:
                raise RigFolderError(f"calibration of camera {names[c]} is for {cam.width} x {cam.height} images, "
                                     f"{first} is {size[1]} x {size[0]}")
    ws = workspace if workspace is not None else meta.get("workspace")
    if ws is not None:
        ws = np.asarray(ws, dtype=float)
        if ws.shape != (2, 3) or not np.all(np.isfinite(ws)) or np.any(ws[1] <= ws[0]):
            raise RigFolderError(f"workspace must be [[xmin, ymin, zmin], [xmax, ymax, zmax]] metres with each min "
                                 f"below its max, got {ws.tolist()}")
    rig = RigFolder(root=root, cameras=cameras, frame_numbers=numbers, files=files, backgrounds=backgrounds,
                    meta=meta, workspace=ws)
    for name, lacking in rig.dropouts().items():
        log.warning("%s: camera %s lacks frames %s; they are tracked from the other cameras", root, name,
                    _ranges(lacking))
    return rig


def _encodable(img, modality: str) -> tuple[np.ndarray, str]:
    """The image as it is written and its file type: color as 8-bit PNG; thermal as 16-bit PNG when it holds
    16-bit (or 8-bit) counts, else as 32-bit float TIFF."""
    img = np.asarray(img)
    if modality == "color":
        if img.ndim != 3 or img.shape[2] != 3:
            raise RigFolderError(f"a color frame must be (H, W, 3), got shape {img.shape}")
        return img.astype(np.uint8, copy=False), ".png"
    if img.ndim != 2:
        raise RigFolderError(f"a thermal frame must be (H, W), got shape {img.shape}")
    if img.dtype in (np.uint8, np.uint16):
        return img, ".png"
    return img.astype(np.float32), ".tiff"


def _write_image(path: Path, img: np.ndarray) -> None:
    ok, data = cv2.imencode(path.suffix, img)
    if not ok:
        raise RigFolderError(f"OpenCV cannot encode {path.name} ({img.dtype} {img.shape})")
    atomic_write(path, data.tobytes())


def write_rig_folder(folder, cameras: CameraRig, frames: Iterable[MultiFrame], backgrounds: tuple[Sequence, Sequence],
                     *, workspace, calibration=None, meta: dict | None = None, truth=None) -> Path:
    """Write a recorded rig folder (see the module notes), each file atomically.

    Parameters
    ----------
    folder : path-like, created
    cameras : CameraRig, named (their names are the camera folders)
    frames : iterable of MultiFrame, in order; an entry None is not written (a camera that missed the frame).
        Thermal frames of 8- or 16-bit integers are written as PNG, others as float32 TIFF
    backgrounds : (color, thermal), per camera a stack of frames (K, H, W, 3) / (K, H, W) or None
    workspace : (2, 3) float, metres
    calibration : path-like, optional
        Where the ``<camera>/config.xml`` files go (default ``folder/calibration``).
    meta : dict, optional, more ``rig.json`` keys
    truth : PoseTrack, optional, written as ``truth.npz``

    Returns
    -------
    Path, the folder
    """
    from handkin.io import save_poses

    root = Path(folder)
    names = cameras.names
    if len(set(names)) != len(names) or not all(names):
        raise RigFolderError(f"the cameras need unique names (their folders), got {list(names)}")
    root.mkdir(parents=True, exist_ok=True)
    cameras.save_folder(Path(calibration) if calibration is not None else root / "calibration")
    color_bg, thermal_bg = backgrounds
    for name, cb, tb in zip(names, color_bg, thermal_bg, strict=True):
        for modality, stack in (("color", cb), ("thermal", tb)):
            if stack is None:
                continue
            sub = root / name / "background" / modality
            sub.mkdir(parents=True, exist_ok=True)
            for i, img in enumerate(stack):
                img, ext = _encodable(img, modality)
                _write_image(sub / f"{i:06d}{ext}", img)
    n = 0
    for frame in frames:
        for name, c, t in zip(names, frame.color, frame.thermal, strict=True):
            for modality, img in (("color", c), ("thermal", t)):
                if img is None:
                    continue
                sub = root / name / modality
                sub.mkdir(parents=True, exist_ok=True)
                img, ext = _encodable(img, modality)
                _write_image(sub / f"{frame.index:06d}{ext}", img)
        n += 1
    info = {"format": "handkin-rig", "version": 1, "cameras": list(names), "frames": n,
            "workspace": np.asarray(workspace, dtype=float).tolist(), **(meta or {})}
    atomic_write(root / "rig.json", json.dumps(info, indent=2))
    if truth is not None:
        save_poses(root / "truth.npz", truth)
    return root
