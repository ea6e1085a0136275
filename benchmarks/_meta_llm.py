"""The reference stack at TOD3Cap's real size, with its LLaMA-7B on the ``meta`` device (for exact counting).

LLaMA-7B (hidden 4096, 32 layers, 32 heads, MLP 11008) does not fit this machine, and the reference stack's
training step reads data-dependent values (the Hungarian matching, the caption rows), which a step run wholly
on ``meta`` cannot. So the stack runs on the CPU with real values, and only the language model's decoder runs
on ``meta``: :class:`MetaDecoderLM` stands where ``caption_head.llm`` stands, takes the real ``inputs_embeds``,
runs the PEFT LLaMA-Adapter Llama on a ``meta`` copy of them inside an autograd function (forward, and in the
backward the decoder's own backward: the adapter's weight gradients and the input gradients, as the real LM
would), and returns logits ``[R, T, V]`` of the right shape and dtype, zeros, on the CPU. Everything that reads
the LM from outside (the caption head's token embedding, MTA's caption tap on ``.logits``, DCA's projection
through the output embedding ``W_out``) sees real CPU tensors: the token embedding and ``lm_head`` are real
``[V, H]`` CPU weights (random, frozen) beside the ``meta`` decoder. The FLOPs and the saved tensors of the
``meta`` decoder are counted like any others (``_ledger.StepLedger``); the ``meta`` decoder's own token
embedding and ``lm_head`` are not used (their CPU twins are), so the parameters are counted once.

The decoder gets no attention mask: the counting batches give every caption row the same length, where the
mask is all ones and ``None`` means the same (Hugging Face's mask code reads values, which ``meta`` has not).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

REAL_SIZE_LLM = {
    "llm_hidden_size": 4096,
    "llm_layers": 32,
    "llm_heads": 32,
    "llm_intermediate_size": 11008,
    "adapter_layers": 31,  # TOD3Cap's LLaMA_adapter: query_layer = 31, query_len = 10
    "adapter_len": 10,
}
"""LLaMA-7B (TOD3Cap's LM, ``params.json`` of LLaMA-7B) with TOD3Cap's adapter sizes."""

LLAMA_3_2_1B = {
    "llm_hidden_size": 2048,
    "llm_layers": 16,
    "llm_heads": 32,
    "llm_intermediate_size": 8192,
    "adapter_layers": 15,  # TOD3Cap's proportion: every layer but the first
    "adapter_len": 10,
}
"""Llama-3.2-1B's sizes (the MTA paper's LM; V = 128,256), its 8 key-value heads counted as 32 (a little more
of the stack's compute and memory than grouped-query attention, so MTA's share is, if anything, understated)."""

REAL_SIZE_IMAGE = (800, 480)
"""TOD3Cap's camera input: 1600x900 scaled by 0.5 (``RandomScaleImageMultiViewImage``), padded to a multiple of
32 (``PadMultiViewImage``): 800x480, six cameras."""


class _DecoderOnMeta(torch.autograd.Function):
    """CPU ``inputs_embeds`` → the meta decoder's logits, returned as CPU zeros; backward runs the meta backward."""

    @staticmethod
    def forward(ctx: Any, embeds: torch.Tensor, owner: MetaDecoderLM) -> torch.Tensor:
        meta_in = torch.empty(embeds.shape, dtype=embeds.dtype, device="meta").requires_grad_(embeds.requires_grad)
        with torch.enable_grad():
            # with a cache object, Hugging Face skips its packed-sequence check, which reads values (none on meta)
            logits = owner.decoder(inputs_embeds=meta_in, use_cache=True).logits
        active_ledger = _ledger().active_ledger

        ledger = active_ledger()
        if ledger is not None:
            ledger.mark(logits)  # the decoder's nodes belong to the region that ran it (the stack)
            ledger.untrack([meta_in, logits])  # stand-ins: the real step holds the CPU embeds and CPU logits only
        ctx.meta = (meta_in, logits)
        ctx.device = embeds.device
        return torch.zeros(logits.shape, dtype=logits.dtype, device=embeds.device)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, None]:
        active_ledger = _ledger().active_ledger

        meta_in, logits = ctx.meta
        ctx.meta = None
        shape, dtype = meta_in.shape, meta_in.dtype
        meta_grad = grad.to("meta")
        ledger = active_ledger()
        if ledger is not None:
            ledger.untrack(meta_grad)  # a stand-in for `grad` itself
        # the decoder's own backward on meta: input gradients and the adapter's weight gradients, as the real LM's
        torch.autograd.backward(logits, meta_grad)
        if ledger is not None:
            ledger.untrack(meta_in.grad)  # its CPU twin below is the real step's gradient of the embeds
        del meta_in, logits, meta_grad
        if not ctx.needs_input_grad[0]:
            return None, None
        return torch.zeros(shape, dtype=dtype, device=ctx.device), None


