"""Training loop of the evidential panoptic network (the ``torch`` extra).

Per epoch t (0-based): learning rate lr_0 * gamma^(number of milestones <= t) (multi-step);
samples in a seeded random order (``numpy.random.default_rng([seed, t])``), each augmented by
its own generator ``default_rng([seed, t, index])`` (so the data are the same with any number
of workers and after a resume); SGD with momentum on the loss of :mod:`uplam.perception.loss`
with lambda_t of epoch t. Every ``val_every_epochs`` epochs (and after the last) the model is
evaluated on the validation samples (:func:`uplam.perception.inference.evaluate_segmentation`).

Run folder layout (``run_dir``)::

    config.yaml                      the resolved configuration
    metrics.jsonl                    one JSON object per epoch: losses, lr, lambda_t, validation
    checkpoints/epoch-NNNN.safetensors (+ .train.safetensors)   every checkpoint_every_epochs
    checkpoints/last.safetensors     (+ .train.safetensors)     after every epoch
    checkpoints/best.safetensors     the best validation mIoU so far
    summary.json                     the final figures
"""

from __future__ import annotations

import json
import math
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader
from torch.utils.data import Dataset as TorchDataset
from tqdm.auto import tqdm

from uplam.classes import PAPER_TAXONOMY, VOID_ID, ClassTaxonomy
from uplam.config.models import UplamConfig
from uplam.config.training import TrainingConfig
from uplam.data.dataset import check_taxonomy
from uplam.io.atomic import atomic_write_text
from uplam.perception.augment import random_scale_crop_flip, resize_sample
from uplam.perception.checkpoint import (
    CheckpointMeta,
    load_checkpoint,
    load_training_state,
    save_checkpoint,
    train_state_path,
)
from uplam.perception.inference import EvidentialSegmenter, evaluate_segmentation, resolve_device
from uplam.perception.loss import LossWeights, kl_weight, panoptic_loss
from uplam.perception.model import EvidentialPanopticNet
from uplam.perception.samples import (
    IGNORE_ID,
    SampleSource,
    SegmentationSample,
    split_trailing,
)
from uplam.perception.targets import instance_targets


def learning_rate(config: TrainingConfig, epoch: int) -> float:
    """Multi-step schedule: lr_0 * gamma^(number of milestones <= epoch)."""
    drops = sum(1 for m in config.lr_milestones if epoch >= m)
    return config.learning_rate * config.lr_gamma**drops


class ResizedSource:
    """``source`` with every sample resized by ``scale``; optionally computed once and kept."""

    def __init__(
        self, source: SampleSource, scale: float, cache: bool = False, progress: bool = False
    ) -> None:
        self._source = source
        self._scale = scale
        self._cache: list[SegmentationSample] | None = None
        if cache:
            self._cache = [
                resize_sample(source[i], scale)
                for i in tqdm(range(len(source)), desc="load samples", disable=not progress)
            ]

    def __len__(self) -> int:
        return len(self._source)

    def __getitem__(self, index: int) -> SegmentationSample:
        if self._cache is not None:
            return self._cache[index]
        return resize_sample(self._source[index], self._scale)


def encode_target(classes: np.ndarray, num_classes: int) -> np.ndarray:
    """uint8 labels -> int64 class index: 0..K-1 classes, K void, -1 ignore."""
    target = classes.astype(np.int64)
    target[classes == VOID_ID] = num_classes
    target[classes == IGNORE_ID] = -1
    return target


