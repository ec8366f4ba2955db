"""ESPNetv2 (Mehta et al. 2019) for semantic segmentation, width scale s = 2.0.

The architecture of the paper and its public segmentation model, written so that its
parameter names and shapes load the Cityscapes checkpoint (20 channels: the 19 Cityscapes
train ids, then background) with ``strict=True``:

- encoder (EESPNet, channels 32 / 128 / 256 / 512 at 1/2 / 1/4 / 1/8 / 1/16): a stride-2 conv,
  then three strided down-samplers (average pooling concatenated with a strided EESP unit,
  plus a "input reinforcement" shortcut from the image pooled to that size), with 3 EESP
  units at 1/8 and 7 at 1/16. An EESP unit: grouped 1x1 reduction (4 groups), 4 depth-wise
  dilated 3x3 branches fused hierarchically (each adds the previous), BN + PReLU, grouped 1x1
  expansion, residual add, PReLU. Branch dilations follow the receptive-field limits
  13 / 11 / 9 / 7 of the paper: (1, 2, 3, 4) except in the 1/16 units, (1, 1, 2, 3).
- decoder: an efficient pyramid pooling module (EPP: projection to 10 channels, depth-wise
  3x3 at scales 2, 1.5, 1, 0.5, 0.1 of the map, BN + PReLU, channel shuffle, grouped 3x3,
  1x1) at each of 1/16, 1/8, 1/4, 1/2, with bilinear x2 up-sampling in between; each level
  adds the encoder features of that level through an "efficient point-wise conv" (grouped
  3x3 gated by a global-pool sigmoid). The last EPP outputs the class logits, which are
  bilinearly resized to the input size (align_corners=True).

Batch norms use PyTorch's default eps = 1e-5. Input: (B, 3, H, W) RGB scaled to [0, 1] and
normalized with the ImageNet mean/std; H and W multiples of 16 (trained at 1024x512).
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F  # noqa: N812 (the usual name)

CHANNELS = (32, 128, 256, 512)  # s = 2.0
UNITS_AT_EIGHTH = 3
UNITS_AT_SIXTEENTH = 7
BRANCHES = 4
PYRAMID_SCALES = (2.0, 1.5, 1.0, 0.5, 0.1)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def branch_dilations(receptive_limit: int, branches: int = BRANCHES) -> list[int]:
    """Dilations of an EESP unit: kernel sizes 3, 5, 7, ... capped at the limit (else 3),
    sorted; an effective kernel size k is a dilated 3x3 with dilation (k - 1) / 2."""
    sizes = sorted(3 + 2 * i if 3 + 2 * i <= receptive_limit else 3 for i in range(branches))
    return [(k - 1) // 2 for k in sizes]


class ConvBnAct(nn.Module):
    """conv (``conv``) -> batch norm (``bn``) -> PReLU (``act``); bias-free, 'same' padding."""

    def __init__(
        self, c_in: int, c_out: int, kernel: int, stride: int = 1, groups: int = 1
    ) -> None:
        super().__init__()
        self.conv = nn.Conv2d(
            c_in, c_out, kernel, stride, (kernel - 1) // 2, groups=groups, bias=False
        )
        self.bn = nn.BatchNorm2d(c_out)
        self.act = nn.PReLU(c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(self.conv(x)))


class ConvBn(nn.Module):
    """conv (``conv``) -> batch norm (``bn``)."""

    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, kernel, 1, (kernel - 1) // 2, groups=groups, bias=False)
        self.bn = nn.BatchNorm2d(c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.bn(self.conv(x))


class BnAct(nn.Module):
    """batch norm (``bn``) -> PReLU (``act``)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.bn = nn.BatchNorm2d(channels)
        self.act = nn.PReLU(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(x))


