"""Benchmark: mta_plugin.metrics against pycocoevalcap and nuscenes-devkit on the same inputs.

Run ``python benchmarks/bench_metrics.py`` (defaults: TOD3Cap-val scale, 6,000 samples,
64 captioned predictions and 300 predicted boxes per sample). Every section runs this
package and the reference on identical inputs, prints both times, their ratio and the
largest difference of the values:

* captions end to end: ``caption_scores(raw captions, tokenizer="ptb")`` against the jar's
  ``PTBTokenizer`` followed by pycocoevalcap's BLEU-1..4, CIDEr-D and ROUGE-L;
* tokenization alone: the pure-Python PTB step against the jar (and how many captions get
  identical tokens);
* scorers alone, both sides on the jar's tokens;
* every step of this package on 1 core (``workers=1``) and on all cores (``workers=2``);
* METEOR on ``--meteor-items`` captions (same jar on both sides; only with ``--sections ...,meteor``);
* nuScenes detection: ``NuScenesDetection.update + compute`` from tensors against the
  devkit's ``filter_eval_boxes + DetectionEval.evaluate`` on prebuilt ``EvalBoxes``
  (building the devkit boxes is timed apart and not counted against the devkit);
* ``DenseCaptioning`` end to end (rotated IoU, matching, scoring) for information, and with
  ``--sections dense_update`` its ``update`` alone (best of 3, both modes).

A markdown table of all rows closes the output, with the load average at start and end.
Use ``--scale 0.25`` (a quarter of the samples) on a loaded machine, ``--quick`` for a
small smoke run. Needs pycocoevalcap, nuscenes-devkit 1.2.0 (see
``benchmarks/_reference.py``) and Java for the PTB / METEOR sections.
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import time

import numpy as np
import torch

from mta_plugin.boxes import DETECTION_CLASSES
from mta_plugin.metrics import DenseCaptioning, NuScenesDetection
from mta_plugin.metrics.functional import caption_scores
from mta_plugin.metrics.functional._parallel import available_cores
from mta_plugin.metrics.functional.meteor import MeteorScorer
from mta_plugin.metrics.functional.tokenize import tokenize_all

_COLOURS = ["white", "black", "grey", "silver", "red", "blue", "dark green", "yellow", "orange"]
_OBJECTS = ["sedan", "SUV", "pickup truck", "van", "city bus", "trailer", "adult pedestrian", "child",
            "cyclist", "traffic cone", "concrete barrier", "motorcycle", "excavator", "truck"]
_STATES = ["is parked", "is moving forward", "is stopped", "is walking", "is standing still",
           "is turning left", "is turning right", "is waiting at the light", "is crossing the road"]
_PLACES = ["in front of the ego car", "to the left-front of the ego car", "behind the ego car",
           "on the right side of the road", "at the intersection", "on the sidewalk",
           "in the opposite lane", "next to a parked car", "in the same lane"]
_MAPS = ["near a crosswalk", "on a two-lane road", "close to the parking area", "by the bus stop", ""]


def _caption(rng: random.Random) -> str:
    """A TOD3Cap-like caption: appearance, distance, place, motion and map context."""
    dist = f"{rng.uniform(1, 50):.1f}" if rng.random() < 0.5 else str(rng.randint(1, 50))
    text = (f"A {rng.choice(_COLOURS)} {rng.choice(_OBJECTS)} about {dist} meters away "
            f"{rng.choice(_PLACES)} {rng.choice(_STATES)}")
    extra = rng.choice(_MAPS)
    return f"{text}, {extra}." if extra else f"{text}."


def _timed(fn, *args, **kwargs):
    start = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - start


ROWS: list[tuple[str, float, float | None, float | None, float | None]] = []
"""(step, this package on 1 core, on all cores, reference, max |diff|) for the final table."""


def _report(name: str, ours: float, ref: float | None, diff: float | None = None,
            ours_all: float | None = None) -> None:
    ROWS.append((name, ours, ours_all, ref, diff))
    parts = [f"{name:<46} 1 core {ours:8.2f} s"]
    if ours_all is not None:
        parts.append(f"all cores {ours_all:8.2f} s")
    if ref is not None:
        parts.append(f"reference {ref:8.2f} s   ratio {ref / ours:6.1f}x")
        if ours_all is not None:
            parts.append(f"all-core ratio {ref / ours_all:6.1f}x")
    if diff is not None:
        parts.append(f"max |diff| {diff:.1e}")
    print("   ".join(parts), flush=True)


def _print_table() -> None:
    print("\n| Step | This package, 1 core | This package, all cores | Reference | Speed-up (1 core / all) | "
          "max abs diff |")
    print("|---|---|---|---|---|---|")
    for name, ours, ours_all, ref, diff in ROWS:
        all_s = f"{ours_all:.2f} s" if ours_all is not None else ""
        ref_s = f"{ref:.1f} s" if ref is not None else ""
        ratio = f"{ref / ours:.1f}x" if ref is not None else ""
        if ref is not None and ours_all is not None:
            ratio += f" / {ref / ours_all:.1f}x"
        diff_s = f"{diff:.1e}" if diff is not None else ""
        print(f"| {name} | {ours:.2f} s | {all_s} | {ref_s} | {ratio} | {diff_s} |")


def _fresh_tokenizer() -> None:
    """Forget the tokenizer's chunk cache, so every timed run starts cold."""
    from mta_plugin.metrics.functional import tokenize

    tokenize._CHUNKS.clear()


