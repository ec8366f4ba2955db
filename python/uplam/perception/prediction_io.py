"""Files of ``uplam infer``: one ``.npz`` (no pickle) and colourized PNGs per image.

``<stem>.npz`` (``numpy.savez_compressed``; read with ``np.load(path, allow_pickle=False)`` or
:func:`load_prediction`) holds:

===============  ====================  ===================================================
key              shape, dtype          meaning
===============  ====================  ===================================================
``format``       () str                ``"uplam-perception"``
``version``      () int64              1
``class_names``  (K,) str              class of each evidence channel
``alpha``        (H, W, K) float32     Dirichlet parameters alpha = softplus(o) + 1
``uncertainty``  (H, W) float32        u = K / S, S = sum_k alpha^k, in (0, 1]
``classes``      (H, W) uint8          argmax class, 255 (VOID_ID) where void/invalid
``valid``        (H, W) bool           False where the network answers void
``instance``     (H, W) int32          instance id, 0 = none (sign and light pixels only)
``logits``       (H, W, K + 1) float32 raw semantic logits, void channel last
===============  ====================  ===================================================

PNGs: ``<stem>_classes.png`` (class colours of :mod:`uplam.classes`, void black),
``<stem>_uncertainty.png`` (u on the fixed range [0, 1] through matplotlib's ``inferno``:
black = certain, yellow = u near 1), ``<stem>_instances.png`` (a stable colour per id, 0
black) and, when the input image is given, ``<stem>_overlay.png`` (image and class colours
blended half and half on valid pixels).
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from uplam.classes import ClassTaxonomy
from uplam.data.perception_image import PerceptionImage
from uplam.io.atomic import atomic_write_bytes
from uplam.io.npz import NpzError, read_npz

FORMAT = "uplam-perception"
VERSION = 1


def uncertainty_heatmap(u: np.ndarray) -> np.ndarray:
    """(H, W) u in [0, 1] -> (H, W, 3) uint8 through ``inferno`` on the fixed range [0, 1]."""
    import matplotlib

    cmap = matplotlib.colormaps["inferno"]
    rgba = cmap(np.clip(np.asarray(u, dtype=np.float64), 0.0, 1.0))
    return (rgba[..., :3] * 255.0 + 0.5).astype(np.uint8)


def instance_colors(instance: np.ndarray) -> np.ndarray:
    """(H, W) int ids -> (H, W, 3) uint8; each id a fixed colour (hash of the id), 0 black."""
    ids = np.asarray(instance, dtype=np.int64)
    h = (ids * 2654435761) & 0xFFFFFF
    rgb = np.stack([(h >> 16) & 255, (h >> 8) & 255, h & 255], axis=-1).astype(np.uint8)
    rgb |= 64  # keep colours away from black
    rgb[ids == 0] = 0
    return rgb


def _png_bytes(rgb: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="PNG")
    return buf.getvalue()


def save_prediction(
    out_dir: str | Path,
    stem: str,
    perception: PerceptionImage,
    taxonomy: ClassTaxonomy,
    logits: np.ndarray | None = None,
    image: np.ndarray | None = None,
) -> list[Path]:
    """Write ``<stem>.npz`` and the PNGs into ``out_dir`` (atomically); returns the paths.

    logits: (H, W, K + 1) raw outputs with the void channel (stored when given).
    image: (H, W, 3) uint8 RGB input, for the overlay.
    """
    out = Path(out_dir)
    if perception.num_classes != taxonomy.num_classes:
        raise ValueError(
            f"perception has {perception.num_classes} classes, taxonomy {taxonomy.num_classes}"
        )
    arrays: dict[str, np.ndarray] = {
        "format": np.array(FORMAT),
        "version": np.array(VERSION, dtype=np.int64),
        "class_names": np.array(taxonomy.names),
        "alpha": perception.alpha,
        "uncertainty": perception.uncertainty,
        "classes": perception.class_map(),
        "valid": perception.valid,
        "instance": perception.instance,
    }
    if logits is not None:
        lg = np.asarray(logits, dtype=np.float32)
        if lg.shape != (*perception.alpha.shape[:2], taxonomy.num_classes + 1):
            raise ValueError(f"logits: expected (H, W, K + 1), got {lg.shape}")
        arrays["logits"] = lg
    buf = io.BytesIO()
    # typed as Any: numpy's type annotations would take a key named allow_pickle as that flag
    named: dict[str, Any] = dict(arrays)
    np.savez_compressed(buf, **named)
    paths = [out / f"{stem}.npz"]
    atomic_write_bytes(paths[0], buf.getvalue())
    colors = taxonomy.colorize(arrays["classes"])
    pngs = {
        "classes": colors,
        "uncertainty": uncertainty_heatmap(arrays["uncertainty"]),
        "instances": instance_colors(perception.instance),
    }
    if image is not None:
        img = np.asarray(image, dtype=np.uint8)
        blend = img.astype(np.uint16)
        valid = perception.valid
        blend[valid] = (blend[valid] + colors[valid]) // 2
        pngs["overlay"] = blend.astype(np.uint8)
    for name, rgb in pngs.items():
        p = out / f"{stem}_{name}.png"
        atomic_write_bytes(p, _png_bytes(rgb))
        paths.append(p)
    return paths


def load_prediction(path: str | Path) -> PerceptionImage:
    """Read a ``<stem>.npz`` of :func:`save_prediction` back into a :class:`PerceptionImage`."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"prediction file not found: {p}")
    try:
        arrays = read_npz(p, ("format", "version", "alpha", "instance", "valid", "logits"))
    except NpzError as exc:
        raise ValueError(f"not a readable uplam perception .npz: {exc}") from exc
    missing = [k for k in ("format", "version", "alpha", "instance", "valid") if k not in arrays]
    if missing:
        raise ValueError(f"{p}: not an uplam perception file (missing {missing})")
    if str(arrays["format"]) != FORMAT:
        raise ValueError(f"{p}: not an uplam perception file (format {str(arrays['format'])!r})")
    if int(arrays["version"]) != VERSION:
        raise ValueError(f"{p}: version {int(arrays['version'])}, expected {VERSION}")
    logits = arrays["logits"][..., :-1] if "logits" in arrays else None
    return PerceptionImage(
        alpha=arrays["alpha"], instance=arrays["instance"], valid=arrays["valid"], logits=logits
    )
