"""How much of BLA's text target is the fact the positive control asks about? (measured before any training)

BLA regresses the object token onto ``T(caption)``. On the painted data the caption names the paint colour, which
no box code carries; but the colour is one word of ~15, so the target may be mostly about what the box already
says. For the default encoder (the embedded all-MiniLM-L6-v2) on the painted data set's captions (all splits) this
prints, per fact of the caption template (colour, class noun, direction sector, rounded distance, motion):

* ``R²``: the share of the target's variance (summed over its dimensions) that a least-squares fit on the fact's
  one-hot code explains (each fact alone, and all facts together);
* ``probe``: two-fold accuracy of a ridge probe of the fact from ``T`` (can a linear readout of the target tell
  the fact at all?), against chance ``1 / classes`` (the majority share in brackets).

``--bla-targets`` embeds what an arm's ``model.bla_targets`` aligns with instead of the caption (the facts are
still read from the caption): ``colour_and_caption`` is the dose check's target.

Run:
    python benchmarks/bla_target_fact_share.py [--data-root data/synthetic_painted_100x4_160x90_seed0]
        [--bla-targets caption | without_colour | colour | colour_and_caption]
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import torch

from mta_plugin.data.synthetic.paint import caption_colour
from mta_plugin.metrics.functional.readouts import linear_probe_accuracy
from mta_plugin.reference.lit import BLA_TARGETS, bla_target_texts
from mta_plugin.text.minilm import MiniLMTextEncoder

_PATTERN = re.compile(r"^An? (?P<noun>.+?) about (?P<dist>\d+) meters away (?P<where>.+?), (?P<motion>.+)\.$")


def facts_of(caption: str) -> dict[str, str] | None:
    """The template's facts of one synthetic caption (None for a caption of another shape)."""
    found = _PATTERN.match(caption)
    if found is None:
        return None
    colour = caption_colour(caption) or "-"
    noun = found["noun"].split(" ", 1)[1] if colour != "-" else found["noun"]
    return {"colour": colour, "class": noun.split(" ")[-1], "direction": found["where"],
            "distance": str(min(int(found["dist"]) // 5, 9)), "motion": found["motion"]}


def one_hot(values: list[str]) -> tuple[torch.Tensor, list[str]]:
    names = sorted(set(values))
    index = torch.tensor([names.index(v) for v in values])
    return torch.nn.functional.one_hot(index, len(names)).double(), names


def r_squared(targets: torch.Tensor, design: torch.Tensor) -> float:
    """1 − SSE / SST of the least-squares fit of ``targets`` [N, D] on ``design`` [N, K] (with an intercept)."""
    x = torch.cat([design, torch.ones(design.shape[0], 1, dtype=design.dtype)], 1)
    fit = x @ torch.linalg.lstsq(x, targets).solution
    sse = (targets - fit).pow(2).sum()
    sst = (targets - targets.mean(0)).pow(2).sum()
    return float(1.0 - sse / sst)


def main(argv: list[str] | None = None) -> dict[str, dict[str, float]]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data-root", default="data/synthetic_painted_100x4_160x90_seed0")
    parser.add_argument("--bla-targets", default="caption", choices=BLA_TARGETS,
                        help="the text embedded for each caption, as model.bla_targets")
    parser.add_argument("--out", default=None, help="also write the figures to this JSON file")
    args = parser.parse_args(argv)
    root = Path(args.data_root)
    records = json.loads((root / "final_caption_bbox_token.json").read_text())
    captions = sorted({r["final_caption"] for r in records.values() if "final_caption" in r})
    parsed = [(c, facts_of(c)) for c in captions]
    parsed = [(c, f) for c, f in parsed if f is not None]
    encoder = MiniLMTextEncoder().load()
    targets = encoder.encode(bla_target_texts([c for c, _ in parsed], args.bla_targets)).double()
    folds = torch.arange(len(parsed)) % 2
    out: dict[str, dict[str, float]] = {}
    designs = []
    for fact in ("colour", "class", "direction", "distance", "motion"):
        values = [f[fact] for _, f in parsed]
        design, names = one_hot(values)
        designs.append(design)
        labels = design.argmax(1)
        majority = float(torch.bincount(labels).max()) / len(labels)
        out[fact] = {"classes": len(names), "r2": r_squared(targets, design),
                     "probe": linear_probe_accuracy(targets.float(), labels, folds, len(names), ridge=1.0),
                     "chance": 1.0 / len(names), "majority": majority}
    out["all facts"] = {"r2": r_squared(targets, torch.cat(designs, 1))}
    print(f"{len(parsed)} distinct captions (all splits) of {root}, MiniLM targets ({targets.shape[1]}-d) of "
          f"bla_targets={args.bla_targets}")
    print(f"{'fact':<10} {'classes':>7} {'R²':>7} {'probe':>7} {'chance (majority)':>18}")
    for fact, row in out.items():
        if "classes" in row:
            print(f"{fact:<10} {row['classes']:>7d} {row['r2']:>7.3f} {row['probe']:>7.3f} "
                  f"{row['chance']:>8.3f} ({row['majority']:.3f})")
        else:
            print(f"{fact:<10} {'':>7} {row['r2']:>7.3f}")
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