class MetaDecoderLM(nn.Module):
    """A causal LM whose decoder runs on ``meta``; token embedding and ``lm_head`` are real CPU weights.

    Args:
        decoder: the PEFT-wrapped ``LlamaForCausalLM`` built on ``meta``.
        dtype: dtype of the CPU token embedding and ``lm_head`` (the decoder's dtype).
    """

    def __init__(self, decoder: nn.Module, dtype: torch.dtype) -> None:
        super().__init__()
        object.__setattr__(self, "decoder", decoder)  # not a submodule: model.to(), .parameters() leave it alone
        config = decoder.get_base_model().config
        self.config = config
        vocab, hidden = config.vocab_size, config.hidden_size
        self.embed_tokens = nn.Embedding(vocab, hidden, dtype=dtype)
        self.lm_head = nn.Linear(hidden, vocab, bias=False, dtype=dtype)
        for weight in (self.embed_tokens.weight, self.lm_head.weight):
            nn.init.normal_(weight, std=0.02)
            weight.requires_grad_(False)

    def get_input_embeddings(self) -> nn.Module:
        return self.embed_tokens

    def get_output_embeddings(self) -> nn.Module:
        return self.lm_head

    def meta_parameters(self) -> list[nn.Parameter]:
        """The decoder's parameters that run (its own token embedding and ``lm_head`` are the CPU twins')."""
        base = self.decoder.get_base_model()
        unused = {id(base.get_input_embeddings().weight), id(base.get_output_embeddings().weight)}
        return [p for p in self.decoder.parameters() if id(p) not in unused]

    def decoder_tensors(self) -> list[torch.Tensor]:
        """Every parameter and buffer of the decoder: none of them is an activation when saved."""
        return [*self.decoder.parameters(), *self.decoder.buffers()]

    def forward(self, inputs_embeds: torch.Tensor, attention_mask: torch.Tensor | None = None) -> Any:
        from transformers.modeling_outputs import CausalLMOutputWithPast

        return CausalLMOutputWithPast(logits=_DecoderOnMeta.apply(inputs_embeds, self))


def build_real_size_stack(
    vocab: int,
    caption_tokens: int,
    corpus: list[str],
    dtype: torch.dtype = torch.bfloat16,
    preset: str = "paper",
    llm_sizes: dict[str, int] | None = None,
) -> nn.Module:
    """The paper preset (TOD3Cap's detector and Q-Former sizes) with LLaMA-7B + TOD3Cap's adapter on ``meta``.

    Args:
        vocab: the LM vocabulary V (32,000 for LLaMA-7B; 128,256 for Llama 3's).
        caption_tokens: ``max_caption_tokens`` (the caption rows are ``<s>`` + that many + ``</s>``).
        corpus: captions for the word-level tokenizer (its ids stay below ``vocab``).
        dtype: the LM's dtype (TOD3Cap keeps its frozen LLaMA in fp16: ``torch.cuda.HalfTensor``).
        preset: the preset of everything but the LM (tests: ``"demo"``).
        llm_sizes: the LM's and adapter's sizes (default :data:`REAL_SIZE_LLM`; tests: small ones).

    Returns:
        The stack; only the LLaMA-Adapter's prompts and gates of the LM train (``llm_trainable="adapter"``).
    """
    from mta_plugin.reference import build_reference_stack
    from mta_plugin.reference.caption_head import LLaMAAdapterCaptioner
    from mta_plugin.reference.llm import apply_llama_adapter, build_small_llama, set_llm_trainable

    torch.manual_seed(0)
    model = build_reference_stack(preset, caption_corpus=corpus, max_caption_tokens=caption_tokens,
                                  llm_trainable="adapter")
    cfg = {**model.build_config, **(REAL_SIZE_LLM if llm_sizes is None else llm_sizes)}
    tok = model.tokenizer
    if len(tok) > vocab:
        raise ValueError(f"Expected a vocabulary of at least the tokenizer's {len(tok)} ids, got {vocab}")
    with torch.device("meta"):
        base = build_small_llama(
            vocab_size=vocab, hidden_size=cfg["llm_hidden_size"], num_layers=cfg["llm_layers"],
            num_heads=cfg["llm_heads"], intermediate_size=cfg["llm_intermediate_size"],
            max_position_embeddings=cfg["num_visual_tokens"] + caption_tokens + 64,
            pad_token_id=tok.pad_token_id, bos_token_id=tok.bos_token_id, eos_token_id=tok.eos_token_id,
        ).to(dtype)
        decoder = apply_llama_adapter(base, cfg["adapter_layers"], cfg["adapter_len"])
    set_llm_trainable(decoder, "adapter")
    model.caption_head = LLaMAAdapterCaptioner(
        MetaDecoderLM(decoder, dtype),
        bev_dims=cfg["embed_dims"], bev_h=cfg["bev_h"], bev_w=cfg["bev_w"], qformer_dim=cfg["qformer_dim"],
        qformer_heads=cfg["qformer_heads"], qformer_depth=cfg["qformer_depth"],
        bev_token_stride=cfg["bev_token_stride"], num_visual_tokens=cfg["num_visual_tokens"],
    )
    model.build_config = cfg
    return model


def _ledger() -> Any:
    """The ``_ledger`` module under the name the caller imported it by (package or script)."""
    try:
        from benchmarks import _ledger as module
    except ModuleNotFoundError:
        import _ledger as module
    return module