class DepthwiseDilated(nn.Module):
    """Depth-wise dilated 3x3 convolution kept under the attribute name ``conv``."""

    def __init__(self, channels: int, dilation: int, stride: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(
            channels, channels, 3, stride, dilation, dilation, groups=channels, bias=False
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


class EESP(nn.Module):
    """Extremely efficient spatial pyramid unit (reduce, split, transform, merge).

    With ``stride=2`` it is the strided branch of a down-sampler: it returns the expanded
    features before the residual and activation (the down-sampler adds and activates).
    """

    def __init__(self, c_in: int, c_out: int, stride: int, receptive_limit: int) -> None:
        super().__init__()
        width = c_out // BRANCHES
        if width * BRANCHES != c_out:
            raise ValueError(f"EESP: {c_out} output channels do not split into {BRANCHES}")
        self.stride = stride
        self.proj_1x1 = ConvBnAct(c_in, width, 1, groups=BRANCHES)
        self.spp_dw = nn.ModuleList(
            DepthwiseDilated(width, d, stride) for d in branch_dilations(receptive_limit)
        )
        self.conv_1x1_exp = ConvBn(c_out, c_out, 1, groups=BRANCHES)
        self.br_after_cat = BnAct(c_out)
        self.module_act = nn.PReLU(c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        reduced = self.proj_1x1(x)
        outs: list[torch.Tensor] = []
        for branch in self.spp_dw:
            y = branch(reduced)
            outs.append(y if not outs else y + outs[-1])
        expanded = self.conv_1x1_exp(self.br_after_cat(torch.cat(outs, dim=1)))
        if self.stride == 2:
            return expanded
        if expanded.shape == x.shape:
            expanded = expanded + x
        return self.module_act(expanded)


class Downsampler(nn.Module):
    """Halves the resolution: [avg-pool(x), strided EESP(x)] + reinforcement(image), PReLU."""

    def __init__(self, c_in: int, c_out: int, receptive_limit: int) -> None:
        super().__init__()
        self.eesp = EESP(c_in, c_out - c_in, stride=2, receptive_limit=receptive_limit)
        self.inp_reinf = nn.Sequential(ConvBnAct(3, 3, 3), ConvBn(3, c_out, 1))
        self.act = nn.PReLU(c_out)

    def forward(self, x: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
        pooled = F.avg_pool2d(x, 3, stride=2, padding=1)
        out = torch.cat([pooled, self.eesp(x)], dim=1)
        small = image
        while small.shape[-1] > pooled.shape[-1]:
            small = F.avg_pool2d(small, 3, stride=2, padding=1)
        if small.shape[-2:] != pooled.shape[-2:]:
            raise ValueError(f"image of shape {tuple(image.shape)} does not pool to {pooled.shape}")
        return self.act(out + self.inp_reinf(small))


class EESPNetBase(nn.Module):
    """The ESPNetv2 encoder without its classification levels (level5, classifier)."""

    def __init__(self) -> None:
        super().__init__()
        c1, c2, c3, c4 = CHANNELS
        self.level1 = ConvBnAct(3, c1, 3, stride=2)
        self.level2_0 = Downsampler(c1, c2, receptive_limit=13)
        self.level3_0 = Downsampler(c2, c3, receptive_limit=11)
        self.level3 = nn.ModuleList(
            EESP(c3, c3, stride=1, receptive_limit=9) for _ in range(UNITS_AT_EIGHTH)
        )
        self.level4_0 = Downsampler(c3, c4, receptive_limit=9)
        self.level4 = nn.ModuleList(
            EESP(c4, c4, stride=1, receptive_limit=7) for _ in range(UNITS_AT_SIXTEENTH)
        )


class SeqConvBnAct(nn.Module):
    """conv -> batch norm -> PReLU stored as one ``cbr`` Sequential (the decoder's layout)."""

    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int = 1) -> None:
        super().__init__()
        self.cbr = nn.Sequential(
            nn.Conv2d(c_in, c_out, kernel, 1, (kernel - 1) // 2, groups=groups, bias=False),
            nn.BatchNorm2d(c_out),
            nn.PReLU(c_out),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.cbr(x)


class SeqBnAct(nn.Module):
    """batch norm -> PReLU stored as one ``br`` Sequential."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.br = nn.Sequential(nn.BatchNorm2d(channels), nn.PReLU(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.br(x)


class ChannelShuffle(nn.Module):
    def __init__(self, groups: int) -> None:
        super().__init__()
        self.groups = groups

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        return x.view(b, self.groups, c // self.groups, h, w).transpose(1, 2).reshape(b, c, h, w)


class PyramidPool(nn.Module):
    """Efficient pyramid pooling (EPP); ``last=True`` ends in a biased 1x1 conv (the logits)."""

    def __init__(self, c_in: int, proj: int, c_out: int, last: bool = False) -> None:
        super().__init__()
        n = len(PYRAMID_SCALES)
        self.projection_layer = SeqConvBnAct(c_in, proj, 1)
        self.stages = nn.ModuleList(
            nn.Conv2d(proj, proj, 3, 1, 1, groups=proj, bias=False) for _ in PYRAMID_SCALES
        )
        self.merge_layer = nn.Sequential(
            SeqBnAct(proj * n),
            ChannelShuffle(n),
            SeqConvBnAct(proj * n, proj, 3, groups=proj),
            nn.Conv2d(proj, c_out, 1, bias=last),
        )
        self.last = last
        if not last:
            self.br = SeqBnAct(c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.projection_layer(x)
        h, w = x.shape[-2:]
        levels = []
        for scale, stage in zip(PYRAMID_SCALES, self.stages, strict=True):
            size = (max(5, math.ceil(h * scale)), max(5, math.ceil(w * scale)))
            if scale > 1.0:
                y = stage(F.interpolate(x, size, mode="bilinear", align_corners=True))
                y = F.adaptive_avg_pool2d(y, (h, w))
            elif scale < 1.0:
                y = stage(F.adaptive_avg_pool2d(x, size))
                y = F.interpolate(y, (h, w), mode="bilinear", align_corners=True)
            else:
                y = stage(x)
            levels.append(y)
        out = self.merge_layer(torch.cat(levels, dim=1))
        return out if self.last else self.br(out)


class GatedPointwise(nn.Module):
    """Grouped 3x3 (groups = gcd of the channel counts), gated per channel by a sigmoid of a
    1x1 conv of the global average."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.wt_layer = nn.Sequential(
            nn.AdaptiveAvgPool2d(1), nn.Conv2d(c_in, c_out, 1, bias=False), nn.Sigmoid()
        )
        self.expansion_layer = SeqConvBnAct(c_in, c_out, 3, groups=math.gcd(c_in, c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.expansion_layer(x) * self.wt_layer(x)


def _up2(x: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)


class ESPNetv2Segmentation(nn.Module):
    """(B, 3, H, W) normalized RGB -> (B, classes, H, W) logits (Cityscapes: 20 classes)."""

    def __init__(self, classes: int = 20, decoder_base: int = 16) -> None:
        super().__init__()
        c1, c2, c3, c4 = CHANNELS
        self.base_net = EESPNetBase()
        planes = (4 * decoder_base, 3 * decoder_base, 2 * decoder_base)
        proj = min(classes // 2, decoder_base)
        self.bu_dec_l1 = PyramidPool(c4, proj, planes[0])
        self.bu_dec_l2 = PyramidPool(planes[0], proj, planes[1])
        self.bu_dec_l3 = PyramidPool(planes[1], proj, planes[2])
        self.bu_dec_l4 = PyramidPool(planes[2], proj, classes, last=True)
        self.merge_enc_dec_l2 = GatedPointwise(c3, planes[0])
        self.merge_enc_dec_l3 = GatedPointwise(c2, planes[1])
        self.merge_enc_dec_l4 = GatedPointwise(c1, planes[2])
        self.bu_br_l2 = nn.Sequential(nn.BatchNorm2d(planes[0]), nn.PReLU(planes[0]))
        self.bu_br_l3 = nn.Sequential(nn.BatchNorm2d(planes[1]), nn.PReLU(planes[1]))
        self.bu_br_l4 = nn.Sequential(nn.BatchNorm2d(planes[2]), nn.PReLU(planes[2]))

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        if image.shape[-2] % 16 or image.shape[-1] % 16:
            raise ValueError(f"image: H and W must be multiples of 16, got {tuple(image.shape)}")
        base = self.base_net
        half = base.level1(image)
        quarter = base.level2_0(half, image)
        x = base.level3_0(quarter, image)
        for unit in base.level3:
            x = unit(x)
        eighth = x
        x = base.level4_0(eighth, image)
        for unit in base.level4:
            x = unit(x)
        out = self.bu_dec_l1(x)
        out = self.bu_dec_l2(self.bu_br_l2(_up2(out) + self.merge_enc_dec_l2(eighth)))
        out = self.bu_dec_l3(self.bu_br_l3(_up2(out) + self.merge_enc_dec_l3(quarter)))
        out = self.bu_dec_l4(self.bu_br_l4(_up2(out) + self.merge_enc_dec_l4(half)))
        return F.interpolate(out, size=image.shape[-2:], mode="bilinear", align_corners=True)
