"""TwinLiteNet (Che et al. 2023): drivable area and lane lines from one ESPNet encoder.

The architecture of the paper, written so that its parameter names and shapes load the public
BDD100K checkpoint with ``strict=True`` (after removing the ``module.`` prefix that
``torch.nn.DataParallel`` adds):

- encoder (ESPNet-C with p = 2, q = 3): a stride-2 conv to 16 channels, concatenated with the
  image pooled to the same size (19 channels); an ESP down-sampler to 64 channels at 1/4 and two
  residual ESP blocks; concatenation with the down-sampler output and the image at 1/4
  (131 channels); an ESP down-sampler to 128 channels at 1/8 and three residual ESP blocks;
  concatenation (256) reduced to 32 channels; a position-attention and a channel-attention
  branch (DANet), each followed by a 3x3 conv, summed, then a 1x1 conv.
- two decoders, one per task: three transposed 2x2 convolutions (32 -> 16 -> 8 -> 2 channels)
  back to the input size. Each head gives 2 logits per pixel: (absent, present).

Batch norms use eps = 1e-3 and every activation is a per-channel PReLU, as in the original.
Input: (B, 3, H, W) RGB in [0, 1] (no mean/std), H and W multiples of 8; trained at 640x360.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F  # noqa: N812 (the usual name)

BN_EPS = 1e-3
DILATIONS = (1, 2, 4, 8, 16)


class _Conv(nn.Module):
    """A bias-free convolution kept under the attribute name ``conv``."""

    def __init__(
        self, c_in: int, c_out: int, kernel: int, stride: int = 1, dilation: int = 1
    ) -> None:
        super().__init__()
        pad = (kernel - 1) // 2 * dilation
        self.conv = nn.Conv2d(c_in, c_out, kernel, stride, pad, dilation=dilation, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


class ConvBnAct(nn.Module):
    """conv -> batch norm -> PReLU."""

    def __init__(self, c_in: int, c_out: int, kernel: int, stride: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, kernel, stride, (kernel - 1) // 2, bias=False)
        self.bn = nn.BatchNorm2d(c_out, eps=BN_EPS)
        self.act = nn.PReLU(c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(self.conv(x)))


class BnAct(nn.Module):
    """batch norm -> PReLU."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.bn = nn.BatchNorm2d(channels, eps=BN_EPS)
        self.act = nn.PReLU(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(x))


class _EspBranches(nn.Module):
    """Reduce with ``c1``, then five dilated 3x3 branches ``d1 .. d16`` fused hierarchically
    (each of d4, d8, d16 adds the previous sum; d1 is concatenated as it is)."""

    def __init__(self, c_in: int, c_out: int, reduce_kernel: int, stride: int) -> None:
        super().__init__()
        width = c_out // 5
        first = c_out - 4 * width
        self.c1 = _Conv(c_in, width, reduce_kernel, stride)
        for d in DILATIONS:
            setattr(self, f"d{d}", _Conv(width, first if d == 1 else width, 3, 1, d))

    def branches(self, x: torch.Tensor) -> torch.Tensor:
        reduced = self.c1(x)
        # the branches are attributes d1, d2, ... (the checkpoint's key names), set in __init__
        outs = [self.get_submodule("d1")(reduced)]
        running = None
        for d in DILATIONS[1:]:
            y = getattr(self, f"d{d}")(reduced)
            running = y if running is None else running + y
            outs.append(running)
        return torch.cat(outs, dim=1)