def caption_corpus(samples: int, per_sample: int, seed: int = 0):
    """(hypotheses, references): ``per_sample`` predicted captions per sample, 1-3 references each."""
    rng = random.Random(seed)
    hyps, refs = [], []
    for _ in range(samples):
        gt = [[_caption(rng) for _ in range(rng.randint(1, 3))] for _ in range(rng.randint(1, 40))]
        for _ in range(per_sample):
            hyps.append(_caption(rng))
            refs.append(gt[rng.randrange(len(gt))])
    return hyps, refs


def _coco_scores(gts: dict, res: dict) -> tuple[dict[str, float], dict[str, float]]:
    """pycocoevalcap's BLEU, CIDEr-D and ROUGE-L on tokenized captions: (values, seconds per scorer)."""
    from pycocoevalcap.bleu.bleu import Bleu
    from pycocoevalcap.cider.cider import Cider
    from pycocoevalcap.rouge.rouge import Rouge

    (bleu, _), t_bleu = _timed(Bleu(4).compute_score, gts, res, verbose=0)
    (cider, _), t_cider = _timed(Cider().compute_score, gts, res)
    (rouge, _), t_rouge = _timed(Rouge().compute_score, gts, res)
    values = {f"BLEU-{k + 1}": bleu[k] for k in range(4)} | {"CIDEr": cider, "ROUGE-L": rouge}
    return values, {"BLEU": t_bleu, "CIDEr-D": t_cider, "ROUGE-L": t_rouge}


def _max_diff(ours: dict, ref: dict) -> float:
    return max(abs(float(ours[k]) - v) for k, v in ref.items())


