"""BEV encoder of the reference stack: a Simple-BEV style geometric lift plus a few conv blocks.

BEVFormer builds its BEV with spatial cross-attention (deformable attention from each BEV query
to the image points its pillar projects to) and temporal self-attention. The reference stack
keeps the geometry and drops the learned sampling: every BEV cell's pillar of
``num_points_in_pillar`` 3D points (ego frame, cell centre at evenly spaced heights) is projected
with ``cam2ego`` and ``intrinsics`` into every camera, the image features are bilinearly sampled
there (``grid_sample``), and at each height the samples are averaged over the cameras in front
of which the point lies inside the image. The heights are kept apart: as in Simple-BEV, the
``num_points_in_pillar`` per-height maps are folded into channels (``[B, Z * C, H, W]``) and
``input_proj`` (a 1x1 conv) maps them to ``embed_dims``. That vertical profile is the lift's
depth cue: along a camera ray every cell samples the same pixels, but only at the object's own
cell do the heights of the object (and not the ground in front of or the sky behind it) project
onto it. Averaging over the heights as well would throw the cue away and
smear each object evenly along its ray. The projected features are added to the learnable BEV
queries and their positional encoding, then refined by ``num_layers`` residual 3x3 conv blocks.
No temporal fusion (``prev_bev``) is done.

Conventions (shared with BEVFormer): BEV row ``i`` runs along ego +y, column ``j`` along ego +x,
flattened index ``i * bev_w + j``; the grid spans ``point_cloud_range``
``(x_min, y_min, z_min, x_max, y_max, z_max)``. Camera frame: x right, y down, z forward;
pixel ``(u, v)`` has its first pixel centre at ``(0, 0)``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from mta_plugin.errors import ShapeError


def bev_pillar_points(
    bev_h: int, bev_w: int, point_cloud_range: Sequence[float], num_points_in_pillar: int
) -> torch.Tensor:
    """Ego-frame 3D points of every BEV cell's pillar.

    Args:
        bev_h: BEV rows (along y).
        bev_w: BEV columns (along x).
        point_cloud_range: ``(x_min, y_min, z_min, x_max, y_max, z_max)`` in metres.
        num_points_in_pillar: heights per cell, evenly spaced cell centres in ``[z_min, z_max]``.

    Returns:
        ``[num_points_in_pillar, bev_h * bev_w, 3]`` points ``(x, y, z)``.

    Example:
        >>> pts = bev_pillar_points(2, 2, (-2.0, -2.0, -1.0, 2.0, 2.0, 1.0), 2)
        >>> pts[:, 1]
        tensor([[ 1.0000, -1.0000, -0.5000],
                [ 1.0000, -1.0000,  0.5000]])
    """
    x0, y0, z0, x1, y1, z1 = (float(v) for v in point_cloud_range)
    xs = x0 + (torch.arange(bev_w, dtype=torch.float32) + 0.5) * (x1 - x0) / bev_w
    ys = y0 + (torch.arange(bev_h, dtype=torch.float32) + 0.5) * (y1 - y0) / bev_h
    zs = z0 + (torch.arange(num_points_in_pillar, dtype=torch.float32) + 0.5) * (
        (z1 - z0) / num_points_in_pillar
    )
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
    plane = torch.stack([grid_x.reshape(-1), grid_y.reshape(-1)], dim=-1)
    plane = plane.expand(num_points_in_pillar, -1, -1)
    heights = zs.view(-1, 1, 1).expand(-1, plane.shape[1], 1)
    return torch.cat([plane, heights], dim=-1)


def project_to_cameras(
    points: torch.Tensor,
    intrinsics: torch.Tensor,
    cam2ego: torch.Tensor,
    image_hw: tuple[int, int],
    min_depth: float = 0.1,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project ego-frame points into every camera.

    Args:
        points: ``[P, 3]`` ego-frame points.
        intrinsics: ``[B, N, 3, 3]`` pinhole matrices of the ``image_hw`` images.
        cam2ego: ``[B, N, 4, 4]`` rigid camera-to-ego transforms.
        image_hw: ``(H, W)`` of the images the intrinsics refer to.
        min_depth: points closer than this (or behind the camera) are invalid.

    Returns:
        ``grid`` ``[B, N, P, 2]``: ``(u, v)`` normalised for ``grid_sample(align_corners=False)``
        (``-1`` and ``1`` are the outer image edges); ``valid`` ``[B, N, P]`` bool: in front of
        the camera and inside the image. Computed in fp32 outside autocast, as BEVFormer's
        ``point_sampling`` (``force_fp32``): in fp16 the pixel coordinates of points near or behind
        a camera overflow (inf), and ``grid_sample`` turns them into NaN features.
    """
    try:
        full_precision = torch.autocast(device_type=points.device.type, enabled=False)
    except RuntimeError:  # a device type autocast does not know
        full_precision = contextlib.nullcontext()
    with full_precision:
        return _project(points.float(), intrinsics.float(), cam2ego.float(), image_hw, min_depth)


