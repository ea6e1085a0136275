"""Building the step inputs of :meth:`mta_plugin.core.MTA.compute` without off-by-one mistakes.

**The caption-mask convention.** ``caption_mask[m, t]`` is True where the captioning logits at
position ``t`` *predict* a token of object ``m``'s caption (the positions whose cross-entropy the LM
loss counts). In a causal LM the logits at ``t`` predict the token at ``t + 1``. With 3 caption tokens
``a b c`` after a ``<s>`` and no visual prefix::

    position t      0    1    2    3
    input token     <s>  a    b    c
    logits[t] predicts a  b    c    </s>
    labels (HF)     -100 a    b    c          (Hugging Face: labels[t] is the token at t; the model shifts)
    caption_mask    T    T    T    F          = labels[:, 1:] != -100, then a False last column

(with ``</s>`` supervised as well, its label sits at position 4 and ``caption_mask[3]`` is True).
The common mistake is ``labels != -100``: True at the positions *of* the tokens (1, 2, 3), one too
far right. It passes every shape check; :func:`caption_mask_from_labels` gives the right mask, and
MTA warns once when a mask covers the last logits position of every row, where that mistake shows.
"""

from __future__ import annotations

import torch

from mta_plugin.errors import ShapeError


def caption_mask_from_labels(labels: torch.Tensor, ignore_index: int = -100) -> torch.Tensor:
    """``caption_mask`` ``[M, T]`` from Hugging Face causal-LM ``labels`` ``[M, T]`` (unshifted).

    Position ``t`` is True when the logits there predict a supervised token, i.e. when
    ``labels[:, t + 1] != ignore_index``; the last position predicts nothing and is False.

    Example:
        >>> labels = torch.tensor([[-100, 5, 6, 7]])  # <s> a b c, the caption a b c supervised
        >>> caption_mask_from_labels(labels)
        tensor([[ True,  True,  True, False]])
    """
    if not isinstance(labels, torch.Tensor) or labels.dim() != 2 or labels.dtype.is_floating_point:
        got = f"{labels.dtype} {tuple(labels.shape)}" if isinstance(labels, torch.Tensor) else type(labels).__name__
        raise ShapeError(f"Expected `labels` to be an integer tensor [M, T] of token ids, got {got}")
    mask = torch.zeros(labels.shape, dtype=torch.bool, device=labels.device)
    mask[:, :-1] = labels[:, 1:] != ignore_index
    return mask
