"""DCA at real LLM vocabularies: the packaged default config attaches, trains and stays small.

The stack is BEVFormer-shaped at real sizes (900 queries, 10 classes, 10-d box code, 8 captioned objects)
with a tiny Hugging Face ``LlamaForCausalLM`` whose vocabulary is a real one: 32,000 (LLaMA-7B, TOD3Cap's
LM), 92,544 (InternLM2) or 128,256 (Llama 3.x, the paper's). Before the fix Φ^cap's hidden width was
``max(V, D)``, a V × V layer: 16.5 B parameters at 128,256, and ``MTA.attach`` died allocating 65.8 GB.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from importlib.resources import files

import pytest
import torch
from omegaconf import OmegaConf
from torch import nn

from mta_plugin import MTA
from mta_plugin.text import HashingTextEncoder

transformers = pytest.importorskip("transformers")

QUERIES, CLASSES, BOX, OBJECTS, TOKENS, D_LM = 900, 10, 10, 8, 24, 32


class DetHead(nn.Module):
    """900 object queries → BEVFormer's output dict (one decoder layer)."""

    def __init__(self) -> None:
        super().__init__()
        self.query_embed = nn.Parameter(torch.randn(QUERIES, 64) * 0.02)
        self.cls_branch = nn.Linear(64, CLASSES)
        self.reg_branch = nn.Linear(64, BOX)

    def forward(self, batch: int) -> dict[str, torch.Tensor]:
        q = self.query_embed.expand(batch, -1, -1)
        return {"all_cls_scores": self.cls_branch(q)[None], "all_bbox_preds": self.reg_branch(q)[None]}


class RealSizeStack(nn.Module):
    """The detection head + 8 Q-Former blocks over the matched box + a Llama with a real vocabulary."""

    def __init__(self, vocab: int) -> None:
        super().__init__()
        self.pts_bbox_head = DetHead()
        self.visual_blocks = nn.ModuleList(nn.Linear(48, 48) for _ in range(8))
        self.box_embed = nn.Linear(BOX, 48)
        self.to_lm = nn.Linear(48, D_LM)
        cfg = transformers.LlamaConfig(
            vocab_size=vocab, hidden_size=D_LM, intermediate_size=64, num_hidden_layers=1,
            num_attention_heads=2, num_key_value_heads=2, max_position_embeddings=64,
        )
        self.llm = transformers.LlamaForCausalLM(cfg)

    def forward(self, batch: int, query_index: torch.Tensor, tokens: torch.Tensor):
        det = self.pts_bbox_head(batch)
        boxes = det["all_bbox_preds"][-1][query_index[:, 0], query_index[:, 1]]  # predicted box codes (Eq. 1)
        h = self.box_embed(boxes)
        for block in self.visual_blocks:
            h = h + torch.tanh(block(h))
        prefix = self.to_lm(h)[:, None]
        embeds = torch.cat([prefix, self.llm.get_input_embeddings()(tokens)], dim=1)
        return det, self.llm(inputs_embeds=embeds)


def build(vocab: int) -> RealSizeStack:
    torch.manual_seed(0)
    return RealSizeStack(vocab)


def packaged_default_config() -> dict:
    """The `mta:` block a user gets (conf/mta/default.yaml), with this stack's module paths."""
    cfg = OmegaConf.load(str(files("mta_plugin.conf") / "mta" / "default.yaml"))
    cfg.text_cache_dir = None
    cfg.bla.tap = {"module": "visual_blocks.{layer_index}", "select": ""}
    cfg.dca.cls_tap = {"module": "pts_bbox_head", "select": "['all_cls_scores'][-1]"}
    cfg.dca.box_tap = {"module": "pts_bbox_head", "select": "['all_bbox_preds'][-1]"}
    cfg.dca.caption_tap = {"module": "llm", "select": ".logits"}
    return OmegaConf.to_container(cfg, resolve=True)


def step_inputs(vocab: int):
    g = torch.Generator().manual_seed(1)
    queries = torch.randperm(QUERIES, generator=g)[:OBJECTS]
    query_index = torch.stack([torch.zeros(OBJECTS, dtype=torch.long), queries], 1)
    tokens = torch.randint(0, vocab, (OBJECTS, TOKENS), generator=g)
    mask = torch.zeros(OBJECTS, TOKENS + 1, dtype=torch.bool)
    mask[:, :TOKENS] = True  # logits at position t predict token t (the prefix is position 0)
    captions = [f"a car {i} meters away" for i in range(OBJECTS)]
    return query_index, tokens, mask, captions


def attach(stack: RealSizeStack, vocab: int, **dca: object) -> MTA:
    query_index, tokens, _, _ = step_inputs(vocab)
    cfg = packaged_default_config()
    cfg["dca"].update(dca)
    return MTA.attach(
        stack, cfg, text_encoder=HashingTextEncoder(dim=384), probe=lambda: stack(1, query_index, tokens),
    )


