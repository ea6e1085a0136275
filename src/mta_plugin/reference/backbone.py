"""A small CNN image backbone shared by the six cameras (the reference stack's ``img_backbone``)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from mta_plugin.errors import MTAConfigError, ShapeError

# ImageNet statistics: the usual input normalisation of BEVFormer's ResNet backbones.
_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


def _norm(channels: int) -> nn.GroupNorm:
    # GroupNorm instead of BatchNorm: identical in train and eval mode, and stable at the
    # tiny batches (B x 6 images, B = 1..4) the reference stack trains with.
    return nn.GroupNorm(min(8, channels), channels)


class ImageBackbone(nn.Module):
    """Strided CNN over camera images: ``[N, 3, H, W]`` in [0, 1] → ``[N, C, H/s, W/s]``.

    Each stage is a stride-2 3x3 conv followed by a 3x3 conv (GroupNorm + ReLU after each),
    so the output stride is ``s = 2 ** len(channels)``. A final 1x1 conv maps to
    ``out_channels`` (the BEV head's ``embed_dims``), playing the role of BEVFormer's FPN neck.

    Args:
        channels: width of each stage.
        out_channels: channels of the output feature map.

    Example:
        >>> net = ImageBackbone(channels=(8, 16), out_channels=32)
        >>> net(torch.rand(6, 3, 90, 160)).shape
        torch.Size([6, 32, 23, 40])
    """

    def __init__(self, channels: Sequence[int] = (16, 32, 64), out_channels: int = 64) -> None:
        super().__init__()
        channels = tuple(int(c) for c in channels)
        if not channels or min(channels) < 1 or out_channels < 1:
            raise MTAConfigError(
                "Expected `channels` to be a non-empty list of positive ints and `out_channels` "
                f"a positive int, got channels={channels}, out_channels={out_channels}"
            )
        layers: list[nn.Module] = []
        in_ch = 3
        for ch in channels:
            layers += [
                nn.Conv2d(in_ch, ch, 3, stride=2, padding=1, bias=False),
                _norm(ch),
                nn.ReLU(inplace=True),
                nn.Conv2d(ch, ch, 3, padding=1, bias=False),
                _norm(ch),
                nn.ReLU(inplace=True),
            ]
            in_ch = ch
        self.stages = nn.Sequential(*layers)
        self.neck = nn.Conv2d(in_ch, out_channels, 1)
        self.stride = 2 ** len(channels)
        self.out_channels = out_channels
        self.register_buffer("pixel_mean", torch.tensor(_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Encode a stack of images.

        Args:
            images: float ``[N, 3, H, W]`` with values in [0, 1].

        Returns:
            Feature maps ``[N, out_channels, ceil(H / stride), ceil(W / stride)]``.
        """
        if not torch.jit.is_tracing() and (images.dim() != 4 or images.shape[1] != 3):
            raise ShapeError(
                f"Expected `images` to be [N, 3, H, W], got {tuple(images.shape)}"
            )
        x = (images - self.pixel_mean) / self.pixel_std
        return self.neck(self.stages(x))

    def forward_with_first_stage(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`forward`'s output and the first stage's ``[N, channels[0], ceil(H / 2), ceil(W / 2)]`` (the
        same modules in the same order: the output is :meth:`forward`'s, bitwise)."""
        x = (images - self.pixel_mean) / self.pixel_std
        first = self.stages[:6](x)
        return self.neck(self.stages[6:](first)), first
