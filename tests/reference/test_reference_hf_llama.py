"""A real Hugging Face Llama at Llama 3's vocabulary (128,256) through ``model.stack.llm_path``.

A randomly initialised ``LlamaForCausalLM`` (64 wide, 2 layers, grouped-query attention, tied
embeddings, as Llama 3.2) and a ``PreTrainedTokenizerFast`` with 128,256 tokens (Llama 3's
``<|begin_of_text|>`` / ``<|end_of_text|>`` at ids 128000 / 128001 and no pad token) are written
with ``save_pretrained`` into ``tmp_path``; ``mta-train`` then loads both from that folder, trains
the LLaMA-Adapter only with MTA on, exports, and leaves a strict-loadable ``inference.ckpt``.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module
from omegaconf import open_dict

LLAMA3_VOCAB = 128_256
BOS, EOS = "<|begin_of_text|>", "<|end_of_text|>"
BOS_ID, EOS_ID = 128_000, 128_001
WORDS = re.compile(r"\d+(?:\.\d+)?|'[^\W\d]+|[^\W\d]+|[^\w\s]")


def llama3_sized_tokenizer(corpus: list[str]):
    """A word-level fast tokenizer of exactly 128,256 tokens laid out like Llama 3's.

    The corpus words come first (``<unk>`` at 0), reserved fillers pad the vocabulary up to 128,000,
    then the 256 special tokens begin with Llama 3's bos / eos.
    """
    from tokenizers import Regex, Tokenizer, models, normalizers, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    words = sorted({w for text in corpus for w in WORDS.findall(text.lower())})
    vocab = {"<unk>": 0, **{w: i + 1 for i, w in enumerate(words)}}
    vocab.update({f"<|filler_{i}|>": i for i in range(len(vocab), BOS_ID)})
    specials = [BOS, EOS] + [f"<|reserved_special_token_{i}|>" for i in range(LLAMA3_VOCAB - BOS_ID - 2)]
    vocab.update({tok: BOS_ID + i for i, tok in enumerate(specials)})
    core = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    core.normalizer = normalizers.Lowercase()
    core.pre_tokenizer = pre_tokenizers.Sequence(
        [pre_tokenizers.WhitespaceSplit(), pre_tokenizers.Split(Regex(WORDS.pattern), behavior="isolated")]
    )
    core.add_special_tokens(specials)
    tok = PreTrainedTokenizerFast(tokenizer_object=core, bos_token=BOS, eos_token=EOS, unk_token="<unk>",
                                  clean_up_tokenization_spaces=True)
    assert len(tok) == LLAMA3_VOCAB and tok.bos_token_id == BOS_ID and tok.pad_token is None
    return tok


def write_tiny_llama3(folder: Path, corpus: list[str]) -> Path:
    """``save_pretrained`` a random 2-layer Llama with Llama 3's vocabulary and its tokenizer."""
    from transformers import LlamaConfig, LlamaForCausalLM

    torch.manual_seed(0)
    config = LlamaConfig(
        vocab_size=LLAMA3_VOCAB, hidden_size=64, intermediate_size=128, num_hidden_layers=2,
        num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=256, rope_theta=500_000.0,
        tie_word_embeddings=True, bos_token_id=BOS_ID, eos_token_id=EOS_ID,
    )
    LlamaForCausalLM(config).save_pretrained(folder)
    llama3_sized_tokenizer(corpus).save_pretrained(folder)
    return folder


RUN = [
    "data.generate_if_missing.num_scenes=4",
    "data.generate_if_missing.samples_per_scene=2",
    "data.image_size=[96,54]",
    "data.batch_size=1",
    "trainer.max_epochs=1",
    "trainer.limit_train_batches=3",
    "trainer.limit_val_batches=1",
    "evaluate.bev_samples=0",
    "export.onnx=false",
    "model.generation.max_new_tokens=3",
    "+model.stack.captions_per_sample=4",
    "mta.text_encoder.kind=hashing",
    "+mta.text_encoder.dim=32",
]


def _cfg(out: Path, data: Path, overrides: list[str]):
    with initialize_config_module("mta_plugin.conf", version_base="1.3"):
        cfg = compose("train", overrides=overrides)
    with open_dict(cfg):
        cfg.paths.output_dir = str(out)
        cfg.data.data_root = str(data)
    return cfg


