"""``bench_mta_flops.py``: MTA's parts counted as their shapes say, and the meta-device LM counted as the real one.

* At the demo preset, the FLOPs of MTA's parts are the hand counts of their matrix products (DCA's token mean
  ``2·M·T·V``, its projection through ``W_out`` ``2·K·V·H``, Φ^Q, the DCA head), the stack's FLOPs in the step
  with MTA equal the whole step's with MTA detached, and after ``MTA.compute`` the tap slots keep nothing
  (before the release they kept the logits).
* ``_meta_llm.MetaDecoderLM`` (the LM's decoder on ``meta``, as the real-size scenarios run LLaMA-7B) gives the
  FLOPs, by region and direction, and the bytes of the same stack with its LM on the CPU.
"""

from __future__ import annotations

import json

import pytest
import torch
from benchmarks._ledger import RegionCost
from benchmarks._meta_llm import build_real_size_stack
from benchmarks.bench_mta_flops import MTA_CONFIG, build_scenario, count_step, long_captions, scenario_spec
from benchmarks.bench_mta_overhead import make_batch, resize_vocabulary

from mta_plugin import MTA
from mta_plugin.reference import build_reference_stack


@pytest.fixture(scope="module")
def demo():
    spec = {**scenario_spec("demo"), "image_size": (128, 72)}  # the counts of MTA's parts do not depend on it
    model, mta, batch, extra = build_scenario(spec)
    on = count_step(model, mta, batch, True, extra)
    kept_rows = mta.last_output.num_objects
    off = count_step(model, mta, batch, False, extra)
    slots = count_step(model, mta, batch, True, extra, keep_tap_slots=True)
    return model, mta, batch, on, off, slots, kept_rows


@pytest.mark.slow
def test_mta_parts_are_the_hand_counts_of_their_products(demo) -> None:
    model, mta, batch, on, _, _, kept = demo
    cfg = model.build_config
    rows = cfg["captions_per_sample"]
    words = max(len(model.tokenizer(c, add_special_tokens=False)["input_ids"]) for c in batch["gt_captions"][0])
    positions = cfg["num_visual_tokens"] + min(words, cfg["max_caption_tokens"]) + 2  # prefix, <s> caption </s>
    vocab, hidden = len(model.tokenizer), cfg["llm_hidden_size"]
    mean, project = on["mta.dca.mean"], on["mta.dca.project"]
    assert (mean.forward_flops, mean.backward_flops) == (2 * rows * positions * vocab,) * 2  # all M rows
    assert (project.forward_flops, project.backward_flops) == (2 * kept * vocab * hidden,) * 2  # kept rows; W_out fixed
    q, text = cfg["qformer_dim"], MTA_CONFIG["text_encoder"]["dim"]
    bla = on["mta.bla.head"]
    assert bla.forward_flops == 2 * kept * (q * max(q, text) + max(q, text) * text)
    dca = mta.heads.dca
    d, n, half = dca.prompts.prompts.shape[1], dca.prompts.prompts.shape[0], dca.prompts.prompts.shape[1] // 2
    per_row = 2 * (10 * max(10, half) + max(10, half) * half)  # Φ^cls and Φ^box (10-wide inputs)
    per_row += hidden * d + d * d  # Φ^cap: H → D → D
    per_row += 2 * d * n + 2 * n * d  # prompt attention and pooling, both sides
    assert on["mta.dca.head"].forward_flops == 2 * kept * per_row + 2 * (2 * kept * kept * d)  # + CLIP's two products
    for part in ("mta.bla.head", "mta.dca.head"):  # every operand of the heads' products needs a gradient
        assert on[part].backward_flops == 2 * on[part].forward_flops
    assert on.get("mta.taps", RegionCost()).flops == 0 and on.get("unmarked") is None


@pytest.mark.slow
def test_the_stack_costs_the_same_with_mta_and_the_slots_keep_nothing_after_compute(demo) -> None:
    model, _, batch, on, off, slots, _ = demo
    assert sum(c.flops for c in off.costs.values()) == on["stack"].flops
    assert sum(c.bytes for c in off.costs.values()) == on["stack"].bytes
    assert on.peak_bytes >= off.peak_bytes > 0  # here the step's peak is in the detector's forward, before MTA
    assert on.get("mta.taps", RegionCost()).kept_bytes == 0
    cfg = model.build_config
    words = max(len(model.tokenizer(c, add_special_tokens=False)["input_ids"]) for c in batch["gt_captions"][0])
    positions = cfg["num_visual_tokens"] + min(words, cfg["max_caption_tokens"]) + 2
    logits = cfg["captions_per_sample"] * positions * len(model.tokenizer) * 4
    assert slots["mta.taps"].kept_bytes >= logits  # kept through the backward, before the release


SMALL_LLM = {"llm_hidden_size": 64, "llm_layers": 2, "llm_heads": 4, "llm_intermediate_size": 128,
             "adapter_layers": 2, "adapter_len": 4}


def _counted(meta: bool) -> dict:
    torch.manual_seed(0)
    batch = make_batch(1, 12, (128, 72), "cpu")
    batch["gt_captions"] = [long_captions(len(caps), 9) for caps in batch["gt_captions"]]
    corpus = [c for caps in batch["gt_captions"] for c in caps]
    vocab, tokens = 300, 6
    if meta:
        model = build_real_size_stack(vocab, tokens, corpus, torch.float32, preset="demo", llm_sizes=SMALL_LLM)
        extra = model.caption_head.llm.meta_parameters()
    else:
        torch.manual_seed(0)
        model = build_reference_stack("demo", caption_corpus=corpus, max_caption_tokens=tokens, **SMALL_LLM)
        resize_vocabulary(model, vocab, "adapter")
        extra = []
    config = json.loads(json.dumps(MTA_CONFIG))
    config["bla"]["in_dim"] = model.build_config["qformer_dim"]
    config["dca"].update(num_classes=10, box_dim=10, caption_dim=vocab)
    mta = MTA.attach(model, config)
    mta.text(corpus)
    model.train()
    return {
        "on": count_step(model, mta, batch, True, extra),
        "trainable": sum(p.numel() for p in [*model.parameters(), *extra] if p.requires_grad),
    }


@pytest.mark.slow
def test_the_meta_decoder_counts_what_the_same_decoder_on_the_cpu_counts() -> None:
    meta, cpu = _counted(meta=True), _counted(meta=False)
    flops = {k: (c.forward_flops, c.backward_flops) for k, c in meta["on"].costs.items()}
    assert flops == {k: (c.forward_flops, c.backward_flops) for k, c in cpu["on"].costs.items()}
    assert {k: c.bytes for k, c in meta["on"].costs.items()} == {k: c.bytes for k, c in cpu["on"].costs.items()}
    assert meta["on"].peak_bytes == cpu["on"].peak_bytes
    assert meta["on"]["stack"].flops > 0 and meta["trainable"] == cpu["trainable"]