class TrainingSamples(TorchDataset):
    """Augmented training tensors of a (resized) source; call :meth:`set_epoch` first."""

    def __init__(
        self, source: SampleSource, config: TrainingConfig, taxonomy: ClassTaxonomy
    ) -> None:
        self.source = source
        self.config = config
        self.taxonomy = taxonomy
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, index: int) -> dict[str, np.ndarray]:
        cfg = self.config
        k = self.taxonomy.num_classes
        sample = self.source[index]
        sample.check_classes(k)
        rng = np.random.default_rng([cfg.seed, self.epoch, index])
        aug = random_scale_crop_flip(
            sample,
            rng,
            (cfg.crop_height, cfg.crop_width),
            (cfg.scale_min, cfg.scale_max),
            cfg.hflip,
        )
        t = instance_targets(
            aug.classes, aug.instances, self.taxonomy.thing_ids, cfg.center_sigma_px
        )
        target = encode_target(aug.classes, k)
        if cfg.class_weights is None:
            weight = np.ones(aug.classes.shape, np.float32)
        else:
            # index -1 (ignore) picks the last entry; those pixels are dropped by the loss
            weight = np.asarray(cfg.class_weights, np.float32)[target]
        small = (t.areas > 0) & (t.areas < cfg.small_instance_area_px)
        weight[small] *= cfg.small_instance_weight
        return {
            "image": aug.image,
            "target": target,
            "pixel_weight": weight,
            "heatmap": t.heatmap[None],
            "offsets": t.offsets,
            "offset_mask": t.offset_mask[None],
        }