def _project(
    points: torch.Tensor,
    intrinsics: torch.Tensor,
    cam2ego: torch.Tensor,
    image_hw: tuple[int, int],
    min_depth: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    rotation = cam2ego[..., :3, :3]
    translation = cam2ego[..., :3, 3]
    offset = points.view(1, 1, -1, 3) - translation.unsqueeze(2)
    # Rigid inverse: p_cam = R^T (p_ego - t); as row vectors that is (p_ego - t) @ R.
    cam_points = offset @ rotation
    pixels = cam_points @ intrinsics.transpose(-1, -2)
    depth = pixels[..., 2]
    uv = pixels[..., :2] / depth.clamp_min(min_depth).unsqueeze(-1)
    height, width = image_hw
    # per-axis division instead of a [w, h] tensor: the same arithmetic, and no traced constant in ONNX export
    grid = torch.stack(((uv[..., 0] + 0.5) / width, (uv[..., 1] + 0.5) / height), dim=-1) * 2.0 - 1.0
    valid = (depth > min_depth) & (grid.abs() <= 1.0).all(dim=-1)
    return grid, valid


class ResidualConvBlock(nn.Module):
    """``x + GN(conv(ReLU(GN(conv(x)))))`` followed by ReLU, on ``[B, C, H, W]`` BEV maps."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        groups = min(8, channels)
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.norm1 = nn.GroupNorm(groups, channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.norm2 = nn.GroupNorm(groups, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        return F.relu(x + self.norm2(self.conv2(y)))


class LiftBEVEncoder(nn.Module):
    """Image features + camera geometry → BEV features (see the module docstring).

    Args:
        embed_dims: channels of the image features and of the BEV.
        bev_h: BEV rows.
        bev_w: BEV columns.
        point_cloud_range: ``(x_min, y_min, z_min, x_max, y_max, z_max)``.
        num_points_in_pillar: heights sampled per BEV cell (BEVFormer uses 4).
        num_layers: residual conv blocks after the lift.

    Example:
        >>> enc = LiftBEVEncoder(16, 4, 4, (-8.0, -8.0, -2.0, 8.0, 8.0, 2.0))
        >>> feats = torch.rand(1, 6, 16, 6, 10)
        >>> K = torch.tensor([[10.0, 0, 20], [0, 10.0, 12], [0, 0, 1]]).expand(1, 6, 3, 3)
        >>> bev = enc(feats, K, torch.eye(4).expand(1, 6, 4, 4), (24, 40),
        ...           torch.zeros(16, 16), torch.zeros(1, 16, 4, 4))
        >>> bev.shape
        torch.Size([1, 16, 16])
        >>> enc.lift(feats, K, torch.eye(4).expand(1, 6, 4, 4), (24, 40)).shape  # 4 heights x 16
        torch.Size([1, 64, 4, 4])
    """

    def __init__(
        self,
        embed_dims: int,
        bev_h: int,
        bev_w: int,
        point_cloud_range: Sequence[float],
        num_points_in_pillar: int = 4,
        num_layers: int = 2,
    ) -> None:
        super().__init__()
        self.embed_dims = embed_dims
        self.bev_h = bev_h
        self.bev_w = bev_w
        self.num_points_in_pillar = int(num_points_in_pillar)
        self.register_buffer(
            "pillar_points",
            bev_pillar_points(bev_h, bev_w, point_cloud_range, num_points_in_pillar),
            persistent=False,
        )
        self.input_proj = nn.Conv2d(self.num_points_in_pillar * embed_dims, embed_dims, 1)
        self.layers = nn.ModuleList([ResidualConvBlock(embed_dims) for _ in range(num_layers)])

    def lift(
        self,
        img_feats: torch.Tensor,
        intrinsics: torch.Tensor,
        cam2ego: torch.Tensor,
        image_hw: tuple[int, int],
    ) -> torch.Tensor:
        """Per height, the image features seen by each BEV cell, averaged over the cameras that
        see it (0 where none does), heights folded into channels: ``[B, Z * C, bev_h, bev_w]``
        with channel ``z * C + c`` = feature ``c`` at height ``z`` (lowest first)."""
        batch, cams, channels, feat_h, feat_w = img_feats.shape
        num_z, num_cells, _ = self.pillar_points.shape
        grid, valid = project_to_cameras(
            self.pillar_points.reshape(-1, 3), intrinsics, cam2ego, image_hw
        )
        grid = grid.reshape(batch * cams, num_z, num_cells, 2)
        sampled = F.grid_sample(
            img_feats.reshape(batch * cams, channels, feat_h, feat_w),
            grid,
            mode="bilinear",
            padding_mode="zeros",
            align_corners=False,
        )
        sampled = sampled.reshape(batch, cams, channels, num_z, num_cells)
        weight = valid.reshape(batch, cams, 1, num_z, num_cells).to(sampled.dtype)
        total = (sampled * weight).sum(dim=1)  # [B, C, Z, cells]
        count = weight.sum(dim=1).clamp_min(1.0)
        lifted = (total / count).transpose(1, 2)  # [B, Z, C, cells]
        return lifted.reshape(batch, num_z * channels, self.bev_h, self.bev_w)

    def forward(
        self,
        img_feats: torch.Tensor,
        intrinsics: torch.Tensor,
        cam2ego: torch.Tensor,
        image_hw: tuple[int, int],
        bev_queries: torch.Tensor,
        bev_pos: torch.Tensor,
    ) -> torch.Tensor:
        """Build the BEV.

        Args:
            img_feats: ``[B, N, C, h, w]`` per-camera feature maps.
            intrinsics: ``[B, N, 3, 3]``.
            cam2ego: ``[B, N, 4, 4]``.
            image_hw: ``(H, W)`` of the input images.
            bev_queries: ``[bev_h * bev_w, C]`` learnable BEV queries.
            bev_pos: ``[B, C, bev_h, bev_w]`` positional encoding.

        Returns:
            BEV features ``[B, bev_h * bev_w, C]``.
        """
        if not torch.jit.is_tracing() and (img_feats.dim() != 5 or img_feats.shape[2] != self.embed_dims):
            raise ShapeError(
                f"Expected `img_feats` to be [B, N, {self.embed_dims}, h, w], "
                f"got {tuple(img_feats.shape)}"
            )
        lifted = self.lift(img_feats, intrinsics, cam2ego, image_hw)
        queries = bev_queries.t().reshape(1, self.embed_dims, self.bev_h, self.bev_w)
        x = self.input_proj(lifted) + queries + bev_pos
        for layer in self.layers:
            x = layer(x)
        return x.flatten(2).transpose(1, 2)
