"""The reference captioner's language model: a Llama causal LM adapted with LLaMA-Adapter (PEFT).

* :func:`build_small_llama` builds a small randomly initialised ``LlamaForCausalLM`` from a
  ``LlamaConfig`` in code (the default here: no model hub at run time).
* :func:`load_llama` loads any local Llama checkpoint folder (Llama 3.x included) with
  ``from_pretrained``.
* :func:`apply_llama_adapter` wraps either with PEFT's ``AdaptionPromptConfig``: the top
  ``adapter_layers`` attention modules get ``adapter_len`` learnable prompt tokens and a
  zero-initialised gate; every other LLM parameter is frozen.
* :func:`set_llm_trainable` then chooses what of the LLM trains: ``"adapter"`` (LLaMA-Adapter
  proper: the adaption prompts and gates only; the right choice for a pretrained checkpoint) or
  ``"adapter+vocab"`` (also the token embeddings and ``lm_head``). The in-code small LLM has
  random weights and a vocabulary made for the caption corpus, so its vocabulary projections
  must be learned; its transformer blocks stay frozen. ``"all"`` trains every LLM weight (the
  in-code LM learned jointly with the stack: the positive control's captioner, whose random
  frozen blocks would otherwise mix a weak visual fact away before the ``lm_head`` sees it).
  Measured when overfitting one tiny
  batch (3 captions, 64-d 2-layer LLM, 150 AdamW steps at lr 3e-3): ``"adapter"`` moved the LM
  loss only from 3.07 to 2.92 (teacher-forced token accuracy 0.10); ``"adapter+vocab"``
  reached 0.007 (accuracy 1.0).
"""

from __future__ import annotations

import os

from torch import nn

from mta_plugin.errors import MTAConfigError

LLM_TRAINABLE = ("adapter", "adapter+vocab", "all")


def build_small_llama(
    vocab_size: int,
    hidden_size: int = 128,
    num_layers: int = 2,
    num_heads: int = 4,
    intermediate_size: int = 256,
    max_position_embeddings: int = 256,
    pad_token_id: int = 0,
    bos_token_id: int = 2,
    eos_token_id: int = 3,
):
    """Build a small ``LlamaForCausalLM`` (random weights) for a word-level vocabulary.

    Args:
        vocab_size: size of the tokenizer's vocabulary.
        hidden_size: model width (must divide by ``num_heads``).
        num_layers: decoder layers.
        num_heads: attention heads.
        intermediate_size: MLP width.
        max_position_embeddings: longest sequence (visual prefix + caption).
        pad_token_id: tokenizer's pad id.
        bos_token_id: tokenizer's bos id.
        eos_token_id: tokenizer's eos id.

    Returns:
        The ``LlamaForCausalLM``.
    """
    from transformers import LlamaConfig, LlamaForCausalLM

    if hidden_size % num_heads:
        raise MTAConfigError(
            f"Expected `llm_hidden_size` to be divisible by `llm_heads`, got {hidden_size} and "
            f"{num_heads}"
        )
    config = LlamaConfig(
        vocab_size=vocab_size,
        hidden_size=hidden_size,
        intermediate_size=intermediate_size,
        num_hidden_layers=num_layers,
        num_attention_heads=num_heads,
        num_key_value_heads=num_heads,
        max_position_embeddings=max_position_embeddings,
        pad_token_id=pad_token_id,
        bos_token_id=bos_token_id,
        eos_token_id=eos_token_id,
        tie_word_embeddings=False,
    )
    return LlamaForCausalLM(config)


def load_llama(path: str | os.PathLike):
    """Load a local Llama checkpoint folder (``config.json`` + weights) with ``from_pretrained``.

    Returns:
        The ``LlamaForCausalLM`` in train mode, like every other module of a freshly built stack.

    Raises:
        MTAConfigError: if ``path`` is not a folder or its model type is not ``llama``.
    """
    from transformers import AutoConfig, LlamaForCausalLM

    if not os.path.isdir(path):
        raise MTAConfigError(f"Expected `llm_path` to be a local checkpoint folder, got {str(path)!r}")
    config = AutoConfig.from_pretrained(path)
    if config.model_type != "llama":
        raise MTAConfigError(
            f"Expected `llm_path` {str(path)!r} to hold a llama checkpoint, got model_type "
            f"{config.model_type!r}"
        )
    # from_pretrained returns the model in eval mode; Lightning keeps a submodule's mode as it
    # finds it, so the LLM would stay in eval mode while the rest of the stack trains.
    return LlamaForCausalLM.from_pretrained(path).train()


def apply_llama_adapter(model: nn.Module, adapter_layers: int = 2, adapter_len: int = 4):
    """Wrap a Llama causal LM with LLaMA-Adapter (PEFT ``AdaptionPromptConfig``).

    Args:
        model: a ``LlamaForCausalLM``.
        adapter_layers: how many of the top decoder layers get adaption prompts.
        adapter_len: prompt tokens per adapted layer.

    Returns:
        The ``PeftModelForCausalLM``; only ``adaption_prompt`` / ``adaption_gate`` parameters
        require grad.

    Raises:
        MTAConfigError: if ``adapter_layers`` exceeds the model's layers or either value < 1.
    """
    from peft import AdaptionPromptConfig, get_peft_model

    num_layers = model.config.num_hidden_layers
    if not 1 <= adapter_layers <= num_layers:
        raise MTAConfigError(
            f"Expected `adapter_layers` to be in [1, {num_layers}] (the LLM's layers), got "
            f"{adapter_layers}"
        )
    if adapter_len < 1:
        raise MTAConfigError(f"Expected `adapter_len` to be a positive int, got {adapter_len}")
    config = AdaptionPromptConfig(
        adapter_layers=adapter_layers, adapter_len=adapter_len, task_type="CAUSAL_LM"
    )
    return get_peft_model(model, config)


def set_llm_trainable(peft_model: nn.Module, mode: str = "adapter") -> None:
    """Freeze the adapted LLM except the parts ``mode`` names (see the module docstring).

    Args:
        peft_model: the output of :func:`apply_llama_adapter`.
        mode: ``"adapter"``, ``"adapter+vocab"`` or ``"all"``.

    Raises:
        MTAConfigError: for another ``mode``.
    """
    if mode not in LLM_TRAINABLE:
        raise MTAConfigError(f"Expected `llm_trainable` to be one of {LLM_TRAINABLE}, got {mode!r}")
    for name, param in peft_model.named_parameters():
        param.requires_grad_(mode == "all" or name.split(".")[-1].startswith("adaption_"))
    if mode == "adapter+vocab":
        base = peft_model.get_base_model()
        base.get_input_embeddings().weight.requires_grad_(True)
        base.get_output_embeddings().weight.requires_grad_(True)