def bench_captions(hyps: list[str], refs: list[list[str]]) -> None:
    """End to end (tokenize + score), tokenization alone and scorers alone, against the jar + pycocoevalcap."""
    flat = [r for rs in refs for r in rs]
    print(f"caption items: {len(hyps)} predictions, {len(flat)} references "
          f"({len(set(hyps + flat))} distinct captions)", flush=True)
    timings = {}
    for workers in (1, 2):
        _fresh_tokenizer()
        tok_flat, timings[("tok", workers)] = _timed(tokenize_all, hyps + flat, "ptb", workers)
        _fresh_tokenizer()
        ours_e2e, timings[("e2e", workers)] = _timed(caption_scores, hyps, refs, ("bleu", "cider", "rouge"), "ptb",
                                                     workers=workers)
    tok_h, rest = tok_flat[: len(hyps)], tok_flat[len(hyps):]
    tok_r, pos = [], 0
    for rs in refs:
        tok_r.append(rest[pos:pos + len(rs)])
        pos += len(rs)
    if not shutil.which("java"):
        print("  no Java: the jar tokenizer (and so the end-to-end reference) is skipped")
        jar_h, jar_r, t_jar = tok_h, tok_r, None
    else:
        from pycocoevalcap.tokenizer.ptbtokenizer import PTBTokenizer

        data = {i: [{"caption": c}] for i, c in enumerate(hyps + flat)}
        jar, t_jar = _timed(PTBTokenizer().tokenize, data)
        jar_flat = [jar[i][0] for i in range(len(tok_flat))]
        same = sum(a == b for a, b in zip(jar_flat, tok_flat))
        print(f"  PTB tokens identical for {same} / {len(tok_flat)} captions", flush=True)
        jar_h, jar_rest = jar_flat[: len(hyps)], jar_flat[len(hyps):]
        jar_r, pos = [], 0
        for rs in refs:
            jar_r.append(jar_rest[pos:pos + len(rs)])
            pos += len(rs)
        _report("PTB tokenization (vs the Java jar)", timings[("tok", 1)], t_jar, None, timings[("tok", 2)])
    scored = {}
    for workers in (1, 2):
        scored[workers], timings[("score", workers)] = _timed(caption_scores, jar_h, jar_r,
                                                              ("bleu", "cider", "rouge"), "none", workers=workers)
    ref, t_scorers = _coco_scores({i: r for i, r in enumerate(jar_r)}, {i: [h] for i, h in enumerate(jar_h)})
    t_ref = sum(t_scorers.values())
    print(f"  pycocoevalcap: {', '.join(f'{k} {v:.1f} s' for k, v in t_scorers.items())}; "
          f"values {', '.join(f'{k} {v:.6f}' for k, v in ref.items())}", flush=True)
    _report("caption scorers (BLEU + CIDEr-D + ROUGE-L)", timings[("score", 1)], t_ref,
            max(_max_diff(scored[1], ref), _max_diff(scored[2], ref)), timings[("score", 2)])
    _report("captions end to end (tokenize + score)", timings[("e2e", 1)],
            None if t_jar is None else t_jar + t_ref, _max_diff(ours_e2e, ref), timings[("e2e", 2)])


def bench_meteor(hyps: list[str], refs: list[list[str]]) -> None:
    from pycocoevalcap.meteor.meteor import Meteor

    tok_h = tokenize_all(hyps, "ptb")
    tok_r = [tokenize_all(r, "ptb") for r in refs]
    scorer = MeteorScorer()
    scorer.start()
    (ours, _), t_ours = _timed(scorer.score, tok_h, tok_r)
    scorer.close()
    gts = {i: r for i, r in enumerate(tok_r)}
    res = {i: [h] for i, h in enumerate(tok_h)}
    start = time.perf_counter()
    meteor = Meteor()
    ref, _ = meteor.compute_score(gts, res)
    t_ref = time.perf_counter() - start
    del meteor
    _report(f"METEOR, {len(hyps)} items (incl. JVM start)", t_ours, t_ref, abs(ours - ref))


def detection_scenes(samples: int, boxes: int, max_gt: int, seed: int = 0):
    """Random scenes: ``boxes`` predictions per sample (noisy GT copies and clutter)."""
    rng = np.random.default_rng(seed)
    preds, targets = [], []
    weights = np.array([40, 8, 2, 1.5, 2, 12, 1, 1, 18, 8.0])
    for _ in range(samples):
        m = int(rng.integers(1, max_gt + 1))
        labels = rng.choice(len(DETECTION_CLASSES), m, p=weights / weights.sum())
        gt = np.zeros((m, 9))
        gt[:, :2] = rng.uniform(-55, 55, (m, 2))
        gt[:, 2] = rng.uniform(-1, 2, m)
        gt[:, 3:6] = rng.uniform(0.4, 4.0, (m, 3))
        gt[:, 6] = rng.uniform(-np.pi, np.pi, m)
        gt[:, 7:9] = rng.normal(0, 3, (m, 2))
        src = rng.integers(0, m, boxes)
        pb = gt[src].copy()
        pb[:, :2] += rng.normal(0, 1.5, (boxes, 2))
        pb[:, 3:6] *= rng.uniform(0.7, 1.3, (boxes, 3))
        pb[:, 6] += rng.normal(0, 0.3, boxes)
        clutter = rng.random(boxes) < 0.5
        pb[clutter, :2] = rng.uniform(-55, 55, (int(clutter.sum()), 2))
        p_labels = np.where(rng.random(boxes) < 0.9, labels[src], rng.integers(0, 10, boxes))
        attrs = np.full(m, -1)
        preds.append({"boxes": torch.from_numpy(pb), "scores": torch.from_numpy(rng.random(boxes)),
                      "labels": torch.from_numpy(p_labels.astype(np.int64)),
                      "attributes": torch.from_numpy(np.full(boxes, -1))})
        targets.append({"boxes": torch.from_numpy(gt), "labels": torch.from_numpy(labels.astype(np.int64)),
                        "attributes": torch.from_numpy(attrs), "num_pts": torch.from_numpy(rng.integers(0, 20, m))})
    return preds, targets


