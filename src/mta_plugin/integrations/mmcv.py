"""MTA for mmcv 1.x stacks (TOD3Cap, BEVFormer, StreamPETR, UniAD, ... on mmdet3d < 1.0).

mmcv 1.x's runner calls ``model.train_step(data, optimizer)``; mmdet's ``BaseDetector.train_step`` runs
``forward_train`` and ``_parse_losses`` (the sum of every key containing ``loss``), and the runner's
``OptimizerHook`` back-propagates that sum. Under ``MMDistributedDataParallel(find_unused_parameters=True)``
only what ``train_step`` returns reaches DDP, so MTA's loss is built inside ``forward_train`` and returned
in the detector's loss dict (``docs/recipes/tod3cap_mmcv.md``). This module gives the detector what it
needs for that, and the runner hooks that keep the rest of the run as it is without MTA:

* :func:`attach_mta` — the last line of the detector's ``__init__``: ``MTA.attach`` from the config's
  ``mta=dict(...)`` (None without it), with the heads kept out of the user's ``init_weights()`` /
  ``init_cfg`` and a warning for strings that mmcv's ``Config.pretty_text`` cannot print;
* :func:`mta_step_inputs` / :func:`first_occurrences` — ``MTA.compute``'s inputs from the rows of a
  per-sample caption loop over the assigner's matched positives (TOD3Cap's ``caption_head``);
* :func:`mta_loss_dict` — MTA's entries of the loss dict, the same keys on every rank and step;
* with mmcv 1.x installed, registered in ``mmcv.runner.HOOKS`` (``mta_plugin.integrations._mmcv_hooks``):
  ``MTAOptimizerHook`` / ``MTAFp16OptimizerHook`` (``grad_clip`` clips the stack and the heads each by its
  own norm) and ``MTACheckpointHook`` (a ``CheckpointHook`` that also writes the bare detector's
  checkpoint and saves the random streams, so a resume continues bitwise).

The first four need no mmcv (``import mta_plugin.integrations.mmcv`` works without it); the hooks are
there only with mmcv 1.x. In the config::

    custom_imports = dict(imports=['mta_plugin.integrations.mmcv'], allow_failed_imports=False)
    optimizer_config = dict(type='MTAOptimizerHook', grad_clip=dict(max_norm=35, norm_type=2))
    checkpoint_config = dict(type='MTACheckpointHook', interval=1)
"""

from __future__ import annotations

import importlib.util
import types
import warnings
from collections.abc import Mapping, Sequence
from contextlib import nullcontext
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

from mta_plugin.config import MTAConfig
from mta_plugin.core import MTA, AlignmentOutput, get_mta
from mta_plugin.errors import MTAConfigError, MTAWarning
from mta_plugin.objectives import require_dimensions
from mta_plugin.step_inputs import caption_mask_from_labels

LOSS_KEY = "loss_mta"
"""The loss-dict key of ``λ1·L_BLA + λ2·L_DCA``: it contains ``loss``, so ``_parse_losses`` sums it."""

LOG_PREFIX = "mta_"
"""Prefix of the logged-only entries (``mta_bla``, ``mta_dca``, ``mta_num_objects``): no ``loss`` in them."""

_HOOK_NAMES = ("MTAOptimizerHook", "MTAFp16OptimizerHook", "MTACheckpointHook")


def _hooks_unavailable() -> str | None:
    """Why mmcv 1.x's hooks cannot be defined here (None: they can)."""
    if importlib.util.find_spec("mmcv") is None:
        return "mmcv is not installed"
    import mmcv

    version = str(getattr(mmcv, "__version__", "?"))
    if not version.startswith("1."):
        return (f"mmcv {version} is installed, and its runner hooks exist in mmcv 1.x only (for mmcv 2.x / mmengine "
                "stacks use mta_plugin.integrations.mmengine)")
    return None


_UNAVAILABLE = _hooks_unavailable()
if _UNAVAILABLE is None:  # mmcv 1.x: define and register the hooks (an mmcv 1.x that fails to import raises here)
    from mta_plugin.integrations._mmcv_hooks import (  # noqa: F401  (re-exported; importing registers them)
        MTACheckpointHook,
        MTAFp16OptimizerHook,
        MTAOptimizerHook,
    )


