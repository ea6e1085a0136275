"""Visual tokens into a frozen LLM through zero-init gated attention: TOD3Cap's (LLaMA-Adapter's) injection.

TOD3Cap adds its visual tokens to LLaMA-Adapter's adaption prompts, which the last layers of the frozen LLaMA attend
to through a separate softmax scaled by a zero-initialised gate. PEFT's adaption prompts are static, so the
reference stack's default (``visual_injection="prefix"``) feeds the visual tokens as ``inputs_embeds`` before the
caption instead. A frozen, caption-pretrained LM hardly reads such a prefix: in the positive control's regime an
oracle that hands the object token its colour reached a linear probe of 1.00 on that token and still left the
colour's NLL at ln 4 after 480 steps (the LM's attention, trained without a prefix, sits on the text). With
``visual_injection="adapter"`` this module does what TOD3Cap does instead:

for each of the LLM's last ``num_layers`` decoder layers, the attention output at every text position gets
``o_proj(g · softmax(q k_vᵀ / √d) v_v)``, with ``q = q_proj(h)`` the layer's own (frozen) query projection of its
input, ``k_v = k_proj(V)`` and ``v_v = v_proj(V)`` the layer's (frozen) key and value projections of the object's
visual tokens ``V`` ``[R, P, H]`` (no position encoding, as LLaMA-Adapter's prompts), and ``g`` a per-layer gate
initialised at 0, so the pretrained LM starts exactly as it was and the gate's gradient alone opens the path.
The visual tokens and gates train; the LLM stays frozen. It runs as forward hooks on the layers' ``self_attn``
modules, armed only inside :meth:`VisualAdapter.injecting`, so generation (with a KV cache) sees the same tokens at
every step.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from typing import Any

import torch
from torch import nn

from mta_plugin.errors import MTAConfigError


def decoder_layers(llm: nn.Module) -> nn.ModuleList:
    """The decoder layers of a (PEFT-wrapped) Hugging Face causal LM: ``<base>.model.layers``."""
    base = llm.get_base_model() if hasattr(llm, "get_base_model") else llm
    layers = getattr(getattr(base, "model", None), "layers", None)
    if not isinstance(layers, nn.ModuleList):
        raise MTAConfigError(f"Expected the LLM to have `model.layers` (a Llama-style decoder), got {type(base)}")
    return layers


class VisualAdapter(nn.Module):
    """Zero-init gated attention of the last ``num_layers`` decoder layers to per-object visual tokens.

    Args:
        llm: the (frozen) causal LM, Llama-style (``model.layers[i].self_attn`` with ``q_proj``, ``k_proj``,
            ``v_proj``, ``o_proj``; a PEFT ``AdaptedAttention`` wrapper is looked through).
        num_layers: how many of the last layers attend to the visual tokens.

    Example:
        >>> from mta_plugin.reference.llm import build_small_llama
        >>> llm = build_small_llama(vocab_size=20, hidden_size=16, num_layers=2, num_heads=2, intermediate_size=32)
        >>> adapter = VisualAdapter(llm, num_layers=1)
        >>> ids = torch.randint(0, 20, (3, 5))
        >>> plain = llm(input_ids=ids).logits
        >>> with adapter.injecting(torch.randn(3, 4, 16)):
        ...     gated = llm(input_ids=ids).logits
        >>> torch.equal(plain, gated)  # the gates start at 0: the LM is exactly as it was
        True
    """

    def __init__(self, llm: nn.Module, num_layers: int) -> None:
        super().__init__()
        layers = decoder_layers(llm)
        if isinstance(num_layers, bool) or not isinstance(num_layers, int) or not 1 <= num_layers <= len(layers):
            raise MTAConfigError(f"Expected `num_layers` to be in [1, {len(layers)}] (the LLM's layers), got "
                                 f"{num_layers!r}")
        self.gates = nn.Parameter(torch.zeros(num_layers))
        self._visual: torch.Tensor | None = None
        self._handles = [
            layer.self_attn.register_forward_hook(self._hook(i), with_kwargs=True)
            for i, layer in enumerate(list(layers)[-num_layers:])
        ]

    @contextlib.contextmanager
    def injecting(self, visual: torch.Tensor) -> Iterator[None]:
        """Let the LLM's forward passes inside the block attend to ``visual`` ``[R, P, H]`` (R = the LLM's batch)."""
        self._visual = visual
        try:
            yield
        finally:
            self._visual = None

    def _hook(self, index: int):
        def hook(module: nn.Module, args: tuple, kwargs: dict[str, Any], output: Any) -> Any:
            if self._visual is None:
                return output
            hidden = kwargs.get("hidden_states", args[0] if args else None)
            attn = getattr(module, "model", module)  # PEFT's AdaptedAttention wraps the original attention
            added = self._attend(attn, hidden, self._visual, self.gates[index])
            if isinstance(output, tuple):
                return (output[0] + added.to(output[0].dtype), *output[1:])
            return output + added.to(output.dtype)

        return hook

    @staticmethod
    def _attend(attn: nn.Module, hidden: torch.Tensor, visual: torch.Tensor, gate: torch.Tensor) -> torch.Tensor:
        rows, length, _ = hidden.shape
        if visual.shape[0] != rows:
            raise MTAConfigError(f"Expected {rows} rows of visual tokens (the LLM's batch), got {visual.shape[0]}")
        config = attn.config
        heads = config.num_attention_heads
        head_dim = getattr(attn, "head_dim", config.hidden_size // heads)
        kv_heads = getattr(config, "num_key_value_heads", heads) or heads
        visual = visual.to(hidden.dtype)
        q = attn.q_proj(hidden).view(rows, length, heads, head_dim).transpose(1, 2)
        k = attn.k_proj(visual).view(rows, -1, kv_heads, head_dim).transpose(1, 2)
        v = attn.v_proj(visual).view(rows, -1, kv_heads, head_dim).transpose(1, 2)
        if kv_heads != heads:
            k, v = k.repeat_interleave(heads // kv_heads, dim=1), v.repeat_interleave(heads // kv_heads, dim=1)
        weights = torch.softmax((q @ k.transpose(2, 3)) / math.sqrt(head_dim), dim=-1, dtype=torch.float32)
        out = (gate * weights).to(v.dtype) @ v  # [R, heads, T, head_dim]
        return attn.o_proj(out.transpose(1, 2).reshape(rows, length, heads * head_dim))
