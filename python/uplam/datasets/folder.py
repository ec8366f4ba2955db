"""The ``uplam-drive`` folder format: a drive on disk, written by ``uplam simulate`` and by
:func:`write_drive`, read by :class:`FolderDataset` (dataloader ``"synthetic-folder"``).

Users convert their own drives into it (docs/dataset-format.md is the reference)::

    DRIVE/
      meta.json                       format, version, frame count, calibration, taxonomy,
                                      optional time_origin_s (the clock's start, seconds)
      timestamps.txt                  one float per frame, seconds
      poses.txt                       optional: 12 floats per frame, the top 3 x 4 of the
                                      world <- vehicle pose, row-major (KITTI odometry layout)
      lidar/000000.bin                float32 points, the columns meta.json names (x y z ...)
      images/<camera>/000000.png      optional: 8-bit RGB
      perception/<camera>/000000.npz  optional: logits (H, W, K) float16/32 or alpha
                                      (H, W, K), valid (H, W) bool, instance (H, W) int
      labels/<camera>/000000.png      optional: 8-bit class ids, 255 = void
      instances/<camera>/000000.png   optional: 16-bit instance ids, 0 = none
      ground_truth/map.npz            optional: classes, instances, known, window
      ground_truth/landmarks.csv      optional: id,class_id,x,y,z,observations

Every file is written atomically, meta.json last: a folder without meta.json is an
unfinished write (an interrupted ``uplam simulate``): it is not read as a drive (opening it says
so), and ``--overwrite`` / ``overwrite=True`` replace it. Nothing is pickled.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import shutil
import sys
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from PIL import Image, UnidentifiedImageError

from uplam._validation import as_array, as_integer, as_pose, decimal_numbers, sequence_index
from uplam.classes import PAPER_TAXONOMY, VOID_ID, ClassTaxonomy
from uplam.data import (
    Calibration,
    CameraCalibration,
    Dataset,
    Frame,
    GroundTruthMap,
    LandmarkTable,
    PerceptionImage,
    gt_map,
    gt_poses,
)
from uplam.data.dataset import as_time_origin, time_origin
from uplam.data.perception_image import logits_findings
from uplam.geometry import GridWindow
from uplam.io import atomic_write_bytes, atomic_write_text
from uplam.io.files import check_regular, open_regular, read_regular_bytes, read_regular_text
from uplam.io.npz import MemberSpec, NpzError, read_npz
from uplam.io.results import OutputFolderError, check_output_dir

FORMAT_NAME = "uplam-drive"
FORMAT_VERSION = 1
# meta.json lidar.dtype -> the little-endian dtype of the .bin values (read as float32 points)
LIDAR_DTYPES = {"float32": "<f4", "float64": "<f8"}
FRAME_DIGITS = 6
DEFAULT_LIDAR_COLUMNS = ("x", "y", "z", "intensity")
WRITER_THREADS = 2
MAX_PENDING_FRAMES = 4
# The largest ground-truth window read (cells). Its layers are dense (classes, instances, known:
# 6 bytes a cell, 12 GiB at the cap), and uplam scores maps of at most 2^28 cells
# (uplam.cli.map_cmd.IMAGE_MAX_CELLS), so a larger window is a damaged or hostile file.
GT_MAX_CELLS = 1 << 31
# numeric member kinds (bool, integers, floats): strings, records and objects are refused
NUMERIC_KINDS = "biuf"
# Size limits of the files read (only regular files are read, see uplam.io.files): far above
# real data, they stop a sparse or wrong file before it is read whole.
META_MAX_BYTES = 16 * 2**20  # meta.json: calibration and taxonomy, a few kB
TEXT_MAX_BYTES_PER_NUMBER = 256  # timestamps.txt, poses.txt: ~25 bytes per number written
TEXT_MAX_BYTES_EXTRA = 2**20
MAX_SCAN_POINTS = 2**26  # points of one lidar/*.bin scan (a 128-beam scanner gives ~0.3 M)
PNG_MAX_BYTES_EXTRA = 16 * 2**20  # beyond 4 x the pixel bytes: metadata chunks (ICC, text)
LANDMARKS_MAX_BYTES = 2**30  # ground_truth/landmarks.csv: ~60 bytes per landmark

logger = logging.getLogger(__name__)


class DriveFormatError(ValueError):
    """A drive folder or one of its files is missing, malformed or truncated."""


def frame_name(index: int) -> str:
    return f"{index:0{FRAME_DIGITS}d}"


# ---------------------------------------------------------------------------------------------
# encoding helpers


def _png_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _npz_bytes(arrays: Mapping[str, np.ndarray], compress: bool) -> bytes:
    buf = io.BytesIO()
    # typed as Any: numpy's type annotations would take a key named allow_pickle as that flag
    named: dict[str, Any] = dict(arrays)
    (np.savez_compressed if compress else np.savez)(buf, **named)
    return buf.getvalue()


def _read_png(path: Path, mode: str, shape: tuple[int, ...]) -> np.ndarray:
    # a PNG rarely exceeds its pixels' bytes (deflate stores incompressible data with ~0.1 %
    # overhead): 4 x that plus room for metadata chunks
    pixel_bytes = int(np.prod(shape)) * (2 if mode == "I;16" else 1)
    limit = 4 * pixel_bytes + PNG_MAX_BYTES_EXTRA
    try:
        with (
            open_regular(path, limit, "PNG image", DriveFormatError) as handle,
            Image.open(handle) as img,
        ):
            # the header's size and mode first: decoding a wrong 12000 x 12000 image to
            # refuse it afterwards would cost 430 MB
            if (img.height, img.width) != shape[:2]:
                raise DriveFormatError(
                    f"{path}: expected image shape {shape}, got {img.height} x {img.width}"
                )
            if img.mode != mode:
                raise DriveFormatError(f"{path}: expected a {mode} PNG, got mode {img.mode}")
            img.load()
            arr = np.asarray(img)
    except FileNotFoundError:
        raise DriveFormatError(f"{path}: file is missing") from None
    except DriveFormatError:
        raise
    except UnidentifiedImageError:
        # PIL's message names the file object, not the file
        raise DriveFormatError(f"{path}: not a readable PNG (not an image file)") from None
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as exc:
        raise DriveFormatError(f"{path}: not a readable PNG ({exc})") from exc
    if arr.shape != shape:
        raise DriveFormatError(f"{path}: expected image shape {shape}, got {arr.shape}")
    return arr


def _read_npz(
    path: Path, names: tuple[str, ...], expect: Mapping[str, MemberSpec] | None = None
) -> dict[str, np.ndarray]:
    """The members ``names`` that the archive has (other members are not read), each checked
    against ``expect`` on its ``.npy`` header before it is decoded."""
    try:
        return read_npz(path, names, expect=expect)
    except NpzError as exc:
        raise DriveFormatError(str(exc)) from exc


def _taxonomy_from_json(data: Any, source: Path) -> ClassTaxonomy:
    try:
        return ClassTaxonomy.from_records(data)
    except (KeyError, TypeError, ValueError) as exc:
        raise DriveFormatError(f"{source}: invalid taxonomy ({exc})") from exc


class _RepeatedKeyError(ValueError):
    """A JSON object names one key twice."""


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """A JSON object's pairs as a dict, refusing a key given twice (json keeps the last one
    silently, so an edited meta.json could mean either value)."""
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _RepeatedKeyError(f"key {key!r} is given twice")
        out[key] = value
    return out


def read_meta_json(path: Path) -> Any:
    """The parsed ``meta.json`` at ``path``: DriveFormatError naming the file for text that is
    not JSON, nested too deeply, holds an integer of more digits than Python converts, or
    names a key twice in one object, and for a file that is not a regular file of at most
    META_MAX_BYTES (a FIFO, a device: :mod:`uplam.io.files`). OSError (a missing file
    included) is left to the caller."""
    text = read_regular_bytes(path, META_MAX_BYTES, "meta.json", DriveFormatError)
    try:
        return json.loads(text.decode("utf-8"), object_pairs_hook=_unique_keys)
    except UnicodeDecodeError as exc:
        raise DriveFormatError(f"{path}: not valid JSON (not UTF-8 text: {exc.reason})") from None
    except _RepeatedKeyError as exc:
        raise DriveFormatError(f"{path}: {exc} (each key once per object)") from None
    except RecursionError:
        raise DriveFormatError(f"{path}: not valid JSON (nested too deeply)") from None
    except json.JSONDecodeError as exc:
        raise DriveFormatError(f"{path}: not valid JSON ({exc})") from None
    except ValueError:
        # int(): a literal of more than sys.get_int_max_str_digits() digits
        raise DriveFormatError(
            f"{path}: not valid JSON (an integer of more than {sys.get_int_max_str_digits()} "
            "digits)"
        ) from None


# ---------------------------------------------------------------------------------------------
# writing


def write_ground_truth(folder: Path, ground_truth: GroundTruthMap) -> None:
    """ground_truth/map.npz and ground_truth/landmarks.csv."""
    win = ground_truth.window
    atomic_write_bytes(
        folder / "ground_truth" / "map.npz",
        _npz_bytes(
            {
                "classes": ground_truth.classes,
                "instances": ground_truth.instances,
                "known": ground_truth.known,
                "window": np.array([win.ix0, win.iy0, win.nx, win.ny], dtype=np.int64),
                "resolution": np.array(win.resolution, dtype=np.float64),
            },
            compress=True,
        ),
    )
    lm = ground_truth.landmarks
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(["id", "class_id", "x", "y", "z", "observations"])
    for i in range(len(lm)):
        x, y, z = (repr(float(v)) for v in lm.centers[i])
        writer.writerow([int(lm.ids[i]), int(lm.class_ids[i]), x, y, z, int(lm.observations[i])])
    atomic_write_text(folder / "ground_truth" / "landmarks.csv", text.getvalue())


def write_frame(
    folder: Path,
    frame: Frame,
    *,
    labels: Mapping[str, tuple[np.ndarray, np.ndarray]] | None = None,
    perception: bool = True,
    logits_dtype: type = np.float16,
    compress_perception: bool = False,
) -> None:
    """The files of one frame (LiDAR, images, perception, label images).

    Perception is stored uncompressed by default: float16 logits are mostly noise to zlib
    (40 % smaller at 20-40 times the cost), which would dominate the writing time.
    """
    name = frame_name(frame.index)
    atomic_write_bytes(
        folder / "lidar" / f"{name}.bin", np.ascontiguousarray(frame.points, np.float32).tobytes()
    )
    for cam, img in frame.images.items():
        atomic_write_bytes(folder / "images" / cam / f"{name}.png", _png_bytes(img))
    if perception:
        for cam, per in frame.perception.items():
            arrays: dict[str, np.ndarray] = {"valid": per.valid}
            if per.logits is not None:
                arrays["logits"] = per.logits.astype(logits_dtype)
            else:
                arrays["alpha"] = per.alpha.astype(np.float32)
            inst = per.instance
            arrays["instance"] = inst.astype(np.uint16) if inst.max(initial=0) < 65536 else inst
            atomic_write_bytes(
                folder / "perception" / cam / f"{name}.npz",
                _npz_bytes(arrays, compress=compress_perception),
            )
    for cam, (classes, instances) in (labels or {}).items():
        if instances.size and (instances.min() < 0 or instances.max() >= 65536):
            raise ValueError(f"labels[{cam!r}]: instance ids must be in 0..65535 for 16-bit PNG")
        atomic_write_bytes(folder / "labels" / cam / f"{name}.png", _png_bytes(classes))
        atomic_write_bytes(
            folder / "instances" / cam / f"{name}.png", _png_bytes(instances.astype(np.uint16))
        )


def write_meta(
    folder: Path,
    *,
    num_frames: int,
    calibration: Calibration,
    taxonomy: ClassTaxonomy,
    contents: Mapping[str, bool],
    lidar_columns: Sequence[str] = DEFAULT_LIDAR_COLUMNS,
    source: Mapping[str, Any] | None = None,
    time_origin_s: float | None = None,
) -> None:
    """Write ``meta.json`` (atomically). ``time_origin_s``: where the drive's clock
    (timestamps.txt) starts on a clock common to all drives, e.g. POSIX seconds; written only
    when known."""
    meta: dict[str, Any] = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "num_frames": int(num_frames),
        "cameras": list(calibration.camera_names),
        "lidar": {"columns": list(lidar_columns), "dtype": "float32", "frame": "lidar"},
        "calibration": calibration.to_dict(),
        "taxonomy": taxonomy.to_records(),
        "contents": dict(contents),
        "source": dict(source or {}),
    }
    origin = as_time_origin(time_origin_s)
    if origin is not None:
        meta["time_origin_s"] = origin
    atomic_write_text(folder / "meta.json", json.dumps(meta, indent=2) + "\n")


def check_drive_folder(out: str | Path, *, overwrite: bool = False) -> bool:
    """Raise FileExistsError unless ``out`` can take a new drive: absent, empty, or (with
    ``overwrite``) an uplam drive. Returns whether a drive is there to be replaced."""
    folder = Path(out)
    if folder.exists() and not folder.is_dir():
        raise FileExistsError(f"{folder}: exists and is not a folder")
    try:
        check_output_dir(folder)  # a folder that cannot be written in fails now, not later
    except OutputFolderError as exc:
        raise PermissionError(str(exc)) from None
    if folder.exists() and any(folder.iterdir()):
        unfinished = is_unfinished_drive(folder)
        is_drive = unfinished or FolderDataset.detect(folder)
        if not (overwrite and is_drive):
            what = (
                "an unfinished uplam drive (an interrupted write)"
                if unfinished
                else "an uplam drive"
            )
            hint = (
                f" ({what}: overwrite=True, or --overwrite on the command line, replaces it)"
                if is_drive
                else " and not an uplam drive"
            )
            raise FileExistsError(f"{folder}: not empty{hint}")
        return True
    return False


def is_unfinished_drive(folder: str | Path) -> bool:
    """A drive whose write stopped before meta.json: no meta.json, a ``lidar/`` folder, and
    nothing but the entries of a drive (and the temporary files of atomic writes)."""
    path = Path(folder)
    if (path / "meta.json").exists() or not (path / "lidar").is_dir():
        return False
    return all(
        e.name in _DRIVE_ENTRIES or (e.name.startswith(".") and e.name.endswith(".tmp"))
        for e in path.iterdir()
    )


def prepare_drive_folder(out: str | Path, *, overwrite: bool = False) -> Path:
    """Create ``out`` for a new drive: it must be absent or empty; with ``overwrite`` an
    existing uplam drive there is removed first (its meta.json before anything else, so an
    interrupted rewrite never looks like a finished drive). Returns the folder."""
    folder = Path(out)
    if check_drive_folder(folder, overwrite=overwrite):
        _remove_drive(folder)
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def drive_taxonomy(dataset: Dataset, taxonomy: ClassTaxonomy | None = None) -> ClassTaxonomy:
    """The classes a drive of ``dataset`` is written with: ``taxonomy`` when given, else the
    dataset's own ``taxonomy`` (a :class:`~uplam.classes.ClassTaxonomy`, e.g. a
    :class:`FolderDataset`'s meta.json), else the paper's."""
    if taxonomy is not None:
        return taxonomy
    own = getattr(dataset, "taxonomy", None)
    return own if isinstance(own, ClassTaxonomy) else PAPER_TAXONOMY


def check_class_ids(classes: np.ndarray, taxonomy: ClassTaxonomy, what: str) -> None:
    """Raise ValueError naming ``what`` when ``classes`` holds an id that is neither a class of
    ``taxonomy`` nor ``VOID_ID``: the drive would declare classes its labels do not use."""
    k = taxonomy.num_classes
    arr = np.asarray(classes)
    stray = arr[(arr >= k) & (arr != VOID_ID)]
    if stray.size:
        raise ValueError(
            f"{what}: class id {int(stray.min())}, the taxonomy written to meta.json has {k} "
            f"classes (ids 0..{k - 1}, {VOID_ID} = void); pass taxonomy= with the labels' classes"
        )


def check_frame_perception(frame: Frame, taxonomy: ClassTaxonomy) -> None:
    """Raise ValueError naming the frame and camera when one of the frame's perception images
    has another number of class channels than ``taxonomy`` has classes: meta.json would
    declare classes the perception files do not hold (the drive could not be read back)."""
    for cam, per in frame.perception.items():
        k = per.alpha.shape[-1] if per.logits is None else per.logits.shape[-1]
        if k != taxonomy.num_classes:
            raise ValueError(
                f"frame {frame.index}, camera {cam!r}: the perception has {k} class channels, "
                f"the taxonomy written to meta.json has {taxonomy.num_classes} classes "
                f"({', '.join(taxonomy.names)}); pass taxonomy= with the perception's classes"
            )


@dataclass
class WrittenFrames:
    """What :func:`write_frames` wrote: timestamps per frame index, the calibration, and
    which optional parts appeared."""

    timestamps: dict[int, float] = field(default_factory=dict)
    calibration: Calibration | None = None
    images: bool = False
    perception: bool = False
    labels: bool = False


def write_frames(
    dataset: Dataset,
    folder: Path,
    indices: Iterable[int],
    *,
    perception: bool = True,
    labels: bool = True,
    logits_dtype: type = np.float16,
    compress_perception: bool = False,
    progress: Callable[[int], None] | None = None,
    taxonomy: ClassTaxonomy | None = None,
    prefetched: dict[int, Frame] | None = None,
) -> WrittenFrames:
    """Write the files of frames ``indices`` of ``dataset`` (label images when it has
    ``labels(index, camera)`` and ``labels`` is true, for the cameras its
    ``has_labels(camera)`` admits where it has that method); ``progress(i)`` after each frame.

    With ``perception``, each frame's perception must have one channel per class of
    ``taxonomy`` (default :func:`drive_taxonomy`: the dataset's own, else the paper's), the
    classes :func:`finish_drive` writes to meta.json: ValueError (:func:`check_frame_perception`)
    before the first file of a frame that does not. ``prefetched``: frames already read, by
    index, used instead of reading them again (and taken out of the dict).
    """
    tax = drive_taxonomy(dataset, taxonomy)
    label_fn = getattr(dataset, "labels", None) if labels else None
    # a drive folder has labels() but perhaps no label images (FolderDataset.has_labels)
    has_labels = getattr(dataset, "has_labels", None)
    out = WrittenFrames()
    # encoding and writing (zlib, PNG, fsync release the GIL) overlap with generating the
    # next frames; a short queue bounds the memory held by frames not yet written
    pending: deque[Future[None]] = deque()
    with ThreadPoolExecutor(max_workers=WRITER_THREADS) as pool:
        for i in indices:
            frame = prefetched.pop(i) if prefetched and i in prefetched else dataset[i]
            if perception:
                check_frame_perception(frame, tax)
            out.calibration = out.calibration or frame.calibration
            out.timestamps[i] = frame.timestamp
            lab = (
                {
                    cam: label_fn(i, cam)
                    for cam in frame.calibration.camera_names
                    if has_labels is None or has_labels(cam)
                }
                if label_fn is not None
                else None
            )
            for cam, (classes, _) in (lab or {}).items():
                check_class_ids(classes, tax, f"frame {frame.index}, camera {cam!r}: labels")
            out.labels |= bool(lab)
            out.images |= bool(frame.images)
            out.perception |= perception and bool(frame.perception)
            pending.append(
                pool.submit(
                    write_frame,
                    folder,
                    frame,
                    labels=lab,
                    perception=perception,
                    logits_dtype=logits_dtype,
                    compress_perception=compress_perception,
                )
            )
            while len(pending) > MAX_PENDING_FRAMES:
                pending.popleft().result()
            if progress is not None:
                progress(i)
        while pending:
            pending.popleft().result()
    return out


def finish_drive(
    folder: Path,
    dataset: Dataset,
    written: WrittenFrames,
    *,
    taxonomy: ClassTaxonomy | None = None,
    source: Mapping[str, Any] | None = None,
) -> None:
    """Write timestamps, poses, ground truth and, last, meta.json for a drive whose frames
    are all written. ``taxonomy``: the classes meta.json declares; None means the dataset's
    own ``taxonomy`` when it has one, else the paper's (:func:`drive_taxonomy`), as for
    :func:`write_frames`."""
    n = len(dataset)
    missing = [i for i in range(n) if i not in written.timestamps]
    if missing:
        raise ValueError(f"frames not written: {len(missing)} of {n} (first: {missing[0]})")
    timestamps = [written.timestamps[i] for i in range(n)]
    atomic_write_text(folder / "timestamps.txt", "".join(f"{t!r}\n" for t in timestamps))
    poses = gt_poses(dataset)
    if poses is not None:
        rows = poses[:, :3, :].reshape(n, 12)
        atomic_write_text(
            folder / "poses.txt",
            "".join(" ".join(repr(v) for v in r) + "\n" for r in rows.tolist()),
        )
    truth = gt_map(dataset)
    if truth is not None:
        check_class_ids(truth.classes, drive_taxonomy(dataset, taxonomy), "ground truth map")
        write_ground_truth(folder, truth)
    write_meta(
        folder,
        num_frames=n,
        calibration=written.calibration or Calibration(),
        taxonomy=drive_taxonomy(dataset, taxonomy),
        contents={
            "poses": poses is not None,
            "images": written.images,
            "perception": written.perception,
            "labels": written.labels,
            "ground_truth": truth is not None,
        },
        source=source,
        time_origin_s=time_origin(dataset),
    )


def write_drive(
    dataset: Dataset,
    out: str | Path,
    *,
    perception: bool = True,
    labels: bool = True,
    taxonomy: ClassTaxonomy | None = None,
    source: Mapping[str, Any] | None = None,
    progress: Callable[[int], None] | None = None,
    logits_dtype: type = np.float16,
    compress_perception: bool = False,
    overwrite: bool = False,
) -> Path:
    """Write ``dataset`` as an ``uplam-drive`` folder at ``out``; returns the folder.

    Writes every frame, the dataset's ``gt_poses``, ``gt_map`` and ``time_origin_s`` if it
    has them, and per
    camera the ground-truth label images when the dataset has ``labels(index, camera)`` and
    ``labels`` is true. ``progress(i)`` is called after each frame. ``out`` must be empty or
    absent; ``overwrite`` replaces an existing drive (:func:`prepare_drive_folder`).

    ``taxonomy``: the classes meta.json declares (the ids of the perception channels, label
    images and ground truth). None (the default) means the dataset's own ``taxonomy`` when it
    has one (a :class:`FolderDataset` keeps its meta.json's classes), else the paper's four.
    With ``perception``, a frame whose perception has another number of channels is refused
    (ValueError naming the frame and camera): the first frame is checked before anything is
    written or an existing drive is replaced. Label images and the ground-truth map whose
    class ids are neither classes of the taxonomy nor void are refused too, before meta.json.
    """
    tax = drive_taxonomy(dataset, taxonomy)
    first: dict[int, Frame] = {}
    check_drive_folder(out, overwrite=overwrite)  # a refused folder before reading a frame
    if perception and len(dataset) > 0:
        first[0] = dataset[0]
        check_frame_perception(first[0], tax)
    folder = prepare_drive_folder(out, overwrite=overwrite)
    written = write_frames(
        dataset,
        folder,
        range(len(dataset)),
        perception=perception,
        labels=labels,
        logits_dtype=logits_dtype,
        compress_perception=compress_perception,
        progress=progress,
        taxonomy=tax,
        prefetched=first,
    )
    finish_drive(folder, dataset, written, taxonomy=tax, source=source)
    return folder


_DRIVE_ENTRIES = (
    "lidar",
    "images",
    "perception",
    "labels",
    "instances",
    "ground_truth",
    "poses.txt",
    "timestamps.txt",
    "config.yaml",
)


def _remove_drive(folder: Path) -> None:
    """Delete the files of the uplam drive at ``folder`` (meta.json first), nothing else (and
    the temporary files an interrupted write left)."""
    (folder / "meta.json").unlink(missing_ok=True)
    for leftover in folder.glob(".*.tmp"):
        if leftover.is_file():
            leftover.unlink()
    for entry in _DRIVE_ENTRIES:
        path = folder / entry
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()


# ---------------------------------------------------------------------------------------------
# reading


def _read_text_rows(path: Path, columns: int, rows: int) -> np.ndarray:
    limit = TEXT_MAX_BYTES_EXTRA + rows * columns * TEXT_MAX_BYTES_PER_NUMBER
    try:
        text = read_regular_text(path, limit, f"{path.name} of {rows} rows", DriveFormatError)
    except FileNotFoundError:
        raise DriveFormatError(f"{path}: file is missing") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DriveFormatError(f"{path}: cannot be read ({exc})") from exc
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if len(lines) != rows:
        raise DriveFormatError(f"{path}: expected {rows} lines, got {len(lines)}")
    out = np.empty((rows, columns), dtype=np.float64)
    for k, line in enumerate(lines):
        parts = line.split()
        if len(parts) != columns:
            raise DriveFormatError(
                f"{path}: line {k + 1}: expected {columns} numbers, got {len(parts)}"
            )
        try:
            out[k] = decimal_numbers(parts)
        except ValueError as exc:
            raise DriveFormatError(f"{path}: line {k + 1}: {exc}") from exc
    if not np.all(np.isfinite(out)):
        raise DriveFormatError(f"{path}: contains NaN or inf")
    return out


class FolderDataset:
    """A drive in the ``uplam-drive`` folder format (module docstring, docs/dataset-format.md).

    Frames are read lazily. ``gt_poses`` ((N, 4, 4) float64 world <- vehicle) and ``gt_map``
    are None where the folder has no poses.txt / ground_truth; ``labels(i, camera)`` exists
    when the folder has label images; ``time_origin_s`` is meta.json's key of that name (where
    timestamps.txt's 0 lies on a clock common to all drives) or None.
    ``load_perception=False`` skips the perception files. Malformed, missing or truncated
    files raise :class:`DriveFormatError` naming the file.

    ``perception_warnings``: what :func:`~uplam.data.perception_image.logits_findings` found
    in the first ``logits`` array read (e.g. probabilities stored as logits), each as
    ``"perception/<camera>/NNNNNN.npz: ..."`` (relative to the drive) and logged once as a
    warning; empty until a perception file is read, and when the logits look right.
    """

    name: ClassVar[str] = "synthetic-folder"

    @classmethod
    def detect(cls, path: Path) -> bool:
        """A folder whose meta.json says this format, a broken meta.json beside a lidar/
        folder, or an unfinished drive (:func:`is_unfinished_drive`); the last two are claimed
        so that opening them says what is wrong."""
        meta = Path(path) / "meta.json"
        if not meta.exists():
            return is_unfinished_drive(path)
        try:
            data = read_meta_json(meta)
        except (OSError, DriveFormatError):
            return (Path(path) / "lidar").is_dir()
        if not isinstance(data, dict):
            return (Path(path) / "lidar").is_dir()
        declared = data.get("format")
        return declared == FORMAT_NAME or (declared is None and (Path(path) / "lidar").is_dir())

    def __init__(self, path: str | Path, *, load_perception: bool = True) -> None:
        self.path = Path(path)
        meta_path = self.path / "meta.json"
        if not self.path.is_dir():
            raise DriveFormatError(f"{self.path}: not a folder")
        try:
            meta = read_meta_json(meta_path)
        except FileNotFoundError:
            if is_unfinished_drive(self.path):
                raise DriveFormatError(
                    f"{self.path}: an unfinished drive (its meta.json, written last, is missing: "
                    "the write was interrupted); write it again, e.g. uplam simulate --overwrite"
                ) from None
            raise DriveFormatError(
                f"{meta_path}: file is missing (not an uplam drive, or an unfinished write)"
            ) from None
        except OSError as exc:
            raise DriveFormatError(f"{meta_path}: cannot read ({exc.strerror or exc})") from exc
        if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
            raise DriveFormatError(f"{meta_path}: 'format' must be {FORMAT_NAME!r}")
        version = meta.get("version")
        if (
            not isinstance(version, int)
            or isinstance(version, bool)
            or not 1 <= version <= FORMAT_VERSION
        ):
            raise DriveFormatError(
                f"{meta_path}: unsupported version {version!r} "
                f"(this uplam reads 1..{FORMAT_VERSION})"
            )
        try:
            self.num_frames = as_integer(meta["num_frames"], "num_frames")
            self.calibration = Calibration.from_dict(meta["calibration"])
            self.lidar_columns = tuple(str(c) for c in meta["lidar"]["columns"])
            lidar_dtype = meta["lidar"].get("dtype", "float32")
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise DriveFormatError(f"{meta_path}: missing or invalid field ({exc})") from exc
        if not isinstance(lidar_dtype, str) or lidar_dtype not in LIDAR_DTYPES:
            raise DriveFormatError(
                f"{meta_path}: lidar dtype {lidar_dtype!r} is not supported "
                f"(expected one of {', '.join(LIDAR_DTYPES)})"
            )
        self.lidar_dtype = np.dtype(LIDAR_DTYPES[lidar_dtype])
        if self.num_frames < 0:
            raise DriveFormatError(f"{meta_path}: num_frames must be >= 0")
        if len(self.lidar_columns) < 3 or self.lidar_columns[:3] != ("x", "y", "z"):
            raise DriveFormatError(f"{meta_path}: lidar columns must start with x, y, z")
        lidar_frame = meta["lidar"].get("frame", "lidar")
        if lidar_frame != "lidar":
            raise DriveFormatError(
                f"{meta_path}: lidar frame {lidar_frame!r} is not supported: scans are in the "
                "LiDAR frame ('lidar'); for points already in the vehicle frame give "
                "T_vehicle_lidar as the identity and each T_cam_lidar as camera <- vehicle"
            )
        listed = meta.get("cameras")
        if listed is not None and (
            not isinstance(listed, list) or listed != list(self.calibration.camera_names)
        ):
            raise DriveFormatError(
                f"{meta_path}: cameras {listed!r} differ from the calibrated cameras "
                f"{list(self.calibration.camera_names)!r}"
            )
        self.taxonomy = _taxonomy_from_json(meta.get("taxonomy", []), meta_path)
        try:
            # where timestamps.txt's 0 lies on a clock common to all drives (optional)
            self.time_origin_s = as_time_origin(meta.get("time_origin_s"))
        except ValueError as exc:
            raise DriveFormatError(f"{meta_path}: {exc}") from None
        self.meta = meta
        self.load_perception = load_perception
        self.timestamps = _read_text_rows(self.path / "timestamps.txt", 1, self.num_frames)[:, 0]
        steps = np.diff(self.timestamps)
        if np.any(steps <= 0):
            line = int(np.argmax(steps <= 0)) + 2
            raise DriveFormatError(
                f"{self.path / 'timestamps.txt'}: line {line}: timestamps must increase "
                f"({float(self.timestamps[line - 2])!r} then {float(self.timestamps[line - 1])!r})"
            )
        self._poses: np.ndarray | None = None
        if (self.path / "poses.txt").exists():
            rows = _read_text_rows(self.path / "poses.txt", 12, self.num_frames)
            poses = np.tile(np.eye(4), (self.num_frames, 1, 1))
            poses[:, :3, :] = rows.reshape(-1, 3, 4)
            for i, pose in enumerate(poses):
                try:
                    as_pose(pose, "pose")
                except ValueError as exc:
                    where = f"{self.path / 'poses.txt'}: line {i + 1}"
                    raise DriveFormatError(f"{where}: {exc}") from None
            self._poses = poses
        missing = []
        for i in range(self.num_frames):
            scan = self.path / "lidar" / f"{frame_name(i)}.bin"
            try:
                # a FIFO or device is refused as what it is, not counted as missing
                check_regular(scan, DriveFormatError)
            except OSError:
                missing.append(frame_name(i))
        if missing:
            raise DriveFormatError(
                f"{self.path / 'lidar'}: {len(missing)} of {self.num_frames} scans are missing "
                f"(first: {missing[0]}.bin)"
            )
        self._gt_map: GroundTruthMap | None = None
        self._gt_loaded = False
        self.perception_warnings: list[str] = []
        self._logits_checked = False

    # Dataset protocol -----------------------------------------------------------------------
    def __len__(self) -> int:
        return self.num_frames

    @property
    def gt_poses(self) -> np.ndarray | None:
        return None if self._poses is None else self._poses.copy()

    @property
    def gt_map(self) -> GroundTruthMap | None:
        if not self._gt_loaded:
            self._gt_map = self._read_ground_truth()
            self._gt_loaded = True
        return self._gt_map

    @property
    def camera_names(self) -> tuple[str, ...]:
        return self.calibration.camera_names

    def _index(self, index: int) -> int:
        return sequence_index(index, self.num_frames, "a drive folder")

    def read_points(self, index: int) -> np.ndarray:
        """(N, C) float32 LiDAR points of frame ``index``."""
        i = self._index(index)
        path = self.path / "lidar" / f"{frame_name(i)}.bin"
        row = self.lidar_dtype.itemsize * len(self.lidar_columns)
        try:
            raw = read_regular_bytes(path, MAX_SCAN_POINTS * row, "LiDAR scan", DriveFormatError)
        except FileNotFoundError:
            raise DriveFormatError(f"{path}: file is missing") from None
        except OSError as exc:
            raise DriveFormatError(f"{path}: cannot be read ({exc.strerror or exc})") from None
        if len(raw) % row:
            raise DriveFormatError(
                f"{path}: {len(raw)} bytes is not a whole number of {row}-byte points "
                f"({len(self.lidar_columns)} {self.lidar_dtype.name} columns); the file is "
                "truncated or corrupt"
            )
        values = np.frombuffer(raw, dtype=self.lidar_dtype).reshape(-1, len(self.lidar_columns))
        return values.astype(np.float32)

    def read_perception(self, index: int, camera: str) -> PerceptionImage | None:
        """The stored perception of ``camera`` at frame ``index``, or None if there is none."""
        i = self._index(index)
        cam = self._camera(camera)
        path = self.path / "perception" / camera / f"{frame_name(i)}.npz"
        if not path.exists():
            return None
        shape = (cam.height, cam.width)
        k = self.taxonomy.num_classes
        # the calibration's image size bounds every member before it is decoded; the class
        # axis is free here (the check below names the taxonomy) within a float64 budget
        per_class = MemberSpec(
            shape=(*shape, None), kinds="f", max_bytes=cam.height * cam.width * k * 8
        )
        per_pixel = MemberSpec(shape=shape, kinds=NUMERIC_KINDS)
        data = _read_npz(
            path,
            ("logits", "alpha", "valid", "instance"),
            {"logits": per_class, "alpha": per_class, "valid": per_pixel, "instance": per_pixel},
        )
        valid = data.get("valid")
        instance = data.get("instance")
        try:
            if valid is not None and valid.shape != shape:
                raise ValueError(f"valid: expected shape {shape}, got {valid.shape}")
            if instance is not None and instance.shape != shape:
                raise ValueError(f"instance: expected shape {shape}, got {instance.shape}")
            inst = None if instance is None else as_array(instance, "instance", shape, np.int32)
            mask = None if valid is None else as_array(valid, "valid", shape, np.bool_)
            builders = {
                "logits": lambda a: PerceptionImage.from_logits(a, inst, valid=mask),
                "alpha": lambda a: PerceptionImage.from_evidence(a, inst, mask),
            }
            for key, build in builders.items():
                if key not in data:
                    continue
                arr = data[key]
                if arr.dtype.kind != "f":
                    raise ValueError(f"{key}: expected a float array, got {arr.dtype}")
                if arr.ndim != 3 or arr.shape[:2] != shape:
                    raise ValueError(f"{key}: expected shape {(*shape, 'K')}, got {arr.shape}")
                if arr.shape[2] != k:
                    raise ValueError(
                        f"{key}: {arr.shape[2]} channels, the drive's taxonomy has {k} "
                        f"classes ({', '.join(self.taxonomy.names)})"
                    )
                if key == "logits" and not self._logits_checked:
                    self._check_logits(path, arr)
                return build(as_array(arr, key, (*shape, None), np.float32))
        except ValueError as exc:
            raise DriveFormatError(f"{path}: {exc}") from exc
        raise DriveFormatError(f"{path}: needs an array 'logits' or 'alpha'")

    def _check_logits(self, path: Path, logits: np.ndarray) -> None:
        """Look once per drive for logits that are something else (:func:`logits_findings`):
        a drive's files come from one network, and the check costs a few passes."""
        # set first: frames read in parallel check (and warn) once, not once per thread
        self._logits_checked = True
        where = path.relative_to(self.path).as_posix()
        for finding in logits_findings(logits):
            self.perception_warnings.append(f"{where}: {finding}")
            logger.warning("%s: %s", path, finding)

    def read_image(self, index: int, camera: str) -> np.ndarray | None:
        i = self._index(index)
        cam = self._camera(camera)
        path = self.path / "images" / camera / f"{frame_name(i)}.png"
        if not path.exists():
            return None
        return _read_png(path, "RGB", (cam.height, cam.width, 3))

    def _camera(self, camera: str) -> CameraCalibration:
        try:
            return self.calibration.cameras[camera]
        except KeyError:
            raise KeyError(
                f"unknown camera {camera!r}; this drive has {', '.join(self.camera_names)}"
            ) from None

    def __getitem__(self, index: int) -> Frame:
        i = self._index(index)
        images: dict[str, np.ndarray] = {}
        perception: dict[str, PerceptionImage] = {}
        for cam in self.camera_names:
            img = self.read_image(i, cam)
            if img is not None:
                images[cam] = img
            if self.load_perception:
                per = self.read_perception(i, cam)
                if per is not None:
                    perception[cam] = per
        return Frame(
            index=i,
            timestamp=float(self.timestamps[i]),
            points=self.read_points(i),
            calibration=self.calibration,
            images=images,
            perception=perception,
            pose_world_vehicle=None if self._poses is None else self._poses[i],
        )

    def has_labels(self, camera: str) -> bool:
        return (self.path / "labels" / camera).is_dir()

    def labels(self, index: int, camera: str) -> tuple[np.ndarray, np.ndarray]:
        """Ground-truth label images of ``camera`` at frame ``index``: classes (H, W) uint8
        (255 = void) and instances (H, W) int32 (0 = none). Raises KeyError if the folder
        has no label images for that camera."""
        i = self._index(index)
        cam = self._camera(camera)
        if not self.has_labels(camera):
            raise KeyError(f"{self.path}: no label images for camera {camera!r}")
        shape = (cam.height, cam.width)
        classes = _read_png(self.path / "labels" / camera / f"{frame_name(i)}.png", "L", shape)
        inst_path = self.path / "instances" / camera / f"{frame_name(i)}.png"
        instances = (
            _read_png(inst_path, "I;16", shape).astype(np.int32)
            if inst_path.exists()
            else np.zeros(shape, dtype=np.int32)
        )
        return classes.astype(np.uint8), instances

    def _read_ground_truth(self) -> GroundTruthMap | None:
        folder = self.path / "ground_truth"
        map_path = folder / "map.npz"
        if not map_path.exists():
            return None
        # the window first: it sets the shape every layer must declare before it is decoded
        head = _read_npz(
            map_path,
            ("window", "resolution"),
            {"window": MemberSpec(shape=(4,), kinds="iu"), "resolution": MemberSpec(shape=())},
        )
        try:
            ix0, iy0, nx, ny = (int(v) for v in head["window"])
            window = GridWindow(ix0, iy0, nx, ny, float(head["resolution"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise DriveFormatError(f"{map_path}: invalid ground-truth map ({exc})") from exc
        if nx * ny > GT_MAX_CELLS:
            raise DriveFormatError(
                f"{map_path}: invalid ground-truth map (window of {nx} x {ny} cells, more than "
                f"{GT_MAX_CELLS}: its dense layers would take {6 * nx * ny / 2**30:.0f} GiB)"
            )
        layer = MemberSpec(shape=(ny, nx), kinds=NUMERIC_KINDS, max_bytes=8 * nx * ny)
        data = _read_npz(
            map_path,
            ("classes", "instances", "known"),
            {"classes": layer, "instances": layer, "known": layer},
        )
        try:
            landmarks = self._read_landmarks(folder / "landmarks.csv")
            k = self.taxonomy.num_classes
            classes = np.asarray(data["classes"])
            stray = classes[(classes >= k) & (classes != VOID_ID)]
            if stray.size:
                raise ValueError(
                    f"classes: class id {int(stray.min())}, the drive's taxonomy has {k} classes "
                    f"(ids 0..{k - 1}, {VOID_ID} = background)"
                )
            if np.asarray(data["instances"]).min(initial=0) < 0:
                raise ValueError("instances: ids must be >= 0 (0 = none)")
            return GroundTruthMap(
                window=window,
                classes=data["classes"],
                instances=data["instances"],
                # drives written before the "known" layer: everything is labelled
                known=data["known"] if "known" in data else np.ones((ny, nx), dtype=bool),
                landmarks=landmarks,
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise DriveFormatError(f"{map_path}: invalid ground-truth map ({exc})") from exc
        except MemoryError:
            raise DriveFormatError(
                f"{map_path}: the ground-truth window of {nx} x {ny} cells does not fit in memory"
            ) from None

    @staticmethod
    def _read_landmarks(path: Path) -> LandmarkTable:
        if not path.exists():
            return LandmarkTable.empty()
        try:
            text = read_regular_text(path, LANDMARKS_MAX_BYTES, "landmark table", DriveFormatError)
        except OSError as exc:
            raise DriveFormatError(f"{path}: cannot be read ({exc.strerror or exc})") from None
        except UnicodeDecodeError as exc:
            raise DriveFormatError(f"{path}: invalid landmark table ({exc})") from exc
        try:
            # the text keeps its line endings, as newline="" would (quoted fields may hold any)
            rows = list(csv.DictReader(io.StringIO(text)))
            return LandmarkTable(
                ids=np.array([int(r["id"]) for r in rows], dtype=np.int64),
                class_ids=np.array([int(r["class_id"]) for r in rows], dtype=np.uint8),
                centers=np.array(
                    [[float(r["x"]), float(r["y"]), float(r["z"])] for r in rows], dtype=np.float64
                ).reshape(-1, 3),
                observations=np.array([int(r["observations"]) for r in rows], dtype=np.int64),
            )
        except (KeyError, TypeError, ValueError, OverflowError, csv.Error) as exc:
            # OverflowError: an id beyond int64 or a class id beyond uint8
            raise DriveFormatError(f"{path}: invalid landmark table ({exc})") from exc
