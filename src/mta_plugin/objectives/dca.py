"""DCA as an objective: detection outputs (class scores, box codes) against the caption logits of each object."""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

from mta_plugin.config import DCAConfig
from mta_plugin.errors import MTAConfigError, MTAError, MTAWarning, ShapeError, TapError
from mta_plugin.heads import DCAHead, WeightRef, masked_mean_over_tokens
from mta_plugin.heads._precision import no_autocast
from mta_plugin.objectives.base import Objective, ObjectiveTerm, StepBatch, expect_rows, last_dim
from mta_plugin.objectives.registry import register_objective
from mta_plugin.taps import TapSpec


@register_objective
class DCAObjective(Objective):
    """DCA (``mta.dca``): taps ``dca_cls``, ``dca_box``, ``dca_caption`` and :class:`DCAHead`.

    Rows whose ``caption_mask`` is all False are left out of DCA (a masked mean over no token is a zero
    vector) and counted (the counter ``dca_empty_rows``, and this step's count in the output field of the same
    name); a step where every kept row is empty skips DCA (the output field ``dca_skipped``, the counter
    ``dca_skipped_steps``; the loss is then a zero still connected to the head).
    """

    name = "dca"
    config_class = DCAConfig
    dimensions = {"num_classes": "num_classes", "box_dim": "box_dim", "caption_dim": "caption_dim"}
    counter_names = ("dca_empty_rows", "dca_skipped_steps")
    config: DCAConfig

    def __init__(self, config: DCAConfig, mta: Any) -> None:
        super().__init__(config, mta)
        self._warned_empty_captions = False
        self._warned_shifted_mask = False

    def tap_specs(self) -> dict[str, TapSpec]:
        return self.config.tap_specs()

    def probe_dimensions(self) -> dict[str, int]:
        taps = self.mta.taps
        return {
            "num_classes": last_dim(taps["dca_cls"].get(), "dca.cls_tap"),
            "box_dim": last_dim(taps["dca_box"].get(), "dca.box_tap"),
            "caption_dim": last_dim(taps["dca_caption"].get(), "dca.caption_tap", 3),
        }

    def build_head(self, dims: Mapping[str, int]) -> DCAHead:
        w_out = resolve_output_embedding(self.mta.model, self.config, dims["caption_dim"], stacklevel=5)
        return DCAHead.from_config(
            self.config,
            num_classes=dims["num_classes"],
            box_dim=dims["box_dim"],
            caption_dim=dims["caption_dim"],
            caption_projection="low_rank" if w_out is None else "output_embedding",
            output_embedding=w_out,
        )

    def rows(self) -> dict[str, int]:
        return self.tap_rows("dca_caption")

    def compute(self, batch: StepBatch) -> ObjectiveTerm:
        cls_rows, box_rows = self._detection_rows(batch.query_index)
        logits = self.tapped("dca_caption")
        expect_rows(logits, batch.rows, "dca_caption", self.mta.taps["dca_caption"].spec, ndim=3)
        mask = _checked_caption_mask(batch.caption_mask, logits).to(logits.device)
        self._warn_if_shifted(mask)
        keep, empty_rows, skipped = self._rows_to_align(batch.keep, mask)
        with no_autocast(logits.device):  # the reduction keeps the logits' own dtype (no autocast downcast)
            features = masked_mean_over_tokens(logits, mask)
        out = self.head(cls_rows[keep], box_rows[keep], features[keep])
        # the caption side's prompt-attention entropy: ln N is uniform, 0 collapsed (every object on one prompt)
        metrics = {"dca_top1": out.top1, "dca_attention_entropy": out.attention_entropy}
        return ObjectiveTerm(out.loss, metrics, {"dca_empty_rows": empty_rows, "dca_skipped": skipped})

    def diagnostics(self, out: Any) -> dict[str, torch.Tensor | float]:
        return {
            "dca_empty_rows": float(out.outputs.get(self.name, {}).get("dca_empty_rows", 0)),
            "dca_skipped_steps": float(self.counters["dca_skipped_steps"]),
        }

    def _detection_rows(self, query_index: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        if query_index is None:
            raise MTAError("Expected `query_index` (which detection query each captioned object is) for DCA")
        out = []
        for name in ("dca_cls", "dca_box"):
            value = self.tapped(name)
            spec = self.mta.taps[name].spec
            if not isinstance(value, torch.Tensor):
                raise TapError(
                    f"Expected tap `{name}` on `{spec.module}{spec.select}` to select a tensor, "
                    f"got {type(value).__name__}"
                )
            qi = query_index.to(value.device).long()
            if value.dim() == 3 and qi.dim() == 2 and qi.shape[-1] == 2:
                _check_index(qi[:, 0], value.shape[0], "query_index[:, 0] (batch)")
                _check_index(qi[:, 1], value.shape[1], "query_index[:, 1] (query)")
                out.append(value[qi[:, 0], qi[:, 1]])
            elif value.dim() == 2 and qi.dim() == 1:
                _check_index(qi, value.shape[0], "query_index")
                out.append(value[qi])
            else:
                raise ShapeError(
                    f"Expected tap `{name}` ({spec.module}{spec.select}) to give [B, Q, C] with query_index [M, 2], "
                    f"or [N, C] with query_index [M]; got {tuple(value.shape)} and {tuple(query_index.shape)}"
                )
        return out[0], out[1]

    def _rows_to_align(self, keep: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, int, bool]:
        """Leave rows whose caption mask is empty out of DCA (their feature would be a zero vector); count them.

        Returns the rows DCA uses, how many kept rows had an empty mask, and whether
        DCA is skipped this step because every kept row was empty (its loss is then a
        connected zero, so DDP still sees every head parameter used).
        """
        nonempty = mask.any(dim=1).to(keep.device)
        empty = int((keep & ~nonempty).sum())
        dca_keep = keep & nonempty
        skipped = bool(keep.any()) and not bool(dca_keep.any())
        self.counters["dca_empty_rows"] += empty
        self.counters["dca_skipped_steps"] += int(skipped)
        if empty and not self._warned_empty_captions:
            self._warned_empty_captions = True
            warnings.warn(
                f"{empty} captioned object(s) of this step have an all-False `caption_mask` row: they are left out "
                "of DCA (a masked mean over no token is a zero vector) and counted in `stats.dca_empty_rows` "
                f"(logged as `{self.mta.config.log_prefix}/dca_empty_rows`); a step where every row is empty skips "
                "DCA (`dca_skipped_steps`). HINT: mark padded rows with `valid=False`; check that the mask is True at "
                "the logits positions of each caption's tokens.",
                MTAWarning,
                stacklevel=4,
            )
        return dca_keep, empty, skipped

    def _warn_if_shifted(self, mask: torch.Tensor) -> None:
        """Warn once when the mask covers the last logits position of every row: the usual off-by-one.

        The last position of a causal LM's logits predicts the token after the sequence, which no caption
        has; a mask True there in every row most likely marks the positions *of* the caption tokens
        (``labels != -100``) instead of the positions that predict them (see :mod:`mta_plugin.step_inputs`).
        """
        if self._warned_shifted_mask or not self.config.check_caption_mask:
            return
        if mask.dim() == 2 and mask.shape[0] > 0 and mask.shape[1] > 1 and bool(mask[:, -1].all()):
            self._warned_shifted_mask = True
            warnings.warn(
                "`caption_mask` is True at the last logits position of every row: that position predicts the token "
                "after the sequence, so the mask likely marks the positions *of* the caption tokens (e.g. "
                "`labels != -100`) rather than the positions whose logits predict them, one step too far right. "
                "HINT: `mta_plugin.caption_mask_from_labels(labels)` for Hugging Face labels; if your logits are "
                "already aligned to their targets, set `mta.dca.check_caption_mask: false`.",
                MTAWarning,
                stacklevel=5,
            )


def resolve_output_embedding(
    model: nn.Module, dca: DCAConfig, caption_dim: int, stacklevel: int = 2
) -> WeightRef | None:
    """The LM output embedding ``W_out [V, H]`` that DCA's Φ^cap projects through, or None for ``low_rank``.

    ``mta.dca.output_embedding`` (a dotted parameter path relative to ``model``) wins; else, for ``auto`` and
    ``output_embedding``, the caption tap's module, then its ancestors (nearest first), then its descendants are
    asked for ``get_output_embeddings()`` (Hugging Face LMs; PEFT wrappers forward it) returning a module of
    ``model`` whose ``.weight`` is ``[caption_dim, H]``. Nothing is changed on the model. ``auto`` without a
    match falls back to ``low_rank`` with one :class:`MTAWarning` (attributed ``stacklevel`` frames up);
    ``output_embedding`` raises.

    Raises:
        MTAConfigError: a configured path that names no ``[caption_dim, H]`` tensor of ``model``, or
            ``caption_projection: output_embedding`` with nothing found.
    """
    mode = dca.caption_projection
    if mode == "low_rank":
        return None
    key = "mta.dca.output_embedding"
    if dca.output_embedding is not None:
        path = dca.output_embedding.strip(".")
        owner_path, _, name = path.rpartition(".")
        try:
            owner = model.get_submodule(owner_path)
        except AttributeError as err:
            raise MTAConfigError(
                f"Expected `{key}` to be a parameter path of `{type(model).__name__}`, but `{path}` does not "
                f"resolve ({err}). HINT: run `mta-inspect` or list `model.named_parameters()`."
            ) from None
        value = getattr(owner, name, None)
        if not isinstance(value, torch.Tensor) or value.dim() != 2 or value.shape[0] != caption_dim:
            got = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
            raise MTAConfigError(
                f"Expected `{key}` = `{path}` to be the LM's output embedding [V, H] with V = {caption_dim} "
                f"(the caption logits' width), got {got}"
            )
        return WeightRef(owner, name, path)
    names = {id(m): n for n, m in model.named_modules()}
    tap = dca.tap_specs()["dca_caption"].module
    parts = tap.split(".") if tap else []
    try:
        start = model.get_submodule(tap)
        ancestors = [model.get_submodule(".".join(parts[:i])) for i in range(len(parts) - 1, -1, -1)]
        candidates = [start, *ancestors, *(m for _, m in start.named_modules() if m is not start)]
    except AttributeError:  # a tap path TapSet resolves some other way: nothing to search from
        candidates = []
    seen, mismatched = set(), []
    for candidate in candidates:
        get = getattr(candidate, "get_output_embeddings", None)
        if id(candidate) in seen or not callable(get):
            continue
        seen.add(id(candidate))
        try:
            emb = get()
        except (NotImplementedError, AttributeError):
            continue
        weight = getattr(emb, "weight", None) if isinstance(emb, nn.Module) else None
        if not isinstance(weight, torch.Tensor) or weight.dim() != 2 or id(emb) not in names:
            continue
        path = f"{names[id(emb)]}.weight"
        if weight.shape[0] != caption_dim:
            mismatched.append(f"`{path}` {tuple(weight.shape)}")
            continue
        return WeightRef(emb, "weight", path)
    found = f"; found only {', '.join(mismatched)}, not V = {caption_dim}" if mismatched else ""
    if mode == "output_embedding":
        raise MTAConfigError(
            f"Expected `{key}` (the LM's output embedding [V, H], V = {caption_dim}) for "
            f"`mta.dca.caption_projection: output_embedding`, but none was set and `get_output_embeddings()` on "
            f"`{tap or '<root>'}`, its ancestors and descendants gave none{found}. HINT: set `{key}` to its "
            "parameter path, e.g. `caption_head.llm.lm_head.weight`."
        )
    warnings.warn(
        f"DCA found no LM output embedding near the caption tap `{tap or '<root>'}`{found}: Φ^cap falls back to "
        f"`low_rank` (a V-wide trainable layer, which stays at chance at V >= 32,000 in a synthetic retrieval "
        f"test; see docs/design.md). HINT: set `{key}` to the LM's output embedding "
        "parameter path (e.g. `caption_head.llm.lm_head.weight`), or `mta.dca.caption_projection: low_rank` "
        "to silence this.",
        MTAWarning,
        stacklevel=stacklevel,
    )
    return None


def _checked_caption_mask(mask: Any, logits: torch.Tensor) -> torch.Tensor:
    """``caption_mask`` as given, after checking it is a bool ``[M, T]`` tensor matching the caption logits."""
    if mask is None:
        raise MTAError("Expected `caption_mask` [M, T] for DCA, got None")
    if not isinstance(mask, torch.Tensor):
        raise MTAError(f"Expected `caption_mask` to be a bool tensor [M, T], got {type(mask).__name__}")
    if mask.dtype != torch.bool:
        values = f" with values in [{int(mask.min())}, {int(mask.max())}]" if mask.numel() else ""
        raise MTAError(
            f"Expected `caption_mask` to be a bool tensor (True at the logits positions of each caption's tokens), "
            f"got {mask.dtype}{values}. Integer token ids or a float weighting would be averaged as weights, "
            "silently. HINT: pass a bool mask, e.g. `labels != pad_id` or `attention_mask.bool()`, aligned with "
            "the logits' positions."
        )
    expected = tuple(logits.shape[:2])
    if tuple(mask.shape) != expected:
        raise ShapeError(
            f"Expected `caption_mask` to have shape {list(expected)} (rows, positions of the caption logits), "
            f"got {list(mask.shape)}"
        )
    return mask


def _check_index(index: torch.Tensor, size: int, name: str) -> None:
    if index.numel() and (int(index.min()) < 0 or int(index.max()) >= size):
        raise ShapeError(f"Expected `{name}` in [0, {size}), got values in [{int(index.min())}, {int(index.max())}]")