def __getattr__(name: str) -> Any:
    if name in _HOOK_NAMES:
        raise ModuleNotFoundError(
            f"`mta_plugin.integrations.mmcv.{name}` needs mmcv 1.x: {_UNAVAILABLE}. HINT: pip install "
            "\"setuptools<70\" && MMCV_WITH_OPS=0 pip install --no-build-isolation mmcv==1.7.2 (or your stack's "
            "mmcv-full 1.x)"
        )
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# ----------------------------------------------------------------------------------------------------- attach
def attach_mta(model: nn.Module, mta: Mapping[str, Any] | MTAConfig | None, text_encoder: Any = None) -> MTA | None:
    """Attach MTA to an mmcv 1.x detector from its config's ``mta=dict(...)``: the last line of its ``__init__``.

    ``self.mta_controller = attach_mta(self, mta, text_encoder=mta_text_encoder)``, after every tapped module
    exists. The heads become ``self.mta``; ``build_optimizer`` and ``MMDistributedDataParallel``, which come
    after the build, then see them. On top of :meth:`MTA.attach` it

    * returns None when ``mta`` is None or empty (stage-1 configs) or disabled (``enabled=False``): the
      detector is then exactly the bare one;
    * requires every head width in the config (a registry build runs no probe forward);
    * keeps the heads out of the detector's ``init_weights()``: mmcv's ``BaseModule.init_weights`` applies a
      layer-type ``init_cfg`` (``dict(type='Xavier', layer='Linear')``) to every submodule, the heads
      included, from the global stream; the detector's ``init_weights`` now runs with the heads detached,
      so the heads keep their own initialisation (``mta.seed``) and the detector initialises as without MTA;
    * warns (:class:`~mta_plugin.errors.MTAWarning`) about strings of an mmcv ``ConfigDict`` that hold a
      single quote, such as the select ``"['all_cls_scores'][-1]"``: mmcv 1.x's ``Config.pretty_text``
      (``cfg.dump``; TOD3Cap's ``train.py`` calls both before building the model) wraps strings in single
      quotes without escaping them and fails. Write ``'["all_cls_scores"][-1]'``.

    Args:
        model: the detector (``self`` in its ``__init__``).
        mta: the ``mta`` mapping of the model config (a ``ConfigDict``), an :class:`MTAConfig`, or None.
        text_encoder: a frozen text encoder object, or None for ``mta.text_encoder``.

    Raises:
        MTAConfigError: a head width is not set, or anything :meth:`MTA.attach` refuses.
    """
    if not mta:
        return None
    if type(mta).__module__.split(".")[0] == "mmcv":
        _warn_unprintable_strings(mta)
    config = MTAConfig.from_dict(mta)
    if not config.active:
        return None
    require_dimensions(config, "the model config's `mta=dict(...)`")
    controller = MTA.attach(model, config, text_encoder=text_encoder)
    _guard_init_weights(model)
    return controller


def _guard_init_weights(model: nn.Module) -> None:
    """Make ``model.init_weights()`` run with the heads detached (an instance attribute over the class's method)."""
    if "init_weights" in vars(model) or not callable(getattr(type(model), "init_weights", None)):
        return
    model.init_weights = types.MethodType(_init_weights_without_heads, model)


def _init_weights_without_heads(self: nn.Module, *args: Any, **kwargs: Any) -> Any:
    """The detector class's own ``init_weights``, run on the bare detector (heads and hooks off for the call)."""
    mta = get_mta(self)
    with mta.detached() if mta is not None else nullcontext():
        return type(self).init_weights(self, *args, **kwargs)


def unprintable_strings(config: Mapping[str, Any], prefix: str = "") -> list[str]:
    """The keys (dotted) of the strings that mmcv 1.x's ``Config.pretty_text`` cannot print: those with a ``'``.

    ``pretty_text`` writes a string value as ``f"'{v}'"``; a list is written with ``str(list)``, which
    quotes its strings correctly, so only strings held directly by a dict (or by a dict in a list of
    dicts) are at fault.

    Example:
        >>> unprintable_strings({"dca": {"cls_tap": "head|['scores'][-1]", "box_tap": 'head|["boxes"][-1]'}})
        ['dca.cls_tap']
    """
    found: list[str] = []
    for key, value in config.items():
        where = f"{prefix}{key}"
        if isinstance(value, str) and "'" in value:
            found.append(where)
        elif isinstance(value, Mapping):
            found += unprintable_strings(value, f"{where}.")
        elif isinstance(value, list) and value and all(isinstance(v, Mapping) for v in value):
            for i, item in enumerate(value):
                found += unprintable_strings(item, f"{where}[{i}].")
    return found


def _warn_unprintable_strings(config: Mapping[str, Any]) -> None:
    keys = unprintable_strings(config)
    if keys:
        shown = ", ".join(f"`mta.{k}`" for k in keys)
        warnings.warn(
            f"Expected the strings of the mmcv config's `mta=dict(...)` to hold no single quote, got one in {shown}: "
            "mmcv 1.x's `Config.pretty_text` (used by `cfg.dump` and TOD3Cap's train.py before the model is built) "
            "wraps strings in single quotes without escaping them, and yapf then fails with a syntax error. "
            "HINT: quote the keys of a select with double quotes, e.g. select='[\"all_cls_scores\"][-1]'.",
            MTAWarning,
            stacklevel=3,
        )