def bench_detection(preds, targets) -> None:
    import _reference as reference
    from nuscenes.eval.common.loaders import filter_eval_boxes
    from nuscenes.eval.detection.data_classes import DetectionConfig as DevkitConfig
    from nuscenes.eval.detection.evaluate import DetectionEval

    print(f"detection: {len(preds)} samples, {sum(len(p['scores']) for p in preds)} predicted and "
          f"{sum(len(t['labels']) for t in targets)} ground-truth boxes", flush=True)

    def ours_run():
        metric = NuScenesDetection()
        for start in range(0, len(preds), 8):
            metric.update(preds[start:start + 8], targets[start:start + 8])
        return metric.compute()

    ours, t_ours = _timed(ours_run)
    (pred_boxes, gt_boxes), t_build = _timed(
        lambda: (reference._devkit_boxes(preds, True), reference._devkit_boxes(targets, False)))
    cfg = NuScenesDetection().config
    start = time.perf_counter()
    evaluator = DetectionEval.__new__(DetectionEval)
    evaluator.cfg = DevkitConfig(dict(cfg.class_range), "center_distance", list(cfg.dist_ths), cfg.dist_th_tp,
                                 cfg.min_recall, cfg.min_precision, cfg.max_boxes_per_sample, cfg.mean_ap_weight)
    evaluator.verbose = False
    evaluator.pred_boxes = filter_eval_boxes(reference._NoBikeRacks(), pred_boxes, cfg.class_range)
    evaluator.gt_boxes = filter_eval_boxes(reference._NoBikeRacks(), gt_boxes, cfg.class_range)
    metrics, _ = evaluator.evaluate()
    t_ref = time.perf_counter() - start
    ref = {"mAP": metrics.mean_ap, "NDS": metrics.nd_score}
    ref.update({f"AP/{c}": float(v) for c, v in metrics.mean_dist_aps.items()})
    diff = max(abs(float(ours[k]) - v) for k, v in ref.items())
    print(f"  devkit EvalBoxes construction {t_build:.1f} s (not counted); mAP {ref['mAP']:.6f} NDS {ref['NDS']:.6f}")
    _report("nuScenes detection (mAP, NDS, TP errors)", t_ours, t_ref, diff)


def dense_scenes(samples: int, per_sample: int) -> tuple[list[dict], list[dict]]:
    """``per_sample`` captioned predictions (noisy copies of 1-39 GT boxes) per sample, one reference per GT."""
    rng, text_rng = np.random.default_rng(1), random.Random(1)
    preds, targets = [], []
    for _ in range(samples):
        m = int(rng.integers(1, 40))
        gt = np.zeros((m, 9))
        gt[:, :2] = rng.uniform(-50, 50, (m, 2))
        gt[:, 3:6] = rng.uniform(0.5, 4, (m, 3))
        gt[:, 6] = rng.uniform(-np.pi, np.pi, m)
        src = rng.integers(0, m, per_sample)
        pb = gt[src].copy()
        pb[:, :2] += rng.normal(0, 0.5, (per_sample, 2))
        pb[:, 6] += rng.normal(0, 0.2, per_sample)
        preds.append({"boxes": torch.from_numpy(pb), "captions": [_caption(text_rng) for _ in range(per_sample)]})
        targets.append({"boxes": torch.from_numpy(gt), "captions": [[_caption(text_rng)] for _ in range(m)]})
    return preds, targets


