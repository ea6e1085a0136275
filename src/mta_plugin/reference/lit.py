"""``ReferenceLitModule``: the reference stack as a LightningModule with MTA — the template to copy.

Everything MTA needs from a user's LightningModule is visible here:

1. inherit :class:`~mta_plugin.lightning.MTAMixin` (before ``LightningModule``);
2. in ``training_step``, add ``self.mta_loss(...)`` with the step's targets
   (captions, query index of each captioned object, caption token mask, valid rows);
3. build the optimizer from ``self.mta_optimizer_param_groups(...)`` (or ``self.parameters()``)
   inside ``configure_optimizers`` — it runs after the MTA callback attached the heads.

The tap paths in ``conf/mta/default.yaml`` are relative to this module: ``stack.`` is the
wrapped :class:`~mta_plugin.reference.model.TOD3CapLite`.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import lightning.pytorch as pl
import torch

from mta_plugin._fileio import to_plain
from mta_plugin.errors import MTAConfigError, MTAWarning
from mta_plugin.lightning import MTAMixin
from mta_plugin.reference.factory import build_reference_stack
from mta_plugin.reference.init_from import init_from_checkpoint

DEFAULT_LOSS_WEIGHTS = {"det": 10.0, "lm": 1.0}  # (α, β) of the paper
DEFAULT_OPTIMIZER = {"lr": 2e-4, "weight_decay": 0.01, "scheduler": "cosine", "warmup_steps": 0, "gate_lr": None}
DEFAULT_GENERATION = {"max_new_tokens": 32, "top_p": None, "temperature": 1.0}
DEFAULT_METRICS = {"iou_thresholds": [0.25, 0.5], "meteor": False, "mode": "paper", "detection": True,
                   "gt_box_captions": True, "gt_box_max_objects": None, "coherence": True, "colour": False,
                   "probe_layer": 4, "matched_captions": False, "agreement_classes": None}
BLA_TARGETS = ("caption", "without_colour", "colour", "colour_and_caption")
"""What BLA's text encoder embeds per object: the GT caption (the paper), the caption without its paint words (a
negative control: the fact removed), the paint word alone (the plumbing check: an ideal target), or the paint word
before the caption (the dose check: the fact a larger share of the target)."""


def bla_target_texts(captions: Sequence[str], kind: str = "caption") -> list[str]:
    """What BLA aligns each object with, per :data:`BLA_TARGETS` (the painted data's controls and checks).

    ``caption`` the caption itself; ``without_colour`` without its paint word; ``colour`` the paint word alone;
    ``colour_and_caption`` the paint word, then the caption ("red. A red parked car ..."). A caption naming no colour
    stays itself.
    """
    if kind not in BLA_TARGETS:
        raise MTAConfigError(f"Expected `bla_targets` to be one of {BLA_TARGETS}, got {kind!r}")
    if kind == "caption":
        return list(captions)
    from mta_plugin.data.synthetic.paint import caption_colour, strip_colour

    if kind == "without_colour":
        return [strip_colour(c) for c in captions]
    if kind == "colour_and_caption":
        return [f"{colour}. {c}" if (colour := caption_colour(c)) else c for c in captions]
    return [caption_colour(c) or c for c in captions]


def _merged(defaults: Mapping[str, Any], given: Mapping[str, Any] | None, name: str) -> dict[str, Any]:
    given = dict(to_plain(given) or {})
    unknown = sorted(set(given) - set(defaults))
    if unknown:
        raise MTAConfigError(f"Unknown key(s) {unknown} in `{name}`; expected some of {sorted(defaults)}")
    return {**defaults, **given}


def batch_targets(batch: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The ground truth of a collated batch in the metrics' target format."""
    out = []
    for i in range(len(batch["gt_boxes"])):
        out.append({
            "boxes": batch["gt_boxes"][i],
            "labels": batch["gt_labels"][i],
            "attributes": batch["gt_attributes"][i],
            "num_pts": batch["gt_num_pts"][i],
            "captions": list(batch["gt_captions"][i]),
            "meta": dict(batch["scene_meta"][i]),
        })
    return out


class ReferenceLitModule(MTAMixin, pl.LightningModule):
    """TOD3CapLite trained with ``α·L_DET + β·L_LM`` (+ MTA's ``λ1·L_BLA + λ2·L_DCA`` via the callback).

    Args:
        stack: build config of the stack: ``preset`` (``demo`` | ``paper``) plus any key of
            :func:`mta_plugin.reference.preset` (e.g. ``llm_path`` for a local Llama 3.x checkpoint).
        tokenizer: tokenizer folder (the training command writes one next to the checkpoints).
        caption_corpus: captions to build a word-level tokenizer from when no ``tokenizer`` is given.
        loss_weights: ``{"det": α, "lm": β}``.
        optimizer: ``lr``, ``weight_decay``, ``scheduler`` (``cosine`` | ``none``), ``warmup_steps``, ``gate_lr``
            (null: the zero-init gates of ``visual_injection: adapter`` train at ``lr``; else their own learning rate
            without weight decay, as LLaMA-Adapter trains its gates and prompts at ~1e-2).
        generation: ``max_new_tokens``, ``top_p`` (None = greedy), ``temperature`` for captions at eval.
        metrics: ``iou_thresholds``, ``meteor`` (needs Java), ``mode`` (``paper`` | ``tod3cap_compat``),
            ``detection`` (compute nuScenes detection metrics at validation), ``gt_box_captions``
            (also caption every captioned GT object from its GT box and score the GT captions
            teacher-forced: :class:`~mta_plugin.metrics.GTBoxCaptioning`'s ``GT-CIDEr``, ``GT-NLL``, ...)
            ``gt_box_max_objects`` (at most this many GT objects per sample for it; None: all) and
            ``coherence`` (whether each caption names its box's class, direction and distance:
            :class:`~mta_plugin.metrics.CaptionCoherence`'s ``coherence/class``, ...).
            ``mta-train`` / ``mta-eval`` set the last two from ``evaluate.*`` / their own keys.
        class_frequencies: training-set object count per class (rare/common/frequent breakdown).
        init_from: checkpoint whose weights start this run (TOD3Cap's stage 2 from stage 1); see
            :func:`mta_plugin.reference.init_from.init_from_checkpoint`. The report is ``self.init_from_report``.
        init_from_modules: module paths loaded from ``init_from`` (``None``: every shared key).
        bla_targets: the text BLA aligns each object with (:data:`BLA_TARGETS`); the painted data's controls.

    ``metrics`` also takes the positive control's readouts (painted data): ``colour`` (the paint colour read out of
    the GT-box captions, teacher-forced at its word and by a linear probe on the object token of Q-Former block
    ``probe_layer``: :class:`~mta_plugin.metrics.FactReadout`'s ``colour/*``), ``matched_captions`` (each GT
    object's matched detection captioned: :class:`~mta_plugin.metrics.DetectionCaptionAgreement`'s
    ``agreement/*``, with ``agreement/subset_*`` on the GT classes ``agreement_classes``).
    """

    def __init__(
        self,
        stack: Mapping[str, Any] | None = None,
        tokenizer: str | None = None,
        caption_corpus: Sequence[str] | None = None,
        loss_weights: Mapping[str, float] | None = None,
        optimizer: Mapping[str, Any] | None = None,
        generation: Mapping[str, Any] | None = None,
        metrics: Mapping[str, Any] | None = None,
        class_frequencies: Mapping[str, int] | None = None,
        init_from: str | None = None,
        init_from_modules: Sequence[str] | None = None,
        bla_targets: str = "caption",
    ) -> None:
        super().__init__()
        if bla_targets not in BLA_TARGETS:
            raise MTAConfigError(f"Expected `bla_targets` to be one of {BLA_TARGETS}, got {bla_targets!r}")
        self.bla_targets = bla_targets
        stack_cfg = dict(to_plain(stack) or {})
        preset_name = stack_cfg.pop("preset", "demo")
        self.loss_weights = _merged(DEFAULT_LOSS_WEIGHTS, loss_weights, "loss_weights")
        self.optim_cfg = _merged(DEFAULT_OPTIMIZER, optimizer, "optimizer")
        self.generation = _merged(DEFAULT_GENERATION, generation, "generation")
        self.metrics_cfg = _merged(DEFAULT_METRICS, metrics, "metrics")
        for flag in ("coherence", "colour", "matched_captions"):
            if not isinstance(self.metrics_cfg[flag], bool):
                raise MTAConfigError(f"Expected `metrics.{flag}` to be true or false, got {self.metrics_cfg[flag]!r}")
        if tokenizer is None and caption_corpus is not None:
            warnings.warn(
                "Building the tokenizer from `caption_corpus` without saving it: a checkpoint of this module "
                "cannot be reloaded. Pass `tokenizer=<folder>` (mta-train does).",
                MTAWarning,
                stacklevel=2,
            )
        # init_from is not a hyper-parameter: a checkpoint of this run already holds the loaded weights
        self.save_hyperparameters(ignore=["caption_corpus", "init_from", "init_from_modules"])
        self.stack = build_reference_stack(preset_name, tokenizer=tokenizer, caption_corpus=caption_corpus,
                                           **stack_cfg)
        self.init_from_report = (
            init_from_checkpoint(self, init_from, to_plain(init_from_modules)) if init_from else None
        )
        self.class_frequencies = dict(to_plain(class_frequencies) or {}) or None
        self._val_metrics: dict[str, Any] | None = None
        self._set_readouts()

    def _set_readouts(self) -> None:
        """Point the stack's GT-box pass at the colour readout when ``metrics.colour`` asks for it."""
        if not self.metrics_cfg["colour"]:
            return
        from mta_plugin.data.synthetic.paint import PAINT_NAMES

        layer = self.metrics_cfg["probe_layer"]
        depth = len(self.stack.caption_head.visual_blocks)
        if isinstance(layer, bool) or not isinstance(layer, int) or not 1 <= layer <= depth:
            raise MTAConfigError(f"Expected `metrics.probe_layer` to be an int in [1, {depth}], got {layer!r}")
        self.stack.fact_words = PAINT_NAMES
        self.stack.probe_layer = layer
        self.stack.fact_token_ids()  # each colour must be one token: fail here, not at the first evaluation

    # ----------------------------------------------------------------- graph
    def forward(self, images: torch.Tensor, intrinsics: torch.Tensor, cam2ego: torch.Tensor) -> dict[str, torch.Tensor]:
        """The inference graph: the detector's outputs (what export and deployment see)."""
        return self.stack(images, intrinsics, cam2ego)

    # -------------------------------------------------------------- training
    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        out = self.stack.forward_train(batch)
        size = int(batch["images"].shape[0])
        loss_det, loss_lm = out.losses["loss_det"], out.losses["loss_lm"]
        loss = self.loss_weights["det"] * loss_det + self.loss_weights["lm"] * loss_lm
        t = out.caption_targets
        loss_mta = self.mta_loss(
            captions=self.bla_texts(t["captions"]), query_index=t["query_index"], caption_mask=t["caption_mask"],
            valid=t["valid"], batch_size=size, **self.mta_step_inputs(t),  # e.g. gt_index for an added objective
        )
        total = loss + loss_mta
        logged = {"train/loss": total.detach(), "train/loss_det": loss_det.detach(), "train/loss_lm": loss_lm.detach()}
        logged.update({f"train/{k}": out.losses[k].detach() for k in ("loss_cls", "loss_bbox", "loss_heatmap")
                       if k in out.losses})
        self.log_dict(logged, batch_size=size, on_step=True, on_epoch=True, prog_bar=False)
        self.log("loss", total.detach(), batch_size=size, prog_bar=True, logger=False)
        return total

    def bla_texts(self, captions: Sequence[str]) -> list[str]:
        """The text MTA embeds for each caption row (``bla_targets``): :func:`bla_target_texts`."""
        return bla_target_texts(captions, self.bla_targets)

    def mta_probe_forward(self) -> Any:
        """One training forward on a tiny synthetic batch, so MTA can read the head dimensions."""
        return self.stack.forward_train(probe_batch(self.device))

    # ------------------------------------------------------------ evaluation
    def build_metrics(self) -> dict[str, Any]:
        from mta_plugin.metrics import CaptionCoherence, DenseCaptioning, GTBoxCaptioning
        from mta_plugin.reference.detection_metric import ReferenceDetection

        cfg = self.metrics_cfg
        scorers = ("bleu", "cider", "rouge") + (("meteor",) if cfg["meteor"] else ())
        metrics: dict[str, Any] = {
            "captioning": DenseCaptioning(iou_thresholds=tuple(cfg["iou_thresholds"]), scorers=scorers,
                                          mode=cfg["mode"]),
        }
        if cfg["detection"]:
            # scores the NMS-free `det_*` boxes of predict (top 300 pairs), not the captioned ones
            metrics["detection"] = ReferenceDetection(class_frequencies=self.class_frequencies)
        if cfg["gt_box_captions"]:
            # what the captioner makes of GT boxes: m@IoU above is mostly the detector's recall at a low mAP
            metrics["gt_box_captioning"] = GTBoxCaptioning(scorers=scorers)
        if cfg["coherence"]:
            # each caption against its own box (class, direction, distance): no GT involved
            metrics["coherence"] = CaptionCoherence()
        if cfg["colour"] and cfg["gt_box_captions"]:
            from mta_plugin.data.synthetic.paint import PAINT_NAMES
            from mta_plugin.metrics import FactReadout

            probe_dim = self.stack.caption_head.box_proj.out_features
            metrics["colour"] = FactReadout(PAINT_NAMES, name="colour", probe_dim=probe_dim)
        if cfg["matched_captions"]:
            from mta_plugin.metrics import DetectionCaptionAgreement

            metrics["agreement"] = DetectionCaptionAgreement(classes=cfg["agreement_classes"])
        return metrics

    def _param_groups(self) -> list[dict[str, Any]]:
        """MTA's groups (the model, then the heads); the visual-adapter gates apart with ``optimizer.gate_lr``."""
        cfg = self.optim_cfg
        groups = self.mta_optimizer_param_groups(cfg["lr"], cfg["weight_decay"])
        adapter = getattr(self.stack.caption_head, "visual_adapter", None)
        if cfg["gate_lr"] is None or adapter is None:
            return groups
        gate_lr = cfg["gate_lr"]
        if isinstance(gate_lr, bool) or not isinstance(gate_lr, int | float) or gate_lr <= 0:
            raise MTAConfigError(f"Expected `optimizer.gate_lr` to be null or a positive number, got {gate_lr!r}")
        gates = {id(p) for p in adapter.parameters()}
        for group in groups:
            group["params"] = [p for p in group["params"] if id(p) not in gates]
        return [*[g for g in groups if g["params"]],
                {"params": list(adapter.parameters()), "lr": float(gate_lr), "weight_decay": 0.0}]

    def mta_manipulation_checks(self, loader: Any) -> dict[str, float]:
        """MTA's manipulation checks on ``loader`` (the val split) with the trained heads: ``mta/bla_cosine``,
        ``mta/bla`` (the loss), ``mta/dca_top1`` beside its chance ``mta/dca_top1_chance`` (1/M per batch, weighted
        like top-1), ``mta/dca_attention_entropy`` (ln N uniform, 0 collapsed) and ``mta/dca``, each averaged over
        the batches weighted by their objects; ``{}`` without an enabled MTA.

        Nothing of the model changes: the stack runs in eval mode (no BatchNorm statistics move), no backward
        runs, the random streams and MTA's counters are restored afterwards.
        """
        mta = self.mta_controller
        if mta is None or not mta.objectives:
            return {}
        counters, was_training = mta.stats.state_dict(), self.training
        sums: dict[str, float] = {}
        weight, batches = 0.0, 0
        self.eval()
        try:
            with torch.random.fork_rng(devices=[]), torch.enable_grad():  # the taps capture only with grad on
                for batch in loader:
                    batch = self.transfer_batch_to_device(batch, self.device, 0)
                    with mta.step():
                        t = self.stack.forward_train(batch).caption_targets
                        out = mta.compute(captions=self.bla_texts(t["captions"]), query_index=t["query_index"],
                                          caption_mask=t["caption_mask"], valid=t["valid"],
                                          **self.mta_step_inputs(t))
                    m = float(out.num_objects)
                    if m == 0:
                        continue
                    values = {**{k: float(v) for k, v in out.terms.items()},
                              **{k: float(v) for k, v in out.metrics.items() if v is not None}}
                    for key, value in values.items():
                        sums[key] = sums.get(key, 0.0) + m * value
                    weight, batches = weight + m, batches + 1  # chance 1/m, weighted by m: one per batch
        finally:
            mta.stats.load_state_dict(counters)
            self.train(was_training)
        if not weight:
            return {}
        checks = {f"mta/{k}": v / weight for k, v in sorted(sums.items())}
        if "mta/dca_top1" in checks:
            checks["mta/dca_top1_chance"] = batches / weight
        return checks

    def predict_batch(self, batch: Mapping[str, Any]) -> list[dict[str, Any]]:
        g, m = self.generation, self.metrics_cfg
        return self.stack.predict(dict(batch), max_new_tokens=g["max_new_tokens"], top_p=g["top_p"],
                                  temperature=g["temperature"], gt_box_captions=bool(m["gt_box_captions"]),
                                  gt_box_max_objects=m["gt_box_max_objects"],
                                  matched_captions=bool(m["matched_captions"]))

    def on_validation_epoch_start(self) -> None:
        self._val_metrics = self.build_metrics()

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        preds = [{k: (v.detach().cpu() if torch.is_tensor(v) else v) for k, v in p.items()}
                 for p in self.predict_batch(batch)]
        targets = [{k: (v.cpu() if torch.is_tensor(v) else v) for k, v in t.items()} for t in batch_targets(batch)]
        assert self._val_metrics is not None
        for metric in self._val_metrics.values():
            metric.update(preds, targets)

    def on_validation_epoch_end(self) -> None:
        if not self._val_metrics:
            return
        values: dict[str, float] = {}
        for metric in self._val_metrics.values():
            values.update({k: float(v) for k, v in metric.compute().items()})  # 0-d tensors
        keep = {k: v for k, v in values.items() if isinstance(v, float | int) and math.isfinite(float(v))}
        main = ("mAP", "NDS", "CIDEr@0.5", "BLEU-4@0.5", "ROUGE-L@0.5", "CIDEr@0.25", "GT-CIDEr", "GT-NLL")
        shown = {f"val/{k}": float(v) for k, v in keep.items() if k in main}
        self.log_dict({f"val/{k}": float(v) for k, v in keep.items() if k not in main}, sync_dist=False)
        self.log_dict(shown, prog_bar=True, sync_dist=False)
        self._val_metrics = None

    # ------------------------------------------------------------- optimizer
    def configure_optimizers(self) -> Any:
        cfg = self.optim_cfg
        optimizer = torch.optim.AdamW(self._param_groups(), lr=cfg["lr"])
        if cfg["scheduler"] in (None, "none"):
            return optimizer
        if cfg["scheduler"] != "cosine":
            raise MTAConfigError(f"Expected `optimizer.scheduler` to be 'cosine' or 'none', got {cfg['scheduler']!r}")
        total = max(int(self.trainer.estimated_stepping_batches), 1)
        warmup = int(cfg["warmup_steps"])

        def factor(step: int) -> float:
            if step < warmup:
                return (step + 1) / max(warmup, 1)
            progress = (step - warmup) / max(total - warmup, 1)
            return 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))

        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}