# ------------------------------------------------------------------------------------------------- step inputs
def first_occurrences(index: torch.Tensor) -> torch.Tensor:
    """True where an index appears for the first time (``[K]`` bool, on ``index``'s device).

    TOD3Cap's ``caption_head`` repeats positives when a sample has fewer than 8: a repeat is the same object,
    so it is no new row for BLA and must not be a negative of itself in DCA's contrastive loss.

    Example:
        >>> first_occurrences(torch.tensor([3, 3, 8, 3]))
        tensor([ True, False,  True, False])
    """
    seen: set[int] = set()
    flags = []
    for i in index.tolist():
        flags.append(i not in seen)
        seen.add(i)
    return torch.tensor(flags, dtype=torch.bool, device=index.device)


def mta_step_inputs(
    rows: Sequence[tuple[int, torch.Tensor, torch.Tensor, torch.Tensor]],
    captions: Sequence[Sequence[str]],
    ignore_index: int = 0,
) -> dict[str, Any]:
    """:meth:`MTA.compute`'s inputs from the rows of a per-sample caption loop, in the loop's order.

    The detector's caption loop calls the captioner once per sample on that sample's matched positives; with
    ``call: all`` the taps concatenate those calls in call order, so row ``m`` of the step is the ``m``-th
    row of this list.

    Args:
        rows: one ``(sample, queries, gt_index, labels)`` per captioner call: the sample's index in the batch,
            the matched queries it captions (TOD3Cap: ``pos_inds[sampled_indices]``), their GT objects
            (``pos_assigned_gt_inds[sampled_indices]``) and the LM labels ``[K, T]`` of those rows, unshifted.
        captions: per sample, the caption string of each GT object (BLA's text targets; TOD3Cap's dataset
            gives them as ``gt_captiontexts_3d``).
        ignore_index: the label of unsupervised positions (TOD3Cap: 0, its padding and prompt).

    Returns:
        ``captions`` (per row), ``query_index`` ``[M, 2]`` (sample, query) into the detector's ``[B, Q, C]``
        outputs, ``caption_mask`` ``[M, T]`` (True where the logits predict a caption token: ``logits[t]``
        predicts ``labels[t + 1]``; calls with shorter captions right-padded with False, as ``call: all`` pads
        their logits) and ``valid`` ``[M]`` (False for a repeated positive).

    Example:
        >>> rows = [(0, torch.tensor([11, 4]), torch.tensor([1, 0]), torch.tensor([[0, 7, 2], [0, 9, 2]])),
        ...         (1, torch.tensor([3, 3]), torch.tensor([0, 0]), torch.tensor([[0, 5, 6, 2], [0, 5, 6, 2]]))]
        >>> got = mta_step_inputs(rows, [["car", "bus"], ["cone"]])
        >>> got["query_index"].tolist(), got["captions"], got["valid"].tolist()
        ([[0, 11], [0, 4], [1, 3], [1, 3]], ['bus', 'car', 'cone', 'cone'], [True, True, True, False])
        >>> got["caption_mask"].int().tolist()
        [[1, 1, 0, 0], [1, 1, 0, 0], [1, 1, 1, 0], [1, 1, 1, 0]]
    """
    if not rows:
        raise MTAConfigError("Expected at least one caption row (one `(sample, queries, gt_index, labels)`), got none")
    query_index, texts, valid, masks = [], [], [], []
    for sample, queries, gt_index, labels in rows:
        query_index.append(torch.stack([torch.full_like(queries, sample), queries], dim=1))
        texts += [captions[sample][i] for i in gt_index.tolist()]
        valid.append(first_occurrences(queries))
        masks.append(caption_mask_from_labels(labels, ignore_index=ignore_index))
    width = max(m.shape[1] for m in masks)
    mask = torch.cat([F.pad(m, (0, width - m.shape[1])) for m in masks])
    return {"captions": texts, "query_index": torch.cat(query_index), "caption_mask": mask, "valid": torch.cat(valid)}


def mta_loss_dict(mta: MTA, out: AlignmentOutput) -> dict[str, torch.Tensor]:
    """MTA's entries of the detector's loss dict: the same keys, in the same order, on every rank and step.

    ``loss_mta`` (``λ1·L_BLA + λ2·L_DCA``, with gradient) contains ``loss``: mmdet's ``_parse_losses`` sums it
    into the loss that is back-propagated. ``mta_<objective>`` (the unweighted terms: ``mta_bla``,
    ``mta_dca``) and ``mta_num_objects`` are detached and only logged. Under DDP ``_parse_losses``
    all-reduces every entry and asserts that each rank has as many: a term that was not computed on a step
    (a skipped non-finite step) is written as 0, never left out.

    Args:
        mta: the detector's controller (its objectives name the keys).
        out: this step's :meth:`MTA.compute` result.
    """
    zero = out.loss.detach() * 0
    entries = {LOSS_KEY: out.loss}
    for objective in mta.objectives:
        term = out.terms.get(objective.name)
        entries[f"{LOG_PREFIX}{objective.name}"] = term.detach() if term is not None else zero
    entries[f"{LOG_PREFIX}num_objects"] = zero + float(out.num_objects)
    return entries
