"""How strongly does the paint colour stand out in BLA's tap? Per checkpoint of the positive control, on the val split.

For each run's ``last.ckpt`` (e.g. the baseline, ``bla``, ``bla_ideal`` and the oracle of one seed of the
positive-control sweep) it captions every GT object from its GT box, teacher-forced, and prints

* ``forced``: the colour the captioner ranks first at the colour word, against the truth (``colour/forced_accuracy``);
* ``probe``: a two-fold (by scene) ridge probe of the colour on q_ℓ (``colour/probe_accuracy``): can it be read?
* ``share``: the share of q_ℓ's variance between the colours' means (``colour/probe_variance_share``,
  :func:`~mta_plugin.metrics.functional.readouts.class_variance_share`): how strongly does it stand out?

A probe near its ceiling in every arm with the captions following the share says the captioner reads what is
salient in q_ℓ, not all that is decodable from it.

Run:
    python benchmarks/colour_salience.py <sweep>/arm=baseline,seed=0/checkpoints/last.ckpt <sweep>/arm=bla,...
"""

from __future__ import annotations

import argparse

import torch

from mta_plugin.data.synthetic.paint import PAINT_NAMES
from mta_plugin.metrics.functional.readouts import class_variance_share, linear_probe_accuracy, scene_fold


@torch.no_grad()
def readout(checkpoint: str, layer: int = 4, max_batches: int | None = None) -> dict[str, float]:
    from omegaconf import OmegaConf

    from mta_plugin.cli._common import build_datamodule
    from mta_plugin.cli._load import load_reference_module, run_dir_of

    module = load_reference_module(checkpoint)
    cfg = OmegaConf.load(run_dir_of(checkpoint) / "config.yaml")
    loader = build_datamodule(cfg, "fit").val_dataloader()
    stack = module.stack.eval()
    stack.probe_layer, stack.fact_words = layer, tuple(PAINT_NAMES)
    feats, labels, folds, forced = [], [], [], []
    for i, batch in enumerate(loader):
        if max_batches is not None and i >= max_batches:
            break
        found = stack.caption_gt_boxes(dict(batch), generate=False)
        keep = found.fact_target >= 0
        feats.append(found.probe_features[keep])
        labels.append(found.fact_target[keep])
        forced.append(found.fact_forced[keep])
        folds += [scene_fold(batch["scene_meta"][int(b)]["scene_token"]) for b in found.sample_index[keep]]
    x, y, f = torch.cat(feats), torch.cat(labels), torch.cat(forced)
    return {"objects": float(len(y)), "forced": float((f == y).double().mean()),
            "probe": linear_probe_accuracy(x, y, torch.tensor(folds), len(PAINT_NAMES)),
            "share": class_variance_share(x, y, len(PAINT_NAMES))}


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--layer", type=int, default=4, help="BLA's ℓ (1-based Q-Former block)")
    parser.add_argument("--max-batches", type=int, default=None)
    parser.add_argument("--out", default=None, help="also write the rows to this JSON file")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    for checkpoint in args.checkpoints:
        row = readout(checkpoint, args.layer, args.max_batches)
        rows.append({"checkpoint": checkpoint, **row})
        print(f"{checkpoint}: {int(row['objects'])} objects  forced {row['forced']:.3f}  probe {row['probe']:.3f}  "
              f"share {row['share']:.4f}")
    if args.out:
        import json

        with open(args.out, "w") as handle:
            json.dump(rows, handle, indent=1)
    return rows


if __name__ == "__main__":
    main()