def expected_head_parameters(
    vocab: int, d: int = 256, rank: int = 64, bla_in: int = 48, text: int = 384, projection: str = "output_embedding"
) -> int:
    """Hand count of the default heads: Φ^Q (hidden max(in, out)), Φ^cls/Φ^box (hidden D/2), Φ^cap, prompts, τ.

    Φ^cap of ``output_embedding`` (the default since the LM exposes ``lm_head``) is an MLP over the LM width
    (no V-wide weight); ``low_rank`` has a ``V × rank`` first layer.
    """
    def mlp(i: int, h: int, o: int) -> int:
        return i * h + h + h * o + o

    bla = mlp(bla_in, max(bla_in, text), text)
    cls_box = 2 * mlp(10, max(10, d // 2), d // 2)
    cap = mlp(D_LM, d, d) if projection == "output_embedding" else vocab * rank + mlp(rank, d, d)
    return bla + cls_box + cap + 16 * d + 1


@pytest.mark.parametrize("vocab", [32_000, 92_544, 128_256])
def test_default_heads_stay_small_at_real_vocabularies(vocab: int) -> None:
    stack = build(vocab)
    mta = attach(stack, vocab)
    head_params = sum(p.numel() for p in mta.heads.parameters())
    assert mta.heads.dca.caption_dim == vocab
    assert mta.heads.dca.caption_projection == "output_embedding"
    assert mta.heads.dca.output_embedding.path == "llm.lm_head.weight"
    assert head_params == expected_head_parameters(vocab)
    assert all(vocab not in p.shape for p in mta.heads.parameters())  # no trainable weight is V wide


@pytest.mark.parametrize("vocab", [32_000, 128_256])
def test_low_rank_heads_stay_small_at_real_vocabularies(vocab: int) -> None:
    stack = build(vocab)
    mta = attach(stack, vocab, caption_projection="low_rank")
    head_params = sum(p.numel() for p in mta.heads.parameters())
    assert head_params == expected_head_parameters(vocab, projection="low_rank")
    assert head_params <= 40_000_000
    cap_first = mta.heads.dca.cap_proj[0]
    assert isinstance(cap_first, nn.Linear) and cap_first.weight.shape == (64, vocab) and cap_first.bias is None


def test_full_width_option_is_hidden_d_never_vocab_wide() -> None:
    vocab = 32_000
    cfg = packaged_default_config()
    cfg["dca"]["caption_rank"] = None
    cfg["dca"]["caption_projection"] = "low_rank"
    stack = build(vocab)
    query_index, tokens, _, _ = step_inputs(vocab)
    mta = MTA.attach(stack, cfg, text_encoder=HashingTextEncoder(dim=384), probe=lambda: stack(1, query_index, tokens))
    first = mta.heads.dca.cap_proj[0]
    assert first.weight.shape == (256, vocab)  # hidden D, not max(V, D) = V
    assert sum(p.numel() for p in mta.heads.dca.cap_proj.parameters()) == vocab * 256 + 256 + 256 * 256 + 256


def test_training_step_at_llama3_vocabulary_trains_every_head_and_the_stack() -> None:
    vocab = 128_256
    stack = build(vocab)
    mta = attach(stack, vocab)
    query_index, tokens, mask, captions = step_inputs(vocab)
    opt = torch.optim.AdamW(stack.parameters(), lr=1e-3)
    for step in range(2):  # two steps: Φ^Q's zero last layer (the default) passes no gradient back on the first
        opt.zero_grad()
        with mta.step():
            _, lm = stack(1, query_index, tokens)
            out = mta.compute(captions=captions, query_index=query_index, caption_mask=mask)
        out.loss.backward()
        if step == 0:
            opt.step()
    assert torch.isfinite(out.loss) and out.dca is not None and out.num_objects == OBJECTS
    for name, p in mta.heads.named_parameters():
        assert p.grad is not None and bool(p.grad.abs().sum() > 0), name
    # DCA's gradient reaches the detector's class/box branches and the LM (no detach on ĉ, b̂, ô)
    assert stack.pts_bbox_head.cls_branch.weight.grad.abs().sum() > 0 and stack.llm.lm_head.weight.grad.abs().sum() > 0
    opt.step()


def test_one_training_step_at_128k_fits_in_a_few_gb(tmp_path) -> None:
    """Peak RSS of a fresh process: build, attach with the defaults, one AdamW step at V = 128,256."""
    script = tmp_path / "step.py"
    script.write_text(textwrap.dedent(f"""
        import json, resource, sys, torch
        sys.path.insert(0, {str(__import__('pathlib').Path(__file__).parents[2])!r})  # the repository root
        from tests.core import test_real_vocab as t
        stack = t.build(128_256)
        mta = t.attach(stack, 128_256)
        qi, tokens, mask, captions = t.step_inputs(128_256)
        opt = torch.optim.AdamW(stack.parameters(), lr=1e-3)
        for _ in range(2):
            opt.zero_grad()
            with mta.step():
                stack(1, qi, tokens)
                out = mta.compute(captions=captions, query_index=qi, caption_mask=mask)
            out.loss.backward()
            opt.step()
        heads = sum(p.numel() for p in mta.heads.parameters())
        print(json.dumps({{"peak_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "heads": heads}}))
    """))
    res = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    report = json.loads(res.stdout.strip().splitlines()[-1])
    assert report["heads"] == expected_head_parameters(128_256)
    print(f"peak RSS of one process, attach + 2 AdamW steps at V = 128,256: {report['peak_mib']:.0f} MiB")
    assert report["peak_mib"] < 3 * 1024, report
