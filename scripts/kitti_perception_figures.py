"""Perception and LiDAR overlays on real KITTI frames, and the sanity figures of docs/real-data.md.

Usage (from the repository root, with the torch extra installed):

    python scripts/kitti_perception_figures.py \
        ../shared/data/kitti_raw/2011_09_26/2011_09_26_drive_sfnd_sync \
        --twinlitenet ../shared/weights/twinlitenet_bdd100k_best.pth \
        --espnetv2 ../shared/weights/espnetv2_s2.0_cityscapes_1024x512.pth \
        --frames 0,77 --out docs/images [--json]

For every frame it prints: the drivable fraction in the lower-middle image region (rows
75-100 %, columns 30-70 %) and in the top quarter, marking pixels, sign/light pixels and
instances, the median uncertainty u of valid pixels; it writes ``kitti_overlays.png`` (for
each frame: the perception overlay above the LiDAR points coloured by the class of their
pixel) into ``--out``. With ``--json`` the last line is one JSON object with all figures.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from uplam.classes import PAPER_TAXONOMY, VOID_ID
from uplam.data.perception_image import PerceptionImage
from uplam.datasets.kitti import KittiRawDataset
from uplam.perception.street import StreetPerception

DRIVABLE, MARKING, SIGN, LIGHT = (
    PAPER_TAXONOMY.id_of(n) for n in ("drivable", "marking", "sign", "light")
)


def frame_figures(per: PerceptionImage) -> dict[str, float | int]:
    classes = per.class_map()
    h, w = classes.shape
    lower_middle = classes[int(0.75 * h) :, int(0.3 * w) : int(0.7 * w)]
    sign_ids = np.unique(per.instance[(classes == SIGN) & (per.instance > 0)])
    light_ids = np.unique(per.instance[(classes == LIGHT) & (per.instance > 0)])
    return {
        "drivable_lower_middle": float((lower_middle == DRIVABLE).mean()),
        "drivable_top_quarter": float((classes[: h // 4] == DRIVABLE).mean()),
        "marking_pixels": int((classes == MARKING).sum()),
        "sign_pixels": int((classes == SIGN).sum()),
        "light_pixels": int((classes == LIGHT).sum()),
        "sign_instances": int(sign_ids.size),
        "light_instances": int(light_ids.size),
        "valid_fraction": float(per.valid.mean()),
        "median_u_valid": float(np.median(per.uncertainty[per.valid])) if per.valid.any() else 1.0,
    }


def perception_overlay(image: np.ndarray, per: PerceptionImage) -> Image.Image:
    classes = per.class_map()
    colours = PAPER_TAXONOMY.colorize(classes).astype(np.float32)
    out = image.astype(np.float32)
    valid = classes != VOID_ID
    out[valid] = 0.45 * out[valid] + 0.55 * colours[valid]
    picture = Image.fromarray(out.astype(np.uint8))
    draw = ImageDraw.Draw(picture)
    for inst in np.unique(per.instance[per.instance > 0]):
        rows, cols = np.nonzero(per.instance == inst)
        draw.rectangle(
            [cols.min() - 2, rows.min() - 2, cols.max() + 2, rows.max() + 2],
            outline=(255, 255, 255),
        )
    return picture


def lidar_overlay(
    dataset: KittiRawDataset, index: int, image: np.ndarray, per: PerceptionImage
) -> Image.Image:
    """LiDAR points (range <= 40 m) drawn at their pixel in the colour of that pixel's class
    (grey for void): what the map receives from this frame."""
    points = dataset.load_points(index)
    cam = dataset.calibration.cameras["image_02"]
    uv, depth = cam.project(points)
    keep = (depth > 0) & (np.linalg.norm(points[:, :3], axis=1) <= 40.0)
    keep &= (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
    cols, rows = np.floor(uv[keep]).astype(int).T
    classes = per.class_map()[rows, cols]
    palette = PAPER_TAXONOMY.palette().astype(np.float32)
    palette[VOID_ID] = (150, 150, 150)
    out = (0.35 * image.astype(np.float32)).astype(np.uint8)
    colour = palette[classes].astype(np.uint8)
    for dr in (0, 1):  # 2x2 dots so that the sparse far rows stay visible
        for dc in (0, 1):
            r = np.clip(rows + dr, 0, cam.height - 1)
            c = np.clip(cols + dc, 0, cam.width - 1)
            out[r, c] = colour
    return Image.fromarray(out)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("drive", type=Path)
    parser.add_argument("--twinlitenet", type=Path, required=True)
    parser.add_argument("--espnetv2", type=Path, required=True)
    parser.add_argument("--frames", default="0,77", help="comma-separated indices, or 'all'")
    parser.add_argument("--out", type=Path, default=None, help="folder for kitti_overlays.png")
    parser.add_argument("--overlay-frames", default="0,77")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    dataset = KittiRawDataset(args.drive)
    street = StreetPerception(args.twinlitenet, args.espnetv2)
    frames = (
        range(len(dataset)) if args.frames == "all" else [int(f) for f in args.frames.split(",")]
    )
    overlay_frames = [int(f) for f in args.overlay_frames.split(",")]
    figures: dict[int, dict[str, float | int]] = {}
    tiles: list[Image.Image] = []
    seconds = []
    for i in frames:
        image = dataset.load_image(i)
        start = time.perf_counter()
        per = street.perceive(image)
        seconds.append(time.perf_counter() - start)
        figures[i] = frame_figures(per)
        print(
            f"frame {i:3d}: "
            + ", ".join(
                f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                for k, v in figures[i].items()
            ),
            flush=True,
        )
        if args.out is not None and i in overlay_frames:
            tiles += [perception_overlay(image, per), lidar_overlay(dataset, i, image, per)]
    print(f"perception: {np.mean(seconds):.2f} s per frame (mean of {len(seconds)})")
    if args.out is not None and tiles:
        w, h = tiles[0].size
        half = (w // 2, h // 2)
        sheet = Image.new("RGB", (half[0] * (len(tiles) // 2), half[1] * 2))
        for n, tile in enumerate(tiles):
            frame_no, kind = divmod(n, 2)
            sheet.paste(tile.resize(half, Image.LANCZOS), (frame_no * half[0], kind * half[1]))
        args.out.mkdir(parents=True, exist_ok=True)
        target = args.out / "kitti_overlays.png"
        # 256 colours keep the picture small enough for the docs
        sheet.quantize(256, method=Image.Quantize.MEDIANCUT).save(target, optimize=True)
        print(f"wrote {target} ({target.stat().st_size / 1024:.0f} KiB)")
    if args.json:
        print(json.dumps({"frames": figures, "seconds_per_frame": float(np.mean(seconds))}))


if __name__ == "__main__":
    main()
