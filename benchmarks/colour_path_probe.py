"""Where along the stack does an object's paint colour survive? Linear probes on the painted data's val split.

For a checkpoint of the reference stack (a run's ``last.ckpt``, e.g. the positive control's baseline, or stage 1's
detector), this captures, for every GT object of the val split, the features at each step of the path from the
pixels to the captioner's object token, and prints the two-fold (by scene) accuracy of a ridge probe of the
object's colour on each (chance 0.25):

* ``pixels``: the mean RGB of the object's pixels in the camera that sees its centre (the colour is there);
* ``image features``: the backbone's feature map at the projected box centre in that camera, and
  ``image first stage``: its first stage's (stride 2; what ``object_token: box+image`` reads);
* ``lifted``: the lift's per-height features at the box centre's BEV cell, before ``input_proj``;
* ``bev_embed``: the detector's BEV at the box centre (what ``object_token: box+bev`` adds to the object token);
* ``q_l``: the object token at the output of Q-Former block ℓ (BLA's tap), from the GT box, and with ``--all-blocks``
  the object token's input (``token in``) and every block's output (``block k``);

so a probe at chance on the BEV but not on the image features says the lift or the BEV encoder drops the colour.

Run:
    python benchmarks/colour_path_probe.py outputs/.../checkpoints/last.ckpt [--layer 4]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from mta_plugin.cli._load import load_reference_module
from mta_plugin.data.synthetic.paint import colour_index
from mta_plugin.metrics.functional.readouts import linear_probe_accuracy, scene_fold


def _camera_pixel(box: torch.Tensor, intrinsics: torch.Tensor, cam2ego: torch.Tensor, hw: tuple[int, int]):
    """(camera, u, v) of the first camera in front of which the box centre projects inside the image, or None."""
    centre = torch.cat([box[:3], box.new_ones(1)])
    for cam in range(intrinsics.shape[0]):
        point = torch.linalg.inv(cam2ego[cam]) @ centre
        if point[2] <= 0.5:
            continue
        uvw = intrinsics[cam] @ point[:3]
        u, v = float(uvw[0] / uvw[2]), float(uvw[1] / uvw[2])
        if 0 <= u < hw[1] and 0 <= v < hw[0]:
            return cam, u, v
    return None


@torch.no_grad()
def collect(module, loader, layer: int, all_blocks: bool = False) -> dict[str, list]:
    stack = module.stack
    stack.eval()
    head = stack.pts_bbox_head
    out: dict[str, list] = {k: [] for k in ("pixels", "image features", "image first stage", "lifted", "bev_embed",
                                            "q_l", "labels", "folds")}
    lifted_store: list[torch.Tensor] = []
    first_store: list[torch.Tensor] = []
    encoder = head.transformer.encoder
    hooks = [encoder.input_proj.register_forward_hook(lambda _m, args, _o: lifted_store.append(args[0])),
             stack.img_backbone.stages[5].register_forward_hook(lambda _m, _a, out: first_store.append(out))]
    blocks = stack.caption_head.visual_blocks
    if all_blocks:
        for k, block in enumerate(blocks):
            out[f"block {k + 1}"] = []
            hooks.append(block.register_forward_hook(
                lambda _m, _a, o, name=f"block {k + 1}": out[name].extend(o[:, 0].detach()) if capturing else None))
        out["token in"] = []
        hooks.append(blocks[0].register_forward_pre_hook(
            lambda _m, args: out["token in"].extend(args[0][:, 0].detach()) if capturing else None))
    capturing = False
    try:
        for batch in loader:
            lifted_store.clear()
            first_store.clear()
            images = batch["images"]
            feats = stack.extract_feat(images)
            first = first_store[-1].view(*images.shape[:2], *first_store[-1].shape[1:])
            det = head(feats, batch["intrinsics"], batch["cam2ego"], tuple(images.shape[-2:]))
            bev = stack.bev_map(det["bev_embed"])
            lifted = lifted_store[-1]
            x0, y0, _, x1, y1, _ = head.pc_range
            picked: set[tuple[int, int]] = set()  # the (sample, GT) objects of this batch the rows describe
            for b, (boxes, caps) in enumerate(zip(batch["gt_boxes"], batch["gt_captions"])):
                colours = colour_index(caps)
                fold = scene_fold(batch["scene_meta"][b]["scene_token"])
                for g, box in enumerate(boxes):
                    if colours[g] == 0:
                        continue
                    seen = _camera_pixel(box, batch["intrinsics"][b], batch["cam2ego"][b], tuple(images.shape[-2:]))
                    if seen is None:
                        continue
                    cam, u, v = seen
                    h, w = images.shape[-2:]
                    ui, vi = int(u), int(v)
                    patch = images[b, cam, :, max(vi - 1, 0): vi + 2, max(ui - 1, 0): ui + 2]
                    out["pixels"].append(patch.mean((1, 2)))
                    fh, fw = feats.shape[-2:]
                    out["image features"].append(feats[b, cam, :, min(int(v * fh / h), fh - 1),
                                                       min(int(u * fw / w), fw - 1)])
                    sh, sw = first.shape[-2:]
                    out["image first stage"].append(first[b, cam, :, min(int(v * sh / h), sh - 1),
                                                          min(int(u * sw / w), sw - 1)])
                    col = min(max(int((float(box[0]) - x0) / (x1 - x0) * bev.shape[-1]), 0), bev.shape[-1] - 1)
                    row = min(max(int((float(box[1]) - y0) / (y1 - y0) * bev.shape[-2]), 0), bev.shape[-2] - 1)
                    out["lifted"].append(lifted[b, :, row, col])
                    out["bev_embed"].append(bev[b, :, row, col])
                    out["labels"].append(colours[g] - 1)
                    out["folds"].append(fold)
                    picked.add((b, g))
            capturing = True  # the blocks' hooks record the GT-box pass only (its rows are the probe's objects)
            found = stack.caption_gt_boxes(dict(batch), generate=False, bev_embed=det["bev_embed"]) \
                if stack.probe_layer is not None else None
            capturing = False
            if found is not None:
                # the same objects as the rows above, in the same order (sample, then GT index): a row of the GT-box
                # pass for an object no camera sees would shift every later label by one
                pairs = zip(found.sample_index.tolist(), found.gt_index.tolist())
                keep = [i for i, pair in enumerate(pairs) if pair in picked]
                assert len(keep) == len(picked), "the GT-box pass did not caption every probed object"
                out["q_l"].extend(found.probe_features[keep])
                if all_blocks:  # the blocks' rows are every captioned GT object: keep the probed ones
                    count = len(found.references)
                    for name in ["token in"] + [f"block {k + 1}" for k in range(len(blocks))]:
                        rows = out[name][-count:]
                        del out[name][-count:]
                        out[name].extend(rows[i] for i in keep)
    finally:
        for hook in hooks:
            hook.remove()
    return out


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--layer", type=int, default=4)
    parser.add_argument("--max-batches", type=int, default=40)
    parser.add_argument("--all-blocks", action="store_true", help="also probe the object token at every Q-Former block")
    args = parser.parse_args(argv)
    from omegaconf import OmegaConf

    from mta_plugin.cli._common import build_datamodule
    from mta_plugin.cli._load import run_dir_of

    module = load_reference_module(args.checkpoint)
    cfg = OmegaConf.load(run_dir_of(args.checkpoint) / "config.yaml")
    module.stack.fact_words = ("red", "blue", "green", "yellow")
    module.stack.probe_layer = args.layer
    dm = build_datamodule(cfg, "fit")
    loader = dm.val_dataloader()
    batches = [b for _, b in zip(range(args.max_batches), loader)]
    feats = collect(module, batches, args.layer, args.all_blocks)
    labels = torch.tensor(feats["labels"])
    folds = torch.tensor(feats["folds"])
    result = {}
    print(f"{Path(args.checkpoint)}: {len(labels)} val objects with a colour, chance 0.25")
    names = ["pixels", "image features", "image first stage", "lifted", "bev_embed", "q_l"]
    if args.all_blocks:
        names += ["token in"] + [f"block {k + 1}" for k in range(len(module.stack.caption_head.visual_blocks))]
    for name in names:
        rows = feats[name]
        if not rows:
            continue
        x = torch.stack([r.float() for r in rows])
        assert len(x) == len(labels), (name, len(x), len(labels))
        acc = linear_probe_accuracy(x, labels, folds, 4, ridge=1.0)
        result[name] = acc
        print(f"  {name:<15} {x.shape[1]:>5}-d  probe accuracy {acc:.3f}")
    return result


if __name__ == "__main__":
    main()
