"""The inputs of a batch: folders and manifests, their options, and the content hash of a task."""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from handkin.exceptions import HandkinError

#: The options an input may carry (a manifest entry's keys besides ``input``), each a ``handpose track`` option
#: of the same name; ``name`` names the pose file (``OUT/NAME.npz``, the folder's name by default).
ITEM_OPTIONS: tuple[str, ...] = ("init", "intrinsics", "method", "name", "scale", "side", "urdf")
#: Changes when what a task computes from the same inputs changes (then every input is tracked again).
_HASH_VERSION = "handpose-batch 1"
_FILE_OPTIONS = ("intrinsics", "urdf")  # options that name a file, hashed by its bytes
_SIDES = ("right", "left")


class BatchInputError(HandkinError, ValueError):
    """A batch that cannot start: a missing input, a malformed manifest, a bad option, two inputs of one name."""


@dataclass(frozen=True)
class BatchItem:
    """One input of a batch: a voxel sequence folder, or a depth image folder when ``intrinsics`` is given.

    Attributes
    ----------
    path : Path
        The folder, resolved.
    name : str
        The pose file's name in the output folder, without ``.npz``.
    init, method, side : str or None
        ``handpose track``'s ``--init`` (first-truth, auto or a pose file), ``--method`` (joint or paper) and
        ``--side`` (right or left); None: its default.
    scale : float or None
        ``--scale``, the hand's size against the adult model's.
    intrinsics, urdf : Path or None
        ``--intrinsics`` (the folder holds depth images) and ``--urdf`` (a hand of one's own), resolved.
    """

    path: Path
    name: str
    init: str | None = None
    method: str | None = None
    side: str | None = None
    scale: float | None = None
    intrinsics: Path | None = None
    urdf: Path | None = None

    def track_argv(self, out: Path) -> list[str]:
        """The ``handpose track`` arguments that track this input into the pose file ``out``, quietly."""
        argv = ["track", str(self.path), "--out", str(out), "--quiet"]
        for key in ("init", "method", "side", "scale", "intrinsics", "urdf"):
            value = getattr(self, key)
            if value is not None:
                argv += [f"--{key}", repr(value) if key == "scale" else str(value)]
        return argv

    def options(self) -> dict:
        """The options that are set, as JSON values."""
        return {k: (str(v) if isinstance(v, Path) else v) for k in ITEM_OPTIONS if k != "name"
                for v in [getattr(self, k)] if v is not None}


def _item(entry: dict, base: Path, where: str) -> BatchItem:
    """A :class:`BatchItem` from a manifest entry or a folder (``{"input": folder}``); paths relative to ``base``."""
    unknown = sorted(set(entry) - {"input", *ITEM_OPTIONS})
    if unknown:
        raise BatchInputError(f"{where}: unknown option {', '.join(map(repr, unknown))}; an input takes input and "
                              f"{', '.join(ITEM_OPTIONS)}")
    entry = {k: v for k, v in entry.items() if v not in (None, "")}  # an empty CSV cell: the default
    if not isinstance(entry.get("input"), str):
        raise BatchInputError(f"{where}: each input needs 'input', the folder to track, as a string")
    path = (base / Path(entry["input"]).expanduser()).resolve()
    if not path.is_dir():
        raise BatchInputError(f"{where}: {entry['input']}: no such folder")
    for key in ("init", "method", "side", "name", *_FILE_OPTIONS):
        if key in entry and not isinstance(entry[key], str):
            raise BatchInputError(f"{where}: {key} must be a string, got {entry[key]!r}")
    name = entry.get("name", path.name)
    if not name or name.startswith(".") or "/" in name or os.sep in name:
        raise BatchInputError(f"{where}: name must be a file name (no folder, not hidden), got {name!r}")
    files = {}
    for key in _FILE_OPTIONS:
        if key in entry:
            files[key] = (base / Path(entry[key]).expanduser()).resolve()
            if not files[key].is_file():
                raise BatchInputError(f"{where}: {key} {entry[key]}: no such file")
    init = entry.get("init")
    if init is not None and init not in ("first-truth", "auto"):
        file = (base / Path(init).expanduser()).resolve()
        if not file.is_file():
            raise BatchInputError(f"{where}: init must be first-truth, auto or a pose file; {init!r} is none of these")
        init = str(file)
    from ..cli import METHODS

    if entry.get("method") is not None and entry["method"] not in METHODS:
        raise BatchInputError(f"{where}: method must be one of {', '.join(METHODS)}, got {entry['method']!r}")
    if entry.get("side") is not None and entry["side"] not in _SIDES:
        raise BatchInputError(f"{where}: side must be right or left, got {entry['side']!r}")
    scale = entry.get("scale")
    if scale is not None:
        try:
            scale = float(scale)
        except (TypeError, ValueError):
            scale = math.nan
        if isinstance(entry["scale"], bool) or not (math.isfinite(scale) and scale > 0):
            raise BatchInputError(f"{where}: scale must be a positive number (1 = the adult hand), got "
                                  f"{entry['scale']!r}")
    return BatchItem(path=path, name=name, init=init, method=entry.get("method"), side=entry.get("side"),
                     scale=scale, **files)


