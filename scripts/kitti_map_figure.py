"""The README picture of a real map: panoptic and uncertainty layers of a ``uplam map`` run.

Usage: ``python scripts/kitti_map_figure.py RUN_DIR --out docs/images/kitti_map.png``, where
RUN_DIR holds ``map.npz`` (and ``poses_kiss_icp.npy`` when the run used ``--poses
kiss-icp``; its trajectory is drawn). Prints the class shares of the observed cells and the
landmarks.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Patch

from uplam.classes import VOID_ID
from uplam.mapping import PanopticMap


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--method", default="evidential")
    args = parser.parse_args()

    pmap = PanopticMap.load(args.run_dir / "map.npz")
    layers = pmap.layers(args.method, probabilities=False)
    taxonomy = pmap.taxonomy
    observed = layers.observed
    print(f"{int(observed.sum())} observed cells of {pmap.resolution} m")
    for c in taxonomy.classes:
        share = float((layers.classes[observed] == c.id).mean())
        print(f"  {c.name}: {100 * share:.1f} % of observed cells")
    print(f"  void: {100 * float((layers.classes[observed] == VOID_ID).mean()):.1f} %")
    lm = pmap.landmarks
    for i in range(len(lm)):
        x, y, z = lm.centers[i]
        name = taxonomy.names[int(lm.class_ids[i])]
        print(
            f"  landmark {int(lm.ids[i])} {name} at ({x:.2f}, {y:.2f}, {z:.2f}) m, "
            f"{int(lm.observations[i])} observations"
        )

    rgb = taxonomy.colorize(layers.classes).astype(np.float32) / 255.0
    rgb[~observed] = 1.0
    unc = np.ma.masked_where(~observed, layers.uncertainty)
    extent = layers.window.extent
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6), dpi=100, constrained_layout=True)
    axes[0].imshow(rgb, origin="lower", extent=extent, interpolation="nearest")
    axes[0].set_title(f"panoptic BEV map ({args.method}, {pmap.resolution} m cells)")
    handles = [Patch(color=np.array(c.color) / 255.0, label=c.name) for c in taxonomy.classes]
    axes[0].legend(handles=handles, loc="upper left", fontsize=8, framealpha=0.9)
    image = axes[1].imshow(
        unc, origin="lower", extent=extent, cmap="viridis", vmin=0, vmax=1, interpolation="nearest"
    )
    axes[1].set_title("map uncertainty ũ (white: unobserved)")
    fig.colorbar(image, ax=axes[1], shrink=0.85, label="ũ")
    poses_file = args.run_dir / "poses_kiss_icp.npy"
    for ax in axes:
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        if poses_file.is_file():
            poses = np.load(poses_file, allow_pickle=False)
            ax.plot(poses[:, 0, 3], poses[:, 1, 3], color="red", lw=1.5, label="kiss-icp path")
        if len(lm):
            ax.scatter(
                lm.centers[:, 0],
                lm.centers[:, 1],
                s=40,
                facecolors="none",
                edgecolors="black",
                lw=1.0,
            )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out)
    print(f"wrote {args.out} ({args.out.stat().st_size / 1024:.0f} KiB)")


if __name__ == "__main__":
    main()