def probe_batch(device: torch.device | str = "cpu", image_size: tuple[int, int] = (64, 36)) -> dict[str, Any]:
    """A one-sample batch in the data contract with one object in front of the ego car."""
    w, h = image_size
    intr = torch.tensor([[w / 2.0, 0.0, w / 2.0], [0.0, w / 2.0, h / 2.0], [0.0, 0.0, 1.0]])
    # camera looking along +x of the ego frame (x forward, y left, z up → camera z forward, x right, y down)
    cam2ego = torch.tensor([[0.0, 0.0, 1.0, 1.5], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 1.5], [0.0, 0.0, 0.0, 1.0]])
    box = torch.tensor([[8.0, 0.0, 0.8, 1.9, 4.5, 1.6, 0.0, 0.0, 0.0]])
    return {
        "images": torch.rand(1, 6, 3, h, w, device=device),
        "intrinsics": intr.expand(1, 6, 3, 3).to(device),
        "cam2ego": cam2ego.expand(1, 6, 4, 4).to(device),
        "gt_boxes": [box.to(device)],
        "gt_labels": [torch.zeros(1, dtype=torch.long, device=device)],
        "gt_attributes": [torch.full((1,), -1, dtype=torch.long, device=device)],
        "gt_num_pts": [torch.ones(1, dtype=torch.long, device=device)],
        "gt_captions": [["a car about 8 meters away in front of the ego car ."]],
        "ann_tokens": [["probe"]],
        "sample_tokens": ["probe"],
        "scene_meta": [{"scene_token": "probe", "scene_name": "probe", "description": "", "weather": "sunny",
                        "time_of_day": "day"}],
    }
