"""``GTBoxCaptioning``: the captioner's own quality, from ground-truth boxes (no localisation in it), DDP-safe.

m@IoU=k (:class:`~mta_plugin.metrics.DenseCaptioning`) multiplies caption quality by the detector's
recall at IoU k; at a low mAP it mostly measures the recall. This metric scores what the captioner
makes of perfectly localised objects: for each captioned GT object, the caption generated from its
GT box token against its GT caption(s), with the package's COCO scorers
(:func:`~mta_plugin.metrics.functional.caption_scores`: PTB tokenization, corpus BLEU-4, CIDEr-D and
ROUGE-L as pycocoevalcap's ``COCOEvalCap`` reports them), and the teacher-forced cross-entropy of the
GT captions per token (the LM loss, on the evaluated split).

Keys of :meth:`GTBoxCaptioning.compute` (also in :data:`GT_BOX_METRICS`):

* ``GT-CIDEr``, ``GT-BLEU-4``, ``GT-ROUGE-L`` (``GT-METEOR`` with the ``meteor`` scorer and Java);
* ``GT-NLL``: summed cross-entropy / summed token count over every object (nats per caption token,
  the tokens the LM loss supervises: caption words and ``</s>``), ``GT-PPL`` = ``exp(GT-NLL)``;
* ``GT-objects``: how many GT objects were captioned.

With no object, every value but ``GT-objects`` is NaN (left out of the logger, ``null`` in JSON).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from itertools import chain, islice
from typing import Any, ClassVar

import torch

from mta_plugin.errors import DataFormatError, MTAConfigError
from mta_plugin.metrics._sync import TypedListStateMetric
from mta_plugin.metrics._text_state import decode_texts, encode_texts
from mta_plugin.metrics.functional.captions import CAPTION_SCORERS, caption_scores
from mta_plugin.metrics.functional.dense_captioning import meteor_available
from mta_plugin.metrics.functional.meteor import shared_meteor_scorer

_SCORE_NAMES = {"cider": ("CIDEr", "GT-CIDEr"), "bleu": ("BLEU-4", "GT-BLEU-4"),
                "rouge": ("ROUGE-L", "GT-ROUGE-L"), "meteor": ("METEOR", "GT-METEOR")}
GT_BOX_METRICS = ("GT-CIDEr", "GT-BLEU-4", "GT-ROUGE-L", "GT-METEOR", "GT-NLL", "GT-PPL", "GT-objects")
"""Every key :class:`GTBoxCaptioning` can return."""

PRED_KEYS = ("gt_box_index", "gt_box_captions", "gt_box_nll", "gt_box_tokens")
"""The per-sample prediction fields it reads (what :meth:`TOD3CapLite.predict` returns with ``gt_box_captions``)."""


class GTBoxCaptioning(TypedListStateMetric):
    """Captions generated from GT boxes (COCO scores) and the teacher-forced NLL of the GT captions.

    ``update`` keeps, per captioned GT object, the generated caption, its references (read from the
    targets at ``gt_box_index``) as uint8 tensors (gathered across ranks like
    :class:`~mta_plugin.metrics.DenseCaptioning`'s), and adds the summed NLL and token count to two
    ``sum``-reduced states. ``compute`` scores the gathered set at once (CIDEr-D's document
    frequencies are those of every rank's references).

    Args:
        scorers: any of ``"bleu"``, ``"cider"``, ``"rouge"``, ``"meteor"``.
        on_missing_meteor: without Java, ``"warn"`` (``GT-METEOR`` left out) or ``"raise"``.
        workers: cores for the scorers (see :func:`~mta_plugin.metrics.functional.caption_scores`).
        kwargs: passed to :class:`torchmetrics.Metric`.

    Raises:
        MTAConfigError: for an unknown scorer.

    Example:
        >>> metric = GTBoxCaptioning(scorers=("bleu", "rouge"))
        >>> metric.update([{"gt_box_index": torch.tensor([1]), "gt_box_captions": ["a red car on the left"],
        ...                 "gt_box_nll": torch.tensor([3.0]), "gt_box_tokens": torch.tensor([6])}],
        ...               [{"captions": ["", "a red car on the left."]}])
        >>> {k: round(float(v), 4) for k, v in metric.compute().items()}
        {'GT-BLEU-4': 1.0, 'GT-ROUGE-L': 1.0, 'GT-NLL': 0.5, 'GT-PPL': 1.6487, 'GT-objects': 1.0}
    """

    is_differentiable = False
    higher_is_better = None  # the scores: higher; GT-NLL / GT-PPL: lower
    full_state_update = False
    STATE_SPECS: ClassVar[dict[str, tuple[torch.dtype, tuple[int, ...]]]] = {
        "candidate_text": (torch.uint8, ()),
        "reference_text": (torch.uint8, ()),
        "reference_count": (torch.int64, ()),
    }

    def __init__(self, scorers: Sequence[str] = ("bleu", "cider", "rouge"), on_missing_meteor: str = "warn",
                 workers: int | None = None, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        if isinstance(scorers, str) or not scorers or any(s not in CAPTION_SCORERS for s in scorers):
            raise MTAConfigError(f"Expected `scorers` to be a non-empty list from {CAPTION_SCORERS}, got {scorers!r}")
        self.scorers = tuple(s for s in scorers if s != "meteor" or meteor_available(on_missing_meteor))
        self.workers = workers
        self._add_list_states()
        self.add_state("nll_sum", default=torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("token_count", default=torch.zeros((), dtype=torch.int64), dist_reduce_fx="sum")

    def update(self, preds: Sequence[Mapping], targets: Sequence[Mapping]) -> None:
        """Keep one batch's GT-box captions and add its NLL.

        Args:
            preds: per sample ``{"gt_box_index": [G] int, "gt_box_captions": list[str] (G),
                "gt_box_nll": [G] summed NLL, "gt_box_tokens": [G] token counts, ...}``.
            targets: per sample ``{"captions": list[str] | list[list[str]], ...}``, indexed by
                ``gt_box_index``.

        Raises:
            DataFormatError: naming the sample and field at fault.
        """
        if len(preds) != len(targets):
            raise DataFormatError(f"Expected as many `preds` as `targets`, got {len(preds)} and {len(targets)}")
        candidates: list[str] = []
        references: list[list[str]] = []
        nll = torch.zeros((), dtype=torch.float64)
        tokens = torch.zeros((), dtype=torch.int64)
        for i, (pred, target) in enumerate(zip(preds, targets)):
            index, texts, row_nll, row_tokens = _checked_fields(pred, i)
            captions = target.get("captions")
            if captions is None or any(not 0 <= g < len(captions) for g in index):
                raise DataFormatError(
                    f"Expected `targets[{i}]['captions']` to hold the GT objects {index} of `gt_box_index`, got "
                    f"{'none' if captions is None else len(captions)}"
                )
            candidates += texts
            references += [[captions[g]] if isinstance(captions[g], str) else list(captions[g]) for g in index]
            nll += row_nll.sum()
            tokens += row_tokens.sum()
        self.candidate_text.append(encode_texts(candidates).to(self.device))
        self.reference_text.append(encode_texts(list(chain.from_iterable(references))).to(self.device))
        self.reference_count.append(torch.tensor([len(r) for r in references], dtype=torch.int64,
                                                 device=self.device))
        self.nll_sum += nll.to(self.device)
        self.token_count += tokens.to(self.device)

    def compute(self) -> dict[str, torch.Tensor]:
        """``GT-CIDEr``, ``GT-BLEU-4``, ``GT-ROUGE-L`` (+ ``GT-METEOR``), ``GT-NLL``, ``GT-PPL``, ``GT-objects``.

        Returns:
            0-d float64 tensors (see the module docstring for each key).
        """
        candidates = decode_texts(self._state_tensor("candidate_text"))
        rest = iter(decode_texts(self._state_tensor("reference_text")))
        references = [list(islice(rest, n)) for n in self._state_tensor("reference_count").tolist()]
        out: dict[str, float] = {}
        if candidates:
            meteor = shared_meteor_scorer() if "meteor" in self.scorers else None
            scores = caption_scores(candidates, references, self.scorers, "ptb", meteor, self.workers)
            out.update({name: float(scores[key]) for s, (key, name) in _SCORE_NAMES.items() if s in self.scorers})
        else:
            out.update({name: math.nan for s, (_, name) in _SCORE_NAMES.items() if s in self.scorers})
        count = int(self.token_count)
        nll = float(self.nll_sum) / count if count else math.nan
        out["GT-NLL"] = nll
        out["GT-PPL"] = math.exp(nll) if math.isfinite(nll) else math.nan
        out["GT-objects"] = float(len(candidates))
        return self._as_tensors(out)


def _checked_fields(pred: Mapping, i: int) -> tuple[list[int], list[str], torch.Tensor, torch.Tensor]:
    missing = [k for k in PRED_KEYS if k not in pred]
    if missing:
        raise DataFormatError(
            f"Expected `preds[{i}]` to have the GT-box caption fields {list(PRED_KEYS)}, missing {missing}. "
            "HINT: predict with `gt_box_captions=True`."
        )
    index = torch.as_tensor(pred["gt_box_index"]).reshape(-1).tolist()
    texts = list(pred["gt_box_captions"])
    nll = torch.as_tensor(pred["gt_box_nll"], dtype=torch.float64).reshape(-1).cpu()
    tokens = torch.as_tensor(pred["gt_box_tokens"]).reshape(-1).to("cpu", torch.int64)
    if not len(index) == len(texts) == len(nll) == len(tokens):
        raise DataFormatError(
            f"Expected `preds[{i}]`'s {list(PRED_KEYS)} to have one entry per GT object, got lengths "
            f"{[len(index), len(texts), len(nll), len(tokens)]}"
        )
    return index, texts, nll, tokens
