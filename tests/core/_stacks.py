"""Three small, differently shaped detector + captioner stacks for the core tests.

* ``DictStack``: BEVFormer-like dict outputs, a Q-Former ``ModuleList``, an LM returning a tuple.
* ``TupleStack``: detection head returning a tuple ``(cls, boxes)``, Q-Former blocks returning tuples.
* ``HFStack``: captioner is a tiny Hugging Face ``LlamaForCausalLM`` (output has ``.logits``).

Each has ``forward(x)`` (the inference graph: detection only) and
``forward_train(x, query_index, tokens)`` running detector and captioner once.
"""

from __future__ import annotations

import torch
from torch import nn

NUM_CLASSES, BOX_DIM, VOCAB, Q, B = 10, 10, 32, 6, 2


class DetHead(nn.Module):
    def __init__(self, dim: int, layers: int = 2, as_dict: bool = True) -> None:
        super().__init__()
        self.layers = nn.ModuleList(nn.Linear(dim, dim) for _ in range(layers))
        self.cls_branches = nn.ModuleList(nn.Linear(dim, NUM_CLASSES) for _ in range(layers))
        self.reg_branches = nn.ModuleList(nn.Linear(dim, BOX_DIM) for _ in range(layers))
        self.as_dict = as_dict

    def forward(self, feats: torch.Tensor):
        cls, reg, h = [], [], feats
        for layer, c, r in zip(self.layers, self.cls_branches, self.reg_branches):
            h = torch.tanh(layer(h))
            cls.append(c(h))
            reg.append(r(h))
        cls, reg = torch.stack(cls), torch.stack(reg)
        if self.as_dict:
            return {"bev_embed": feats.mean(1), "all_cls_scores": cls, "all_bbox_preds": reg}
        return cls[-1], reg[-1]


class TupleBlock(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.lin = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor):
        return (x + torch.tanh(self.lin(x)), None)


