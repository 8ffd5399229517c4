"""Building blocks of the perception networks: depthwise-separable convolutions with BatchNorm + ReLU,
residual blocks, and the decoder's upsampling step."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def bn_act(c: int) -> list[nn.Module]:
    """BatchNorm + ReLU after a convolution of ``c`` channels."""
    return [nn.BatchNorm2d(c), nn.ReLU(inplace=True)]


class SepConv(nn.Module):
    """Depthwise 3x3 (optionally strided) + pointwise 1x1, each with BatchNorm + ReLU."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(cin, cin, 3, stride, 1, groups=cin, bias=False), *bn_act(cin),
            nn.Conv2d(cin, cout, 1, bias=False), *bn_act(cout),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x)


class ResSep(nn.Module):
    """Residual block: two depthwise-separable convolutions, identity skip."""

    def __init__(self, c: int, dilation: int = 1):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(c, c, 3, 1, dilation, dilation=dilation, groups=c, bias=False), nn.BatchNorm2d(c),
            nn.Conv2d(c, c, 1, bias=False), *bn_act(c),
            nn.Conv2d(c, c, 3, 1, 1, groups=c, bias=False), nn.BatchNorm2d(c),
            nn.Conv2d(c, c, 1, bias=False), nn.BatchNorm2d(c),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.body(x))


class UpBlock(nn.Module):
    """Bilinear x2 upsampling, concatenation with the skip, 1x1 fuse, one residual block."""

    def __init__(self, cin: int, cskip: int, cout: int):
        super().__init__()
        self.fuse = nn.Sequential(nn.Conv2d(cin + cskip, cout, 1, bias=False), *bn_act(cout))
        self.block = ResSep(cout)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.block(self.fuse(torch.cat([x, skip], 1)))
