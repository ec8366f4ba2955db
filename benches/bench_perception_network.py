"""Benchmark: the evidential panoptic network's training step and inference throughput.

Usage: python benches/bench_perception_network.py [--height H] [--width W] [--batch B]
       [--device cpu|cuda] [--threads N] [--repeats R] [--json]

Measures, for the default network of ``uplam.config.training.NetworkConfig`` (or the sizes
given): parameters, one SGD training step (forward, loss, backward, update) on a batch of
B x 3 x H x W, and inference images per second through ``EvidentialSegmenter.predict``
(network, resizing, instance grouping, PerceptionImage) at H x W. Prints one line per figure
and, with ``--json``, a last line with one JSON object. Timings are the best of R repeats.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from timing import best_time
from uplam.classes import PAPER_TAXONOMY
from uplam.config.training import NetworkConfig, TrainingConfig
from uplam.perception.checkpoint import CheckpointMeta
from uplam.perception.inference import EvidentialSegmenter
from uplam.perception.loss import LossWeights, panoptic_loss
from uplam.perception.model import EvidentialPanopticNet


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--base-width", type=int, default=NetworkConfig().base_width)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    net_cfg = NetworkConfig(base_width=args.base_width)
    torch.manual_seed(0)
    dev = torch.device(args.device)
    model = EvidentialPanopticNet(PAPER_TAXONOMY.num_classes, net_cfg).to(dev)
    b, h, w = args.batch, args.height, args.width
    rng = np.random.default_rng(0)
    x = torch.randn(b, 3, h, w, device=dev)
    batch = {
        "target": torch.from_numpy(rng.integers(-1, 5, (b, h, w))).to(dev),
        "heatmap": torch.rand(b, 1, h, w, device=dev),
        "offsets": torch.randn(b, 2, h, w, device=dev),
        "offset_mask": torch.rand(b, 1, h, w, device=dev) < 0.05,
    }
    opt = torch.optim.SGD(model.parameters(), lr=1e-3, momentum=0.9)
    weights = LossWeights()

    def step() -> None:
        terms = panoptic_loss(model(x), batch, epoch=50, weights=weights)
        opt.zero_grad()
        terms["total"].backward()
        opt.step()
        if dev.type == "cuda":
            torch.cuda.synchronize()

    model.train()
    t_step = best_time(step, args.repeats)
    meta = CheckpointMeta.from_training(PAPER_TAXONOMY, TrainingConfig(network=net_cfg))
    seg = EvidentialSegmenter(model, meta, dev)
    images = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(b)]
    t_infer = best_time(lambda: seg.predict(images, batch_size=b), args.repeats)
    results = {
        "device": str(dev),
        "threads": torch.get_num_threads(),
        "height": h,
        "width": w,
        "batch": b,
        "parameters": model.num_parameters(),
        "train_step_s": t_step,
        "train_images_per_s": b / t_step,
        "infer_images_per_s": b / t_infer,
    }
    print(
        f"network        {results['parameters']:,} parameters, device {dev}, threads "
        f"{results['threads']}"
    )
    print(
        f"train step     {t_step * 1e3:8.1f} ms per batch of {b} x {h}x{w} "
        f"({b / t_step:.1f} images/s)"
    )
    print(f"inference      {b / t_infer:8.1f} images/s at {h}x{w} (incl. grouping)")
    if args.json:
        print(json.dumps(results))


if __name__ == "__main__":
    main()
