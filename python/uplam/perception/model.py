"""The evidential panoptic segmentation network (PyTorch; the ``torch`` extra).

Architecture (sizes from :class:`uplam.config.training.NetworkConfig`):

- Encoder: a stride-2 3x3 stem, then ``num_stages - 1`` stages, each a stride-2 3x3 conv and
  ``blocks_per_stage`` residual blocks (3x3-BN-ReLU-3x3-BN + skip); stage ``i`` has
  ``min(base_width * 2**i, max_width)`` channels at stride ``2**(i + 1)``. The deepest stage
  gets image-level context: its global average, broadcast and fused by a 1x1 conv (the image
  pooling branch of ASPP).
- Decoder: FPN top-down path down to ``decoder_stride`` (4, or 2 for thin structures such as
  lane lines at low resolution) with ``decoder_width`` channels, shared by the heads.
- Heads (3x3 conv ``head_width`` + 1x1 conv, each upsampled bilinearly to the input size):
  semantic logits with K + 1 channels (the K classes, then void); the instance center heatmap
  (1 channel, a sigmoid in [0, 1], regressed with MSE; bounded so that the large heatmap
  weight of Panoptic-DeepLab stays stable under SGD); the center offsets (2 channels,
  (dy, dx) in input pixels), as Panoptic-DeepLab (Cheng et al. 2020).

Evidence: alpha^k = softplus(o^k) + 1 over the K class channels (SPEC 1). See
``docs/perception-network.md`` for how the void channel relates to u.
"""

from __future__ import annotations

import torch
import torch.nn.functional as nnf
from torch import nn

from uplam.config.training import NetworkConfig


class ConvBNReLU(nn.Sequential):
    def __init__(self, c_in: int, c_out: int, stride: int = 1, kernel: int = 3) -> None:
        super().__init__(
            nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=kernel // 2, bias=False),
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True),
        )


class ResidualBlock(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv1 = ConvBNReLU(channels, channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return nnf.relu(x + self.bn2(self.conv2(self.conv1(x))))


class ImagePoolingContext(nn.Module):
    """x + 1x1(concat(x, broadcast(global mean of x)))."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.fuse = ConvBNReLU(2 * channels, channels, kernel=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        g = x.mean(dim=(2, 3), keepdim=True).expand_as(x)
        return x + self.fuse(torch.cat([x, g], dim=1))


class Encoder(nn.Module):
    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        widths = [min(config.base_width * 2**i, config.max_width) for i in range(config.num_stages)]
        self.widths = widths
        stages: list[nn.Module] = [ConvBNReLU(3, widths[0], stride=2)]
        for i in range(1, config.num_stages):
            layers: list[nn.Module] = [ConvBNReLU(widths[i - 1], widths[i], stride=2)]
            layers += [ResidualBlock(widths[i]) for _ in range(config.blocks_per_stage)]
            stages.append(nn.Sequential(*layers))
        self.stages = nn.ModuleList(stages)
        self.context = ImagePoolingContext(widths[-1])

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        features = []
        for stage in self.stages:
            x = stage(x)
            features.append(x)
        features[-1] = self.context(features[-1])
        return features


class FPNDecoder(nn.Module):
    """Top-down fusion of encoder features from the deepest stride down to ``stride``."""

    def __init__(self, widths: list[int], width: int, stride: int = 4) -> None:
        super().__init__()
        # features[i] has stride 2 ** (i + 1); the decoder uses those of stride >= ``stride``
        self.first = {2: 0, 4: 1}[stride]
        used = widths[self.first :]
        self.lateral = nn.ModuleList([nn.Conv2d(c, width, 1, bias=False) for c in used])
        self.smooth = nn.ModuleList([ConvBNReLU(width, width) for _ in used])

    def forward(self, features: list[torch.Tensor]) -> torch.Tensor:
        feats = features[self.first :]
        y = self.smooth[-1](self.lateral[-1](feats[-1]))
        for i in range(len(feats) - 2, -1, -1):
            lat = self.lateral[i](feats[i])
            y = nnf.interpolate(y, size=lat.shape[-2:], mode="bilinear", align_corners=False)
            y = self.smooth[i](lat + y)
        return y


class Head(nn.Sequential):
    def __init__(self, c_in: int, width: int, c_out: int) -> None:
        super().__init__(ConvBNReLU(c_in, width), nn.Conv2d(width, c_out, 1))


class EvidentialPanopticNet(nn.Module):
    """Input (B, 3, H, W) float32 normalized RGB; any H, W >= 1 (padded internally to a
    multiple of the deepest stride). Output dict of (B, C, H, W) float32 tensors:
    ``semantic`` (C = K + 1, void last), ``center`` (C = 1), ``offset`` (C = 2, dy, dx px)."""

    def __init__(self, num_classes: int, config: NetworkConfig | None = None) -> None:
        super().__init__()
        if num_classes < 1:
            raise ValueError(f"num_classes: expected >= 1, got {num_classes}")
        self.config = config or NetworkConfig()
        self.num_classes = int(num_classes)
        self.stride = 2**self.config.num_stages
        self.encoder = Encoder(self.config)
        d = self.config.decoder_width
        self.decoder = FPNDecoder(self.encoder.widths, d, self.config.decoder_stride)
        self.semantic_head = Head(d, self.config.head_width, num_classes + 1)
        self.center_head = Head(d, self.config.head_width, 1)
        self.offset_head = Head(d, self.config.head_width, 2)
        # start the heatmap near 0 everywhere (sigmoid(-4) = 0.018), as most targets are 0
        bias = self.center_head[-1].bias
        if not isinstance(bias, torch.Tensor):  # Head ends in a Conv2d with a bias
            raise TypeError("center head: expected a final convolution with a bias")
        nn.init.constant_(bias, -4.0)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        if x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"input: expected shape (B, 3, H, W), got {tuple(x.shape)}")
        h, w = x.shape[-2:]
        ph = (-h) % self.stride
        pw = (-w) % self.stride
        if ph or pw:
            mode = "reflect" if h > ph and w > pw else "replicate"
            x = nnf.pad(x, (0, pw, 0, ph), mode=mode)
        y = self.decoder(self.encoder(x))
        size = x.shape[-2:]
        out = {
            "semantic": self.semantic_head(y),
            "center": torch.sigmoid(self.center_head(y)),
            "offset": self.offset_head(y),
        }
        out = {
            k: nnf.interpolate(v, size=size, mode="bilinear", align_corners=False)[..., :h, :w]
            for k, v in out.items()
        }
        return out

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