def bench_dense_update(samples: int, per_sample: int, repeats: int = 3) -> None:
    """``DenseCaptioning.update`` alone (batches of 8 samples, cold tokenizer cache), best of ``repeats``."""
    preds, targets = dense_scenes(samples, per_sample)
    for mode in ("paper", "tod3cap_compat"):
        times = []
        for _ in range(repeats):
            _fresh_tokenizer()
            metric = DenseCaptioning(scorers=("bleu",), mode=mode)
            start = time.perf_counter()
            for s in range(0, samples, 8):
                metric.update(preds[s:s + 8], targets[s:s + 8])
            times.append(time.perf_counter() - start)
        load = os.getloadavg()
        print(f"  DenseCaptioning.update {mode:<15} best of {repeats}: {min(times):6.2f} s "
              f"({', '.join(f'{t:.2f}' for t in times)}; load average {load[0]:.2f})", flush=True)
        _report(f"`DenseCaptioning.update` alone, {mode}", min(times), None)


def bench_dense(samples: int, per_sample: int) -> None:
    preds, targets = dense_scenes(samples, per_sample)
    print(f"dense captioning: {samples} samples, {samples * per_sample} predicted captions", flush=True)
    for mode in ("paper", "tod3cap_compat"):
        totals, values = {}, {}
        for workers in (1, 2):
            _fresh_tokenizer()
            metric = DenseCaptioning(scorers=("bleu", "cider", "rouge"), mode=mode, workers=workers)
            start = time.perf_counter()
            for s in range(0, samples, 8):
                metric.update(preds[s:s + 8], targets[s:s + 8])
            t_update = time.perf_counter() - start
            values[workers] = {k: float(v) for k, v in metric.compute().items()}
            totals[workers] = time.perf_counter() - start
            print(f"  DenseCaptioning {mode:<15} workers={workers}: update {t_update:6.2f} s, total "
                  f"{totals[workers]:6.2f} s; CIDEr@0.5 {values[workers]['CIDEr@0.5']:.4f} "
                  f"BLEU-4@0.5 {values[workers]['BLEU-4@0.5']:.4f}", flush=True)
        diff = max(abs(values[1][k] - values[2][k]) for k in values[1])
        _report(f"DenseCaptioning end to end, {mode}", totals[1], None, diff, totals[2])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--samples", type=int, default=6000)
    parser.add_argument("--captions-per-sample", type=int, default=64)
    parser.add_argument("--boxes-per-sample", type=int, default=300)
    parser.add_argument("--max-gt-per-sample", type=int, default=80)
    parser.add_argument("--meteor-items", type=int, default=20000)
    parser.add_argument("--sections", default="captions,detection,dense",
                        help="comma-separated; add 'meteor' for METEOR (the same jar on both sides), "
                             "'dense_update' for DenseCaptioning.update alone (best of 3, both modes)")
    parser.add_argument("--quick", action="store_true", help="100 samples, for a smoke run")
    parser.add_argument("--scale", type=float, default=1.0,
                        help="fraction of the TOD3Cap-val sample count (e.g. 0.25 on a loaded machine)")
    args = parser.parse_args()
    if args.quick:
        args.samples, args.meteor_items = 100, 500
    args.samples = max(1, round(args.samples * args.scale))
    torch.set_num_threads(1)
    sections = set(args.sections.split(","))
    load = os.getloadavg()
    print(f"mta_plugin.metrics benchmark: {args.samples} samples; {available_cores()} cores; load average "
          f"{load[0]:.2f} {load[1]:.2f} {load[2]:.2f} at start", flush=True)
    if "captions" in sections or "meteor" in sections:
        hyps, refs = caption_corpus(args.samples, args.captions_per_sample)
        if "captions" in sections:
            bench_captions(hyps, refs)
        if "meteor" in sections and shutil.which("java"):
            bench_meteor(hyps[: args.meteor_items], refs[: args.meteor_items])
        del hyps, refs
    if "detection" in sections:
        bench_detection(*detection_scenes(args.samples, args.boxes_per_sample, args.max_gt_per_sample))
    if "dense" in sections:
        bench_dense(args.samples, args.captions_per_sample)
    if "dense_update" in sections:
        bench_dense_update(args.samples, args.captions_per_sample)
    load = os.getloadavg()
    print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} at the end")
    _print_table()


if __name__ == "__main__":
    main()