class TinyLM(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.embed = nn.Embedding(VOCAB, dim)
        self.out = nn.Linear(dim, VOCAB)

    def forward(self, prefix: torch.Tensor, tokens: torch.Tensor):
        h = torch.cat([prefix, self.embed(tokens)], dim=1)
        h = torch.cumsum(h, dim=1) / torch.arange(1, h.shape[1] + 1, device=h.device)[None, :, None]
        return (self.out(h), h)


class CaptionHead(nn.Module):
    def __init__(self, dim: int, blocks: int = 4, tuple_blocks: bool = False, hf: bool = False) -> None:
        super().__init__()
        self.box_proj = nn.Linear(BOX_DIM, dim)
        self.bev_proj = nn.Linear(dim, dim)
        self.tuple_blocks = tuple_blocks
        if tuple_blocks:
            self.visual_blocks = nn.ModuleList(TupleBlock(dim) for _ in range(blocks))
        else:
            self.visual_blocks = nn.ModuleList(
                nn.TransformerEncoderLayer(dim, 2, dim * 2, dropout=0.0, batch_first=True) for _ in range(blocks)
            )
        self.hf = hf
        if hf:
            from transformers import LlamaConfig, LlamaForCausalLM

            cfg = LlamaConfig(
                vocab_size=VOCAB,
                hidden_size=dim,
                intermediate_size=dim * 2,
                num_hidden_layers=1,
                num_attention_heads=2,
                num_key_value_heads=2,
                max_position_embeddings=64,
            )
            torch.manual_seed(0)
            self.llm = LlamaForCausalLM(cfg)
        else:
            self.llm = TinyLM(dim)

    def forward(self, bev: torch.Tensor, boxes: torch.Tensor, tokens: torch.Tensor):
        x = torch.cat([self.box_proj(boxes)[:, None], self.bev_proj(bev)], dim=1)
        for block in self.visual_blocks:
            x = block(x)
            if self.tuple_blocks:
                x = x[0]
        prefix = x[:, :1]
        if self.hf:
            emb = self.llm.get_input_embeddings()(tokens)
            return self.llm(inputs_embeds=torch.cat([prefix, emb], dim=1))
        return self.llm(prefix, tokens)


class _Stack(nn.Module):
    dim = 16
    det_dict = True
    tuple_blocks = False
    hf = False

    def __init__(self) -> None:
        super().__init__()
        self.backbone = nn.Linear(8, self.dim)
        self.det_head = DetHead(self.dim, as_dict=self.det_dict)
        self.caption_head = CaptionHead(self.dim, tuple_blocks=self.tuple_blocks, hf=self.hf)

    def forward(self, x: torch.Tensor):
        return self.det_head(torch.relu(self.backbone(x)))

    def detections(self, out):
        if isinstance(out, dict):
            return out["all_cls_scores"][-1], out["all_bbox_preds"][-1]
        return out

    def forward_train(self, x: torch.Tensor, query_index: torch.Tensor, tokens: torch.Tensor):
        feats = torch.relu(self.backbone(x))
        out = self.det_head(feats)
        _, boxes = self.detections(out)
        matched_boxes = boxes[query_index[:, 0], query_index[:, 1]]
        bev = feats[query_index[:, 0]]
        cap = self.caption_head(bev, matched_boxes, tokens)
        return out, cap


class DictStack(_Stack):
    """Dict outputs (BEVFormer-like), LM returns a tuple."""


class TupleStack(_Stack):
    det_dict = False
    tuple_blocks = True


class HFStack(_Stack):
    hf = True


TAPS = {
    DictStack: {
        "bla": {"tap": {"module": "caption_head.visual_blocks.{layer_index}", "select": "[:, 0]"}},
        "dca": {
            "cls_tap": "det_head|['all_cls_scores'][-1]",
            "box_tap": "det_head|['all_bbox_preds'][-1]",
            "caption_tap": "caption_head.llm|[0]",
        },
    },
    TupleStack: {
        "bla": {"tap": {"module": "caption_head.visual_blocks.{layer_index}", "select": "[0][:, 0]"}},
        "dca": {"cls_tap": "det_head|[0]", "box_tap": "det_head|[1]", "caption_tap": "caption_head.llm|[0]"},
    },
    HFStack: {
        "bla": {"tap": {"module": "caption_head.visual_blocks.{layer_index}", "select": "[:, 0]"}},
        "dca": {
            "cls_tap": "det_head|['all_cls_scores'][-1]",
            "box_tap": "det_head|['all_bbox_preds'][-1]",
            "caption_tap": "caption_head.llm|.logits",
        },
    },
}


def mta_config(stack_cls: type, layer: int = 2, **overrides) -> dict:
    taps = TAPS[stack_cls]
    cfg = {
        "bla": {**taps["bla"], "layer": layer, "in_dim": _Stack.dim},
        "dca": {
            **taps["dca"],
            "num_classes": NUM_CLASSES,
            "box_dim": BOX_DIM,
            "caption_dim": VOCAB,
            "dim": 8,
            "num_prompts": 4,
        },
    }
    for key, value in overrides.items():
        section, _, name = key.partition("__")
        if name:
            cfg[section][name] = value
        else:
            cfg[section] = value
    return cfg


def make_step_inputs(m: int = 4, t: int = 5, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, Q, 8, generator=g)
    qi = torch.stack([torch.arange(m) % B, torch.randperm(Q, generator=g)[:m] % Q], dim=1)
    tokens = torch.randint(0, VOCAB, (m, t), generator=g)
    mask = torch.zeros(m, t + 1, dtype=torch.bool)
    mask[:, :t] = True  # logits positions 0..t-1 predict tokens 0..t-1 (position 0 is the prefix)
    captions = [f"object {i} of class {int(tokens[i, 0]) % 3}" for i in range(m)]
    return x, qi, tokens, mask, captions