def json_safe(value: Any) -> Any:
    """``value`` with NaN and infinities replaced by None (strict JSON has neither)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def _collate(items: list[dict[str, np.ndarray]]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.stack([it[k] for it in items])) for k in items[0]}


def epoch_batches(n: int, batch_size: int, seed: int, epoch: int) -> list[list[int]]:
    """The seeded random batches of one epoch (the last one may be smaller)."""
    order = np.random.default_rng([seed, epoch]).permutation(n)
    return [order[s : s + batch_size].tolist() for s in range(0, n, batch_size)]


@dataclass
class TrainingResult:
    """What a training run produced."""

    run_dir: Path
    last_checkpoint: Path
    best_checkpoint: Path | None
    epochs_completed: int
    history: list[dict[str, Any]] = field(default_factory=list)
    elapsed_s: float = 0.0
    stopped_by_time_budget: bool = False


def _make_optimizer(model: torch.nn.Module, config: TrainingConfig) -> torch.optim.SGD:
    return torch.optim.SGD(
        model.parameters(),
        lr=config.learning_rate,
        momentum=config.momentum,
        weight_decay=config.weight_decay,
    )


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.4f}"


def _finite_or_raise(losses: dict[str, torch.Tensor], epoch: int, step: int) -> None:
    total = float(losses["total"].detach())
    if not math.isfinite(total):
        terms = {k: float(v) for k, v in losses.items()}
        raise FloatingPointError(
            f"training diverged at epoch {epoch}, step {step}: loss terms {terms}; "
            "lower training.learning_rate"
        )


def train(
    config: UplamConfig,
    train_source: SampleSource,
    run_dir: str | Path,
    val_source: SampleSource | None = None,
    device: str = "cpu",
    resume: str | Path | None = None,
    progress: bool = True,
) -> TrainingResult:
    """Train (or resume) the network; see the module docstring for what is written.

    train_source / val_source: labelled samples at their native size (``image_scale`` is
    applied here). Without ``val_source`` the trailing ``val_fraction`` of ``train_source``
    becomes the validation set (none when the fraction is 0). ``resume``: a checkpoint with its
    ``.train.safetensors``; training continues after its epoch with its weights and momentum.
    """
    cfg = config.training
    taxonomy = config.taxonomy()
    # a source that declares its classes (a drive's meta.json, a Mapillary mapping) must have
    # the configuration's: its label ids would be read as other classes
    check_taxonomy(train_source, taxonomy, "train_source")
    if val_source is not None:
        check_taxonomy(val_source, taxonomy, "val_source")
    dev = resolve_device(device)
    run = Path(run_dir)
    (run / "checkpoints").mkdir(parents=True, exist_ok=True)
    config.save_yaml(run / "config.yaml")

    if val_source is None and cfg.val_fraction > 0 and len(train_source) > 1:
        train_source, val_source = split_trailing(train_source, cfg.val_fraction)
    if len(train_source) == 0:
        raise ValueError("no training samples")
    if cfg.class_weights is not None and len(cfg.class_weights) != taxonomy.num_classes + 1:
        raise ValueError(
            f"training.class_weights: expected {taxonomy.num_classes + 1} values (the "
            f"{taxonomy.num_classes} classes, then void), got {len(cfg.class_weights)}"
        )
    train_resized = ResizedSource(train_source, cfg.image_scale, cfg.cache_samples, progress)
    samples = TrainingSamples(train_resized, cfg, taxonomy)
    # validation runs at the labels' native size; caching only avoids re-reading files
    val_cached = (
        ResizedSource(val_source, 1.0, cfg.cache_samples, progress)
        if val_source is not None and len(val_source)
        else None
    )

    torch.manual_seed(cfg.seed)
    model = EvidentialPanopticNet(taxonomy.num_classes, cfg.network).to(dev)
    optimizer = _make_optimizer(model, cfg)
    meta = CheckpointMeta.from_training(taxonomy, cfg)
    start_epoch, step = 0, 0
    history: list[dict[str, Any]] = []
    best_miou = -math.inf
    if resume is not None:
        loaded, loaded_meta = load_checkpoint(resume, dev)
        if loaded_meta.taxonomy != taxonomy:
            raise ValueError(f"resume: {resume} was trained on other classes than the config's")
        if loaded_meta.network != cfg.network:
            raise ValueError(f"resume: {resume} has another network shape than training.network")
        model.load_state_dict(loaded.state_dict())
        load_training_state(resume, model, optimizer, loaded_meta)
        start_epoch, step = loaded_meta.epoch, loaded_meta.global_step
        saved_best = loaded_meta.metrics.get("best_miou")
        best_miou = float(saved_best) if saved_best is not None else -math.inf
    weights = LossWeights(
        kl_max=cfg.kl_weight_max,
        kl_anneal_epochs=cfg.kl_anneal_epochs,
        center=cfg.center_loss_weight,
        offset=cfg.offset_loss_weight,
        form=cfg.evidential_loss,
    )
    mean = torch.tensor(cfg.normalize_mean, device=dev).view(1, 3, 1, 1)
    std = torch.tensor(cfg.normalize_std, device=dev).view(1, 3, 1, 1)

    ckpt_dir = run / "checkpoints"
    last_path = ckpt_dir / "last.safetensors"
    best_path: Path | None = None
    t0 = time.monotonic()
    stopped = False
    epochs_bar = tqdm(
        range(start_epoch, cfg.epochs),
        desc="epochs",
        initial=start_epoch,
        total=cfg.epochs,
        disable=not progress,
    )
    epoch = start_epoch - 1
    for epoch in epochs_bar:
        lr = learning_rate(cfg, epoch)
        for g in optimizer.param_groups:
            g["lr"] = lr
        model.train()
        samples.set_epoch(epoch)
        loader = DataLoader(
            samples,
            batch_sampler=epoch_batches(len(samples), cfg.batch_size, cfg.seed, epoch),
            num_workers=cfg.num_workers,
            collate_fn=_collate,
        )
        sums: dict[str, float] = {}
        n_batches = 0
        for batch in tqdm(loader, desc=f"epoch {epoch}", leave=False, disable=not progress):
            batch = {k: v.to(dev) for k, v in batch.items()}
            x = (batch["image"].permute(0, 3, 1, 2).float() / 255.0 - mean) / std
            losses = panoptic_loss(model(x), batch, epoch, weights)
            _finite_or_raise(losses, epoch, step)
            optimizer.zero_grad(set_to_none=True)
            losses["total"].backward()
            if cfg.grad_clip_norm is not None:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip_norm)
            optimizer.step()
            step += 1
            n_batches += 1
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
        record: dict[str, Any] = {
            "epoch": epoch,
            "lr": lr,
            "kl_lambda": kl_weight(epoch, cfg.kl_weight_max, cfg.kl_anneal_epochs),
            "loss": {k: v / max(n_batches, 1) for k, v in sums.items() if k != "kl_lambda"},
            "elapsed_s": time.monotonic() - t0,
        }
        out_of_time = cfg.time_budget_s is not None and record["elapsed_s"] >= cfg.time_budget_s
        last_epoch = epoch == cfg.epochs - 1 or out_of_time
        meta.epoch, meta.global_step = epoch + 1, step
        if val_cached is not None and ((epoch + 1) % cfg.val_every_epochs == 0 or last_epoch):
            segmenter = EvidentialSegmenter(model, meta, dev)
            record["val"] = evaluate_segmentation(
                segmenter, val_cached, cfg.max_val_images, progress
            )
            model.train()
            miou = record["val"]["miou"]
            if isinstance(miou, float) and not math.isnan(miou) and miou > best_miou:
                best_miou = miou
                record["best"] = True
        record = json_safe(record)
        meta.metrics = {"last": record, "best_miou": best_miou if best_miou > -math.inf else None}
        save_checkpoint(last_path, model, meta, optimizer)
        if record.get("best"):
            best_path = ckpt_dir / "best.safetensors"
            shutil.copyfile(last_path, best_path)
        if (epoch + 1) % cfg.checkpoint_every_epochs == 0 or last_epoch:
            named = ckpt_dir / f"epoch-{epoch + 1:04d}.safetensors"
            shutil.copyfile(last_path, named)
            shutil.copyfile(train_state_path(last_path), train_state_path(named))
        history.append(record)
        with (run / "metrics.jsonl").open("a", encoding="utf-8") as fh:
            fh.write(json.dumps(record) + "\n")
        postfix = {"loss": _fmt(record["loss"].get("total"))}
        if "val" in record:
            v = record["val"]
            postfix["mIoU"] = _fmt(v.get("miou"))
            postfix["AUROC"] = _fmt(v.get("error_auroc"))
            tqdm.write(
                f"epoch {epoch}: loss {_fmt(record['loss'].get('total'))}, val mIoU "
                f"{_fmt(v.get('miou'))}, AUROC(u, wrong) {_fmt(v.get('error_auroc'))}"
            )
        epochs_bar.set_postfix(postfix)
        if out_of_time and epoch < cfg.epochs - 1:
            stopped = True
            tqdm.write(
                f"time budget of {cfg.time_budget_s:.0f} s reached after epoch {epoch}; stopping"
            )
            break
    epochs_bar.close()
    if not last_path.exists():
        # nothing to train (resumed at or past the last epoch): keep the given weights
        save_checkpoint(last_path, model, meta, optimizer)
    result = TrainingResult(
        run_dir=run,
        last_checkpoint=last_path,
        best_checkpoint=best_path,
        epochs_completed=max(epoch + 1, start_epoch),
        history=history,
        elapsed_s=time.monotonic() - t0,
        stopped_by_time_budget=stopped,
    )
    summary = {
        "epochs_completed": result.epochs_completed,
        "global_step": step,
        "elapsed_s": result.elapsed_s,
        "stopped_by_time_budget": stopped,
        "resumed_from": str(resume) if resume is not None else None,
        "parameters": model.num_parameters(),
        "train_samples": len(train_source),
        "val_samples": len(val_source) if val_source is not None else 0,
        "last": history[-1] if history else None,
        "best_miou": best_miou if best_miou > -math.inf else None,
    }
    atomic_write_text(run / "summary.json", json.dumps(json_safe(summary), indent=2) + "\n")
    return result


def open_training_source(
    data: str | Path,
    fmt: str,
    split: str = "training",
    taxonomy: ClassTaxonomy | None = None,
) -> SampleSource:
    """The labelled samples of ``data`` in format ``mapillary-v2`` or ``synthetic``.

    ``taxonomy`` (default: the paper's) is the classes Mapillary labels are mapped to, by
    name with the default label ids of :func:`~uplam.perception.mapillary.mapillary_v2_lut`,
    which cover the paper's classes only (ValueError otherwise; build a
    ``MapillaryVistasV2(..., class_ids=...)`` for others). A synthetic drive carries its own
    classes (its meta.json, the source's ``taxonomy``); :func:`train` compares them.
    """
    if fmt == "mapillary-v2":
        from uplam.perception.mapillary import MapillaryVistasV2

        return MapillaryVistasV2(data, split=split, taxonomy=taxonomy or PAPER_TAXONOMY)
    if fmt == "synthetic":
        from uplam.perception.synthetic_source import open_synthetic_folder

        return open_synthetic_folder(data)
    raise ValueError(f"format: expected mapillary-v2 or synthetic, got {fmt!r}")


FORMATS: Sequence[str] = ("mapillary-v2", "synthetic")
