"""The two training-only alignment heads. Plain ``nn.Module``s: they know nothing of Lightning or hooks."""

from mta_plugin.heads.bla import BLAHead, BLAOutput
from mta_plugin.heads.dca import (
    DCAHead,
    DCAOutput,
    PromptPool,
    WeightRef,
    attention_entropy,
    masked_mean_over_tokens,
    project_through_output_embedding,
)

__all__ = [
    "BLAHead",
    "BLAOutput",
    "DCAHead",
    "DCAOutput",
    "PromptPool",
    "WeightRef",
    "attention_entropy",
    "masked_mean_over_tokens",
    "project_through_output_embedding",
]