@pytest.fixture(scope="module")
def llama3_run(tmp_path_factory):
    from mta_plugin.cli._common import build_datamodule
    from mta_plugin.cli.train import run_train

    tmp = tmp_path_factory.mktemp("llama3")
    data = tmp / "data"
    dm = build_datamodule(_cfg(tmp / "probe", data, RUN), "fit")
    corpus = dm.all_captions("train") + dm.all_captions("val")
    llm = write_tiny_llama3(tmp / "llama3-tiny", corpus)
    overrides = RUN + [f"model.stack.llm_path={llm}", f"mta.text_cache_dir={tmp / 'cache'}"]
    results = run_train(_cfg(tmp / "run", data, overrides))
    return llm, Path(results["output_dir"]), results


def test_llama3_vocab_stack_trains_with_mta_and_exports_as_the_bare_stack(llama3_run):
    llm, out, results = llama3_run
    assert results["mta"]["enabled"] and results["mta"]["stats"]["steps"] == 3
    losses = results["train"]["final_losses"]
    assert all(math.isfinite(losses[f"train/mta/{k}_epoch"]) for k in ("bla", "dca", "loss"))
    # compare_to_bare: same graph nodes, state-dict keys and shapes, outputs bit for bit
    assert results["export"]["ok"] and results["export"]["graph_identical"]
    assert results["export"]["max_abs_diff"] == 0.0
    for key in ("mAP", "NDS", "CIDEr@0.5"):
        assert key in results["metrics"], key
    # DCA read the LLM's 128,256-wide logits through the LM's own output embedding (found by itself): no head
    # tensor is V wide, and Φ^cap's first layer takes the LM width
    full = torch.load(out / "checkpoints" / "last.ckpt", weights_only=True)["state_dict"]
    assert not any(k.startswith("mta.") and LLAMA3_VOCAB in v.shape for k, v in full.items())
    lm_width = json.loads((Path(llm) / "config.json").read_text())["hidden_size"]
    assert any(k.startswith("mta.dca.cap_proj.") and v.dim() == 2 and v.shape[1] == lm_width for k, v in full.items())


def test_only_the_adapter_trains_and_inference_ckpt_loads_strictly(llama3_run):
    from safetensors.torch import load_file

    from mta_plugin.reference.lit import ReferenceLitModule

    llm, out, _ = llama3_run
    payload = torch.load(out / "checkpoints" / "inference.ckpt", weights_only=True)
    state = payload["state_dict"]
    assert not any(k.startswith("mta.") for k in state)
    bare = ReferenceLitModule(**payload["hyper_parameters"])
    bare.load_state_dict(state, strict=True)
    assert all(m.training for m in bare.modules())  # the loaded LLM too (from_pretrained gives eval)
    tok = bare.stack.tokenizer
    assert len(tok) == LLAMA3_VOCAB and (tok.bos_token_id, tok.eos_token_id, tok.pad_token_id) == (
        BOS_ID, EOS_ID, EOS_ID)  # Llama 3 has no pad token: load_tokenizer pads with eos
    prefix = "stack.caption_head.llm.base_model.model."
    trainable = {n for n, p in bare.named_parameters() if p.requires_grad and n.startswith(prefix)}
    assert trainable and all(n.split(".")[-1].startswith("adaption_") for n in trainable)
    # the frozen base weights are those of the checkpoint folder, untouched by training ...
    saved = load_file(str(llm / "model.safetensors"))
    assert saved["model.embed_tokens.weight"].shape == (LLAMA3_VOCAB, 64)
    for name, weight in saved.items():
        key = prefix + name
        if key not in state:  # PEFT wraps an adapted layer's attention: `self_attn.model.<proj>`
            key = prefix + name.replace(".self_attn.", ".self_attn.model.")
        torch.testing.assert_close(state[key], weight, rtol=0, atol=0)
    torch.testing.assert_close(state[prefix + "lm_head.weight"], saved["model.embed_tokens.weight"])  # tied
    # ... and the adapter moved: its gates start at zero
    gates = [state[n] for n in trainable if n.endswith("adaption_gate")]
    assert gates and any(bool(g.abs().sum() > 0) for g in gates)


def test_mta_eval_on_inference_ckpt_gives_the_training_run_metrics(llama3_run, tmp_path):
    from mta_plugin.cli.evaluate import run_eval

    _, out, results = llama3_run
    with initialize_config_module("mta_plugin.conf", version_base="1.3"):
        cfg = compose("eval", overrides=["data.image_size=[96,54]", "data.batch_size=1", "bev_samples=0",
                                         f"checkpoint={out / 'checkpoints' / 'inference.ckpt'}"])
    with open_dict(cfg):
        cfg.paths.output_dir = str(tmp_path / "eval")
        cfg.data.data_root = str(out.parent / "data")  # the fixture wrote the data next to the run
    metrics = run_eval(cfg)["metrics"]
    for key in ("mAP", "NDS", "CIDEr@0.5"):
        assert metrics[key] == pytest.approx(results["metrics"][key], abs=1e-9), key
