"""Test helpers: a tiny random batch builder in the batch contract, and a tiny model config.

A uniquely named module (not conftest) so that no test imports another folder's conftest."""

from __future__ import annotations

import math

import torch

from mta_plugin.boxes import DETECTION_CLASSES
from mta_plugin.reference import build_reference_stack

# nuScenes-like rig: camera yaw (degrees, ego frame, +x forward, +y left) and horizontal FOV.
CAMERA_YAWS = (0.0, -55.0, 55.0, 180.0, 110.0, -110.0)
CAMERA_FOVS = (70.0, 70.0, 70.0, 110.0, 70.0, 70.0)
COLOURS = ("black", "white", "red", "blue", "grey")
STATES = ("parked", "moving", "stopped", "waiting")


def camera_rig(height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Intrinsics [6, 3, 3] and cam2ego [6, 4, 4] of a ring of six cameras."""
    intrinsics, cam2ego = [], []
    for yaw_deg, fov_deg in zip(CAMERA_YAWS, CAMERA_FOVS):
        f = (width / 2) / math.tan(math.radians(fov_deg) / 2)
        intrinsics.append(torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]]))
        yaw = math.radians(yaw_deg)
        forward = torch.tensor([math.cos(yaw), math.sin(yaw), 0.0])
        right = torch.tensor([math.sin(yaw), -math.cos(yaw), 0.0])
        down = torch.tensor([0.0, 0.0, -1.0])
        pose = torch.eye(4)
        pose[:3, :3] = torch.stack([right, down, forward], dim=1)
        pose[:3, 3] = torch.tensor([1.0 * math.cos(yaw), 1.0 * math.sin(yaw), 1.6])
        cam2ego.append(pose)
    return torch.stack(intrinsics), torch.stack(cam2ego)


def caption_for(label: int, box: torch.Tensor, generator: torch.Generator) -> str:
    colour = COLOURS[int(torch.randint(len(COLOURS), (1,), generator=generator))]
    state = STATES[int(torch.randint(len(STATES), (1,), generator=generator))]
    side = "left" if float(box[1]) > 0 else "right"
    dist = float(torch.linalg.vector_norm(box[:2]))
    name = DETECTION_CLASSES[label].replace("_", " ")
    return f"a {colour} {name} is {state} {dist:.1f} meters away on the {side}."


def make_batch(
    batch_size: int = 2,
    num_objects: tuple[int, ...] | int = 3,
    height: int = 90,
    width: int = 160,
    seed: int = 0,
) -> dict:
    """Random batch: images in [0, 1], a real camera rig, boxes in range, templated captions."""
    g = torch.Generator().manual_seed(seed)
    counts = (num_objects,) * batch_size if isinstance(num_objects, int) else tuple(num_objects)
    intrinsics, cam2ego = camera_rig(height, width)
    batch = {
        "images": torch.rand(batch_size, 6, 3, height, width, generator=g),
        "intrinsics": intrinsics.expand(batch_size, -1, -1, -1).clone(),
        "cam2ego": cam2ego.expand(batch_size, -1, -1, -1).clone(),
        "gt_boxes": [], "gt_labels": [], "gt_attributes": [], "gt_captions": [],
        "sample_tokens": [f"sample-{seed}-{i}" for i in range(batch_size)],
        "scene_meta": [{"scene": f"scene-{seed}", "night": False} for _ in range(batch_size)],
    }
    for n in counts:
        xy = (torch.rand(n, 2, generator=g) - 0.5) * 80.0
        z = torch.rand(n, 1, generator=g)
        wlh = torch.rand(n, 3, generator=g) * 3.0 + 0.5
        yaw = (torch.rand(n, 1, generator=g) - 0.5) * 2 * math.pi
        vel = torch.randn(n, 2, generator=g)
        boxes = torch.cat([xy, z, wlh, yaw, vel], dim=1)
        labels = torch.randint(len(DETECTION_CLASSES), (n,), generator=g)
        batch["gt_boxes"].append(boxes)
        batch["gt_labels"].append(labels)
        batch["gt_attributes"].append(torch.zeros(n, dtype=torch.long))
        batch["gt_captions"].append([caption_for(int(lab), b, g) for lab, b in zip(labels, boxes)])
    return batch


def corpus_of(*batches: dict) -> list[str]:
    return [c for batch in batches for caps in batch["gt_captions"] for c in caps]


TINY = dict(
    embed_dims=32, num_queries=20, bev_h=10, bev_w=10, backbone_channels=[8, 16], ffn_dims=64,
    qformer_dim=64, qformer_depth=2, bev_token_stride=5, num_visual_tokens=2,
    llm_hidden_size=64, llm_intermediate_size=128, captions_per_sample=4, num_predictions=5,
)
"""A very small build config for fast tests (the demo preset is tested separately)."""
SMALL_HW = dict(height=48, width=80)


def tiny_model(batch: dict, **overrides):
    """A seeded tiny model whose vocabulary is the batch's captions."""
    torch.manual_seed(0)
    return build_reference_stack("demo", caption_corpus=corpus_of(batch), **{**TINY, **overrides})


def cams(batch: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return batch["images"], batch["intrinsics"], batch["cam2ego"]
