"""Training and network configuration of the evidential panoptic segmentation network.

Defaults follow the paper's recipe (SPEC 1) where it states one: 160 epochs, SGD with momentum
0.9, batch 8, multi-step learning rate, random crops 1920 x 1080 (width x height), horizontal
flips, scale 0.5-2.0, and the KL weight rising linearly from 0 to 0.8 at epoch 100. The paper
does not state the learning rate, its milestones, weight decay or the instance-loss weights;
those defaults come from common segmentation practice and Panoptic-DeepLab (center heatmap MSE
weight 200, offset L1 weight 0.01, Gaussian sigma 8 px) and are documented as such.

A CPU-sized run (low resolution, fewer epochs) is a set of overrides, see
``docs/perception-network.md`` ("CPU recipe").
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from uplam.config.base import ConfigModel


class NetworkConfig(ConfigModel):
    """Shape of the network: a small residual encoder, an FPN decoder, three heads.

    Stage ``i`` (0-based) has ``min(base_width * 2**i, max_width)`` channels at stride
    ``2**(i + 1)``; the decoder fuses all stages down to stride 4 with ``decoder_width``
    channels. The defaults (0.63 M parameters) train on a 2-core CPU at low resolution.
    """

    base_width: int = Field(16, ge=4, le=512, description="channels of the first stage")
    max_width: int = Field(128, ge=4, le=2048, description="cap on stage channels")
    num_stages: int = Field(4, ge=2, le=6, description="encoder stages (deepest stride 2**n)")
    blocks_per_stage: int = Field(1, ge=0, le=8, description="residual blocks after each stride")
    decoder_width: int = Field(48, ge=4, le=512, description="channels of the FPN decoder")
    decoder_stride: Literal[2, 4] = Field(
        4, description="finest stride of the decoder and the heads (2: sharper thin structures)"
    )
    head_width: int = Field(32, ge=4, le=512, description="channels of each head's 3x3 conv")


class InstanceGroupingConfig(ConfigModel):
    """Center-heatmap grouping of thing pixels into instances (Panoptic-DeepLab)."""

    center_threshold: float = Field(0.1, gt=0, lt=1, description="keep heatmap peaks above")
    nms_kernel: int = Field(7, ge=1, description="max-pool window of peak suppression (px)")
    max_instances: int = Field(100, ge=1, description="keep at most this many peaks per image")
    min_instance_pixels: int = Field(
        4, ge=1, description="drop grouped instances smaller than this (pixels at output size)"
    )

    @model_validator(mode="after")
    def _odd_kernel(self) -> InstanceGroupingConfig:
        if self.nms_kernel % 2 == 0:
            raise ValueError(f"nms_kernel: expected an odd size, got {self.nms_kernel}")
        return self


class TrainingConfig(ConfigModel):
    """``uplam train``: data pipeline, loss, optimizer, schedule, validation."""

    network: NetworkConfig = Field(default_factory=NetworkConfig)
    grouping: InstanceGroupingConfig = Field(default_factory=InstanceGroupingConfig)

    # schedule and optimizer (SGD with momentum, multi-step learning rate)
    epochs: int = Field(160, ge=1, description="paper: 160")
    batch_size: int = Field(8, ge=1, description="paper: 8")
    learning_rate: float = Field(0.01, gt=0, description="initial SGD learning rate")
    momentum: float = Field(0.9, ge=0, lt=1, description="paper: 0.9")
    weight_decay: float = Field(1e-4, ge=0)
    lr_milestones: list[int] = Field(
        default_factory=lambda: [120, 150], description="epochs at which lr *= lr_gamma"
    )
    lr_gamma: float = Field(0.1, gt=0, le=1)
    grad_clip_norm: float | None = Field(
        10.0, gt=0, description="clip the gradient's global L2 norm (None: no clipping)"
    )

    # loss
    evidential_loss: Literal["mse", "log", "digamma"] = Field(
        "mse",
        description="Sensoy et al. 2018: mse (Bayes risk of squared error, eq. 5), "
        "log (type-II maximum likelihood, eq. 3) or digamma (Bayes risk of cross-entropy, eq. 4)",
    )
    kl_weight_max: float = Field(0.8, ge=0, description="lambda_t reaches this value")
    kl_anneal_epochs: int = Field(100, ge=1, description="lambda_t = max * min(1, epoch / this)")
    center_loss_weight: float = Field(200.0, ge=0, description="heatmap MSE weight")
    offset_loss_weight: float = Field(0.01, ge=0, description="offset L1 weight (pixel units)")
    center_sigma_px: float = Field(8.0, gt=0, description="Gaussian of the center heatmap (px)")
    class_weights: list[float] | None = Field(
        None,
        description="semantic loss weight per class, K + 1 values (the classes, then void); "
        "None: all 1",
    )
    small_instance_weight: float = Field(
        3.0, ge=1, description="semantic loss weight of pixels of small thing instances"
    )
    small_instance_area_px: int = Field(
        4096, ge=0, description="instances below this area (px) are small (64 x 64)"
    )

    # data pipeline; sizes are pixels after ``image_scale``
    image_scale: float = Field(
        1.0, gt=0, le=4, description="resize every image by this factor first (also at inference)"
    )
    crop_height: int = Field(1080, ge=8, description="paper: 1080")
    crop_width: int = Field(1920, ge=8, description="paper: 1920")
    scale_min: float = Field(0.5, gt=0, description="random rescale lower bound (paper: 0.5)")
    scale_max: float = Field(2.0, gt=0, description="random rescale upper bound (paper: 2.0)")
    hflip: bool = Field(True, description="random horizontal flips with probability 0.5")
    normalize_mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    normalize_std: tuple[float, float, float] = (0.229, 0.224, 0.225)
    cache_samples: bool = Field(
        False, description="keep the resized training samples in memory (small datasets)"
    )
    num_workers: int = Field(0, ge=0, description="torch DataLoader worker processes")

    # validation and checkpoints
    val_every_epochs: int = Field(5, ge=1)
    val_fraction: float = Field(
        0.1,
        ge=0,
        lt=1,
        description="without separate validation data: hold out this trailing part of the "
        "training frames (a contiguous block, so neighbouring frames do not leak)",
    )
    max_val_images: int | None = Field(None, ge=1, description="validate on at most this many")
    checkpoint_every_epochs: int = Field(10, ge=1)
    time_budget_s: float | None = Field(
        None,
        gt=0,
        description="stop after the first epoch that ends past this wall time (seconds of "
        "training and validation; loading and caching the samples excluded)",
    )
    seed: int = Field(0, ge=0)

    @model_validator(mode="after")
    def _consistent(self) -> TrainingConfig:
        if self.scale_min > self.scale_max:
            raise ValueError(
                f"scale_min ({self.scale_min}) must not exceed scale_max ({self.scale_max})"
            )
        if self.class_weights is not None and any(w < 0 for w in self.class_weights):
            raise ValueError(f"class_weights: expected values >= 0, got {self.class_weights}")
        if any(m < 1 for m in self.lr_milestones) or self.lr_milestones != sorted(
            self.lr_milestones
        ):
            raise ValueError(
                f"lr_milestones: expected increasing epochs >= 1, got {self.lr_milestones}"
            )
        return self
