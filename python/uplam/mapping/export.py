"""Image exports of a map: panoptic PNG, uncertainty PNG, ROS map_server PNG + YAML.

All images show the map from above with +y up and +x right: image row 0 is the window's
largest iy (dense layers are flipped). Pixel = one cell.

- Panoptic PNG: each observed cell in its class colour (``ClassTaxonomy.palette``),
  unobserved cells black (the void colour).
- Uncertainty PNG: u~ (or u for "latest") through the viridis colormap, 0 (certain) dark
  blue to 1 (uniform) yellow; unobserved cells white.
- ROS map_server (``mode: trinary``): a BEV panoptic map is not an occupancy grid, so the
  export states a driving interpretation: cells whose class is in ``free_classes`` (default:
  every stuff class, i.e. drivable and marking) are *free* (254), cells whose class is in
  ``occupied_classes`` (default: every thing class, i.e. sign and light poles) are *occupied*
  (0), unobserved cells and cells with uncertainty above ``max_uncertainty`` are *unknown*
  (205). ``origin`` is the world pose of the lower-left pixel (x = ix0 * res, y = iy0 * res,
  yaw 0); ``occupied_thresh`` 0.65 and ``free_thresh`` 0.1 classify those three values
  unambiguously with ``negate: 0``.
"""

from __future__ import annotations

import io
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import yaml

from uplam.classes import VOID_ID
from uplam.geometry.grid import GridWindow
from uplam.io.atomic import atomic_write_bytes, atomic_write_text
from uplam.mapping.panoptic_map import MapLayers, PanopticMap

ROS_FREE = 254
ROS_OCCUPIED = 0
ROS_UNKNOWN = 205


# rows of the window drawn at a time: a band's dense layers (13 bytes per cell) and its
# temporaries exist only while it is drawn, so a large window costs about its image
BAND_ROWS = 512


def _render_bands(
    panoptic_map: PanopticMap,
    method: str,
    window: GridWindow | None,
    channels: int,
    render: Callable[[MapLayers], np.ndarray],
) -> np.ndarray:
    """(ny, nx) or (ny, nx, channels) uint8 image of ``window``, +y up, drawn band by band:
    ``render`` turns one band's layers (row = iy - band iy0) into its pixels."""
    w = panoptic_map._check_window(window)
    out = np.empty((w.ny, w.nx, channels) if channels else (w.ny, w.nx), np.uint8)
    for start in range(0, w.ny, BAND_ROWS):
        rows = min(BAND_ROWS, w.ny - start)
        band = GridWindow(w.ix0, w.iy0 + start, w.nx, rows, w.resolution)
        top = w.ny - start - rows  # window rows start .. start + rows - 1, flipped
        out[top : top + rows] = render(panoptic_map.layers(method, band, probabilities=False))[::-1]
    return out


def panoptic_image(
    panoptic_map: PanopticMap, method: str = "evidential", window: GridWindow | None = None
) -> np.ndarray:
    """(ny, nx, 3) uint8 RGB of the class layer, +y up."""
    colorize = panoptic_map.taxonomy.colorize
    return _render_bands(panoptic_map, method, window, 3, lambda band: colorize(band.classes))


def uncertainty_image(
    panoptic_map: PanopticMap, method: str = "evidential", window: GridWindow | None = None
) -> np.ndarray:
    """(ny, nx, 3) uint8 RGB of the uncertainty layer (viridis), unobserved white, +y up."""
    from matplotlib import colormaps

    lut = (colormaps["viridis"](np.linspace(0.0, 1.0, 256))[:, :3] * 255).round().astype(np.uint8)

    def render(band: MapLayers) -> np.ndarray:
        rgb = lut[np.clip(np.rint(band.uncertainty * 255), 0, 255).astype(np.uint8)]
        rgb[~band.observed] = 255
        return rgb

    return _render_bands(panoptic_map, method, window, 3, render)


def encode_png(image: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buf, format="PNG")
    return buf.getvalue()


def save_png(path: str | Path, image: np.ndarray) -> Path:
    """Write an (H, W) or (H, W, 3) uint8 image as PNG, atomically."""
    target = Path(path)
    atomic_write_bytes(target, encode_png(image))
    return target


def ros_occupancy(
    panoptic_map: PanopticMap,
    method: str = "evidential",
    window: GridWindow | None = None,
    free_classes: Sequence[str] | None = None,
    occupied_classes: Sequence[str] | None = None,
    max_uncertainty: float | None = None,
) -> np.ndarray:
    """(ny, nx) uint8 map_server image (254 free, 0 occupied, 205 unknown), +y up."""
    tax = panoptic_map.taxonomy
    free = [tax.id_of(n) for n in free_classes] if free_classes is not None else tax.stuff_ids
    occ = (
        [tax.id_of(n) for n in occupied_classes] if occupied_classes is not None else tax.thing_ids
    )
    if set(free) & set(occ):
        raise ValueError("free_classes and occupied_classes overlap")

    def render(band: MapLayers) -> np.ndarray:
        img = np.full(band.classes.shape, ROS_UNKNOWN, np.uint8)
        known = band.classes != VOID_ID
        if max_uncertainty is not None:
            known &= band.uncertainty <= max_uncertainty
        img[known & np.isin(band.classes, free)] = ROS_FREE
        img[known & np.isin(band.classes, occ)] = ROS_OCCUPIED
        return img

    return _render_bands(panoptic_map, method, window, 0, render)


def export_ros_map(
    panoptic_map: PanopticMap,
    yaml_path: str | Path,
    method: str = "evidential",
    window: GridWindow | None = None,
    free_classes: Sequence[str] | None = None,
    occupied_classes: Sequence[str] | None = None,
    max_uncertainty: float | None = None,
) -> tuple[Path, Path]:
    """Write ``<name>.png`` and ``<name>.yaml`` for ROS map_server; returns both paths."""
    ypath = Path(yaml_path)
    png = ypath.with_suffix(".png")
    w = panoptic_map.window() if window is None else window
    img = ros_occupancy(panoptic_map, method, w, free_classes, occupied_classes, max_uncertainty)
    save_png(png, img)
    meta = {
        "image": png.name,
        "mode": "trinary",
        "resolution": float(panoptic_map.resolution),
        # rounded to the nanometer: -41 * 0.1 would print as -4.1000000000000005
        "origin": [round(w.ix0 * w.resolution, 9), round(w.iy0 * w.resolution, 9), 0.0],
        "negate": 0,
        "occupied_thresh": 0.65,
        "free_thresh": 0.1,
    }
    atomic_write_text(ypath, yaml.safe_dump(meta, sort_keys=False))
    return png, ypath
