"""The heads compute in their parameters' dtype, outside any autocast region.

Under ``torch.autocast`` (Lightning's ``precision="bf16-mixed"`` / ``"16-mixed"``) the tapped outputs arrive
in bf16/fp16. The heads cast them to their own parameter dtype (fp32 unless the user converted the whole
model) and run with autocast disabled: their matmuls, the cosine normalisation and the InfoNCE logits are
then fp32. This is on purpose. DCA's pooled vectors are convex combinations of N prompts initialised at
``std 0.02``; the objects differ from each other by far less than the bf16 resolution (2^-8 relative), so
under bf16 autocast the contrastive logits and their gradients were rounding noise (measured: relative
gradient error > 1 on the DCA projections of a toy stack). The cast is differentiable, so gradients flow
back into the detector and the captioner in their own dtype. The heads are small, so fp32 costs nothing
worth measuring.
"""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext

import torch


def no_autocast(device: torch.device) -> AbstractContextManager:
    """A context disabling autocast for ``device``'s type (a no-op where autocast is not supported)."""
    try:
        return torch.autocast(device_type=device.type, enabled=False)
    except RuntimeError:  # a device type autocast does not know
        return nullcontext()