def read_manifest(path: str | os.PathLike) -> list[BatchItem]:
    """The inputs a manifest lists, each with its options.

    Parameters
    ----------
    path : path-like
        ``.json``: a list of entries, or an object ``{"defaults": {option: value}, "inputs": [entries]}``; an
        entry is a folder (a string) or an object with ``input`` (the folder) and any of :data:`ITEM_OPTIONS`.
        ``.csv``: a header row with ``input`` and any of :data:`ITEM_OPTIONS`, one input a row (an empty cell:
        the default). Any other file: one folder a line, blank lines and ``#`` comments ignored. Relative paths
        are read from the manifest's folder.

    Raises
    ------
    BatchInputError
        A malformed manifest, an unknown option, a bad value, a folder or a file that does not exist.
    """
    path = Path(path)
    base = path.resolve().parent
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise BatchInputError(f"{path}: cannot read the manifest ({exc})") from exc
    defaults: dict = {}
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise BatchInputError(f"{path}: not valid JSON ({exc})") from exc
        if isinstance(data, dict):
            unknown = sorted(set(data) - {"defaults", "inputs"})
            if unknown or not isinstance(data.get("inputs"), list) or not isinstance(data.get("defaults", {}), dict):
                raise BatchInputError(f"{path}: a JSON manifest is a list of inputs or an object with 'inputs' (a "
                                      "list) and optionally 'defaults' (an object of options)")
            defaults, data = data.get("defaults", {}), data["inputs"]
            if "input" in defaults or "name" in defaults:
                raise BatchInputError(f"{path}: 'defaults' holds options, not 'input' or 'name'")
        if not isinstance(data, list):
            raise BatchInputError(f"{path}: a JSON manifest is a list of inputs or an object with 'inputs'")
        entries = [({"input": e} if isinstance(e, str) else e, f"{path}: input {k}") for k, e in enumerate(data)]
        for entry, where in entries:
            if not isinstance(entry, dict):
                raise BatchInputError(f"{where}: an input is a folder (a string) or an object with 'input'")
    elif path.suffix.lower() == ".csv":
        reader = csv.DictReader(io.StringIO(text))
        if reader.fieldnames is None or "input" not in reader.fieldnames:
            raise BatchInputError(f"{path}: a CSV manifest needs a header row with an 'input' column")
        entries = [(dict(row), f"{path}: line {reader.line_num}") for row in reader]
        for entry, where in entries:
            if None in entry:
                raise BatchInputError(f"{where}: more cells than the header has columns")
    else:
        entries = [({"input": line.strip()}, f"{path}: line {k}") for k, line in enumerate(text.splitlines(), 1)
                   if line.strip() and not line.lstrip().startswith("#")]
    items = [_item({**defaults, **entry}, base, where) for entry, where in entries]
    if not items:
        raise BatchInputError(f"{path}: the manifest lists no input")
    return items


def resolve_inputs(inputs: Iterable[str | os.PathLike | BatchItem]) -> list[BatchItem]:
    """The items of a batch: each input a folder (tracked with the defaults), a manifest file
    (:func:`read_manifest`) or a :class:`BatchItem`; refuses two inputs of one name (their pose files would be
    one file: give them a ``name`` in a manifest)."""
    if isinstance(inputs, (str, os.PathLike)):
        inputs = [inputs]
    items: list[BatchItem] = []
    for entry in inputs:
        if isinstance(entry, BatchItem):
            items.append(entry)
        elif Path(entry).is_file():
            items += read_manifest(entry)
        else:
            items.append(_item({"input": os.fspath(entry)}, Path.cwd(), "input"))
    if not items:
        raise BatchInputError("no input: give sequence or depth folders, or manifests listing them")
    seen: dict[str, Path] = {}
    for item in items:
        if item.name in seen:
            same = "is given twice" if seen[item.name] == item.path else f"and {seen[item.name]} have one name"
            raise BatchInputError(f"{item.path} {same}: each input needs its own pose file name (a manifest's "
                                  f"'name')")
        seen[item.name] = item.path
    return items


def input_files(item: BatchItem) -> list[Path]:
    """The files a track of ``item`` reads, in a fixed order: a voxel sequence's ``meta.json``, ``truth.npz`` and
    ``voxels/*.npz``, or a depth folder's images (:func:`estimation.depth.list_depth_images`), then the files its
    options name (intrinsics, URDF, start pose)."""
    if item.intrinsics is not None:
        from ..depth import list_depth_images

        files = list_depth_images(item.path)
    else:
        files = [p for p in (item.path / "meta.json", item.path / "truth.npz") if p.is_file()]
        files += sorted((item.path / "voxels").glob("*.npz"))
    named = [item.intrinsics, item.urdf, Path(item.init) if item.init not in (None, "first-truth", "auto") else None]
    return files + [p for p in named if p is not None]


def content_hash(item: BatchItem, files: list[Path] | None = None) -> str:
    """SHA-256 (hex) of what a track of ``item`` depends on: every byte of :func:`input_files` (each with its name
    relative to the folder and its size), the options other than file paths, and the package's version.
    ``files`` is :func:`input_files` of ``item`` when the caller has listed them already.

    The bytes are hashed rather than sizes and times: a sequence of 200 frames at 6 mm is 5 MB, hashed in about
    10 ms, and a copied or touched folder keeps its hash. The folder's own path is not hashed: a dataset moved
    elsewhere is still done.
    """
    from importlib.metadata import PackageNotFoundError, version

    try:
        release = version("handkin")
    except PackageNotFoundError:  # a source tree that is not installed
        release = "unknown"
    options = {k: v for k, v in item.options().items() if k not in _FILE_OPTIONS and k != "init"}
    options["init"] = item.init if item.init in (None, "first-truth", "auto") else "file"
    digest = hashlib.sha256()
    digest.update(json.dumps({"version": _HASH_VERSION, "handkin": release, "options": options},
                             sort_keys=True).encode())
    for k, path in enumerate(input_files(item) if files is None else files):
        label = path.relative_to(item.path).as_posix() if path.is_relative_to(item.path) else f"option file {k}"
        with open(path, "rb") as stream:
            data = stream.read()
        digest.update(f"\n{label}\n{len(data)}\n".encode())
        digest.update(data)
    return digest.hexdigest()