class EspDownsampler(_EspBranches):
    """ESP block with a stride-2 3x3 reduction; halves the resolution."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__(c_in, c_out, reduce_kernel=3, stride=2)
        self.bn = nn.BatchNorm2d(c_out, eps=BN_EPS)
        self.act = nn.PReLU(c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(self.branches(x)))


class EspResidual(_EspBranches):
    """ESP block with a 1x1 reduction and an identity shortcut."""

    def __init__(self, channels: int) -> None:
        super().__init__(channels, channels, reduce_kernel=1, stride=1)
        self.bn = BnAct(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.bn(x + self.branches(x))


class PositionAttention(nn.Module):
    """DANet position attention: every position attends to all others (query/key at C/8)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.query_conv = nn.Conv2d(channels, channels // 8, 1)
        self.key_conv = nn.Conv2d(channels, channels // 8, 1)
        self.value_conv = nn.Conv2d(channels, channels, 1)
        self.gamma = nn.Parameter(torch.zeros(1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        q = self.query_conv(x).flatten(2)  # (B, C/8, HW)
        k = self.key_conv(x).flatten(2)
        v = self.value_conv(x).flatten(2)  # (B, C, HW)
        attention = torch.softmax(q.transpose(1, 2) @ k, dim=-1)  # (B, HW, HW), rows sum to 1
        out = (v @ attention.transpose(1, 2)).view(b, c, h, w)
        return self.gamma * out + x


class ChannelAttention(nn.Module):
    """DANet channel attention (softmax of max-shifted negative Gram matrix)."""

    def __init__(self) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.zeros(1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        flat = x.flatten(2)  # (B, C, HW)
        energy = flat @ flat.transpose(1, 2)  # (B, C, C)
        energy = energy.amax(dim=-1, keepdim=True) - energy
        out = (torch.softmax(energy, dim=-1) @ flat).view(b, c, h, w)
        return self.gamma * out + x


class UpBlock(nn.Module):
    """Transposed 2x2 conv (stride 2) -> batch norm -> PReLU; doubles the resolution."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.deconv = nn.ConvTranspose2d(c_in, c_out, 2, stride=2, bias=False)
        self.bn = nn.BatchNorm2d(c_out, eps=BN_EPS)
        self.act = nn.PReLU(c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(self.deconv(x)))


def _pool_image(image: torch.Tensor, times: int) -> torch.Tensor:
    for _ in range(times):
        image = F.avg_pool2d(image, 3, stride=2, padding=1)
    return image


class TwinLiteEncoder(nn.Module):
    """ESPNet-C encoder with dual attention; (B, 3, H, W) -> (B, 32, H/8, W/8)."""

    def __init__(self, p: int = 2, q: int = 3) -> None:
        super().__init__()
        self.level1 = ConvBnAct(3, 16, 3, 2)
        self.b1 = ConvBnAct(16 + 3, 19, 3)
        self.level2_0 = EspDownsampler(19, 64)
        self.level2 = nn.ModuleList(EspResidual(64) for _ in range(p))
        self.b2 = ConvBnAct(64 + 64 + 3, 131, 3)
        self.level3_0 = EspDownsampler(131, 128)
        self.level3 = nn.ModuleList(EspResidual(128) for _ in range(q))
        self.b3 = ConvBnAct(128 + 128, 32, 3)
        self.sa = PositionAttention(32)
        self.sc = ChannelAttention()
        self.conv_sa = ConvBnAct(32, 32, 3)
        self.conv_sc = ConvBnAct(32, 32, 3)
        self.classifier = ConvBnAct(32, 32, 1)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        half = self.b1(torch.cat([self.level1(image), _pool_image(image, 1)], dim=1))
        down2 = self.level2_0(half)
        x = down2
        for block in self.level2:
            x = block(x)
        quarter = self.b2(torch.cat([x, down2, _pool_image(image, 2)], dim=1))
        down3 = self.level3_0(quarter)
        x = down3
        for block in self.level3:
            x = block(x)
        eighth = self.b3(torch.cat([down3, x], dim=1))
        fused = self.conv_sa(self.sa(eighth)) + self.conv_sc(self.sc(eighth))
        return self.classifier(fused)


class TwinLiteNet(nn.Module):
    """(B, 3, H, W) RGB in [0, 1] -> (drivable (B, 2, H, W), lanes (B, 2, H, W)) logits,
    channel 1 = present."""

    def __init__(self) -> None:
        super().__init__()
        self.encoder = TwinLiteEncoder()
        self.up_1_1 = UpBlock(32, 16)
        self.up_2_1 = UpBlock(16, 8)
        self.classifier_1 = UpBlock(8, 2)
        self.up_1_2 = UpBlock(32, 16)
        self.up_2_2 = UpBlock(16, 8)
        self.classifier_2 = UpBlock(8, 2)

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if image.shape[-2] % 8 or image.shape[-1] % 8:
            raise ValueError(f"image: H and W must be multiples of 8, got {tuple(image.shape)}")
        features = self.encoder(image)
        drivable = self.classifier_1(self.up_2_1(self.up_1_1(features)))
        lanes = self.classifier_2(self.up_2_2(self.up_1_2(features)))
        return drivable, lanes
