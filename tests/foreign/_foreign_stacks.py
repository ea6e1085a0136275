"""Three detector + captioner stacks unlike the reference stack and unlike each other.

Each was wrapped from the README alone, as a new user would; module names and output types are theirs:

* :class:`TupleGPT2Stack` — detector head returning a tuple ``(scores, boxes)``, a "mixer" of blocks that
  return ``(hidden, attention)`` tuples, a tiny Hugging Face GPT-2 as the captioner. Trained with a plain
  PyTorch loop (no Lightning).
* :class:`DataclassOPTStack` — a detector with BatchNorm returning a registered dataclass, a tiny Hugging Face
  ``Blip2QFormerModel`` as the Q-Former, a tiny OPT as the language model. A LightningModule holding the stack.
* :class:`ModelOutputStack` — a detector returning a Hugging Face ``ModelOutput``, its prediction head shared
  by two refinement iterations (so the tapped head runs twice per step: the tap says ``call: last``), a tiny
  ``BertModel`` as the visual encoder, a GRU language model. The LightningModule *is* the stack (multiple
  inheritance), with the explicit ``forward`` the README prescribes.

All sizes are tiny so that the whole folder runs in seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import lightning.pytorch as pl
import torch
from torch import nn
from transformers import (
    BertConfig,
    BertModel,
    Blip2QFormerConfig,
    Blip2QFormerModel,
    GPT2Config,
    GPT2LMHeadModel,
    OPTConfig,
    OPTForCausalLM,
)
from transformers.utils import ModelOutput

from mta_plugin import MTAMixin

B, Q, M, T, VOCAB, H = 2, 6, 4, 5, 24, 16


def step_inputs(step: int, classes: int, box_dim: int) -> dict[str, torch.Tensor]:
    """Deterministic inputs of training step ``step``: scene features, matched queries, caption tokens."""
    g = torch.Generator().manual_seed(1000 + step)
    query_index = torch.stack([torch.arange(M) % B, torch.randperm(Q, generator=g)[:M]], dim=1)
    tokens = torch.randint(0, VOCAB, (M, T), generator=g)
    mask = torch.zeros(M, T + 1, dtype=torch.bool)
    mask[:, :T] = True  # logits position t predicts token t (position 0 is the visual prefix)
    return {
        "x": torch.randn(B, Q, 6, generator=g),
        "labels": torch.randint(0, classes, (B, Q), generator=g),
        "targets": torch.randn(B, Q, box_dim, generator=g),
        "query_index": query_index,
        "tokens": tokens,
        "caption_mask": mask,
        "captions": [f"a {['car', 'bus', 'cone'][int(t[0]) % 3]} numbered {int(t[1])}" for t in tokens],
    }


def base_losses(scores, boxes, logits, batch) -> torch.Tensor:
    """Detection (classification + L1 box) and captioning (next token) losses of the user's stack."""
    det = nn.functional.cross_entropy(scores.flatten(0, 1), batch["labels"].flatten())
    det = det + (boxes - batch["targets"]).abs().mean()
    lm = nn.functional.cross_entropy(logits[:, :-1].reshape(-1, VOCAB), batch["tokens"].reshape(-1))
    return det + lm


# ---------------------------------------------------------------------------------------------- stack A


class MixerBlock(nn.Module):
    """A Q-Former-ish block returning ``(hidden, attention weights)``."""

    def __init__(self) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(H, 2, batch_first=True)
        self.ff = nn.Linear(H, H)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h, weights = self.attn(x, x, x)
        x = x + h
        return x + torch.tanh(self.ff(x)), weights


class TupleDetector(nn.Module):
    def __init__(self, classes: int = 5, box_dim: int = 7) -> None:
        super().__init__()
        self.stem = nn.Sequential(nn.Linear(6, H), nn.GELU())
        self.head = nn.ModuleDict({"cls_fc": nn.Linear(H, classes), "reg_fc": nn.Linear(H, box_dim)})

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.stem(x)
        return self.head["cls_fc"](h), self.head["reg_fc"](h)


class GPT2Captioner(nn.Module):
    def __init__(self, box_dim: int = 7) -> None:
        super().__init__()
        self.box_in = nn.Linear(box_dim, H)
        self.ctx_in = nn.Linear(6, H)
        self.mixer = nn.ModuleList(MixerBlock() for _ in range(3))
        self.lm = GPT2LMHeadModel(GPT2Config(vocab_size=VOCAB, n_positions=16, n_embd=H, n_layer=1, n_head=2,
                                             resid_pdrop=0.0, embd_pdrop=0.0, attn_pdrop=0.0,
                                             bos_token_id=0, eos_token_id=0))

    def forward(self, context: torch.Tensor, boxes: torch.Tensor, tokens: torch.Tensor):
        x = torch.cat([self.box_in(boxes)[:, None], self.ctx_in(context)], dim=1)  # object token first
        for block in self.mixer:
            x, _ = block(x)
        embeds = torch.cat([x[:, :1], self.lm.get_input_embeddings()(tokens)], dim=1)
        return self.lm(inputs_embeds=embeds)


class TupleGPT2Stack(nn.Module):
    """Stack A: ``forward(x)`` is the inference graph (detection only); ``train_forward`` runs both tasks once."""

    classes, box_dim = 5, 7

    def __init__(self) -> None:
        super().__init__()
        self.detector = TupleDetector(self.classes, self.box_dim)
        self.captioner = GPT2Captioner(self.box_dim)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.detector(x)

    def train_forward(self, batch) -> torch.Tensor:
        scores, boxes = self.detector(batch["x"])
        qi = batch["query_index"]
        out = self.captioner(batch["x"][qi[:, 0]], boxes[qi[:, 0], qi[:, 1]], batch["tokens"])
        return base_losses(scores, boxes, out.logits, batch)


CONFIG_A = {
    "bla": {"tap": {"module": "captioner.mixer.{layer_index}", "select": "[0][:, 0]"}, "layer": 2, "in_dim": H},
    "dca": {
        "cls_tap": "detector|[0]", "box_tap": "detector|[1]", "caption_tap": "captioner.lm|.logits",
        "num_classes": 5, "box_dim": 7, "caption_dim": VOCAB, "dim": 8, "num_prompts": 4,
    },
}


# ---------------------------------------------------------------------------------------------- stack B


@dataclass
class DetOut:
    logits: torch.Tensor
    boxes: torch.Tensor


torch.export.register_dataclass(DetOut)


class BNDetector(nn.Module):
    def __init__(self, classes: int = 4, box_dim: int = 9) -> None:
        super().__init__()
        self.proj = nn.Linear(6, H)
        self.norm = nn.BatchNorm1d(H)
        self.logits = nn.Linear(H, classes)
        self.boxes = nn.Linear(H, box_dim)

    def forward(self, x: torch.Tensor) -> DetOut:
        h = torch.relu(self.norm(self.proj(x).flatten(0, 1))).view(x.shape[0], x.shape[1], H)
        return DetOut(self.logits(h), self.boxes(h))


class BlipOPTCaptioner(nn.Module):
    def __init__(self, box_dim: int = 9) -> None:
        super().__init__()
        self.queries = nn.Parameter(torch.randn(1, 3, H) * 0.02)
        self.box_token = nn.Linear(box_dim, H)
        self.scene = nn.Linear(6, H)
        self.qformer = Blip2QFormerModel(Blip2QFormerConfig(
            hidden_size=H, num_hidden_layers=2, num_attention_heads=2, intermediate_size=32, encoder_hidden_size=H,
            vocab_size=VOCAB, hidden_dropout_prob=0.0, attention_probs_dropout_prob=0.0, cross_attention_frequency=1,
        ))
        self.to_lm = nn.Linear(H, H)
        self.opt = OPTForCausalLM(OPTConfig(
            vocab_size=VOCAB, hidden_size=H, num_hidden_layers=1, ffn_dim=32, num_attention_heads=2,
            max_position_embeddings=32, word_embed_proj_dim=H, dropout=0.0, attention_dropout=0.0,
        ))

    def forward(self, scene: torch.Tensor, boxes: torch.Tensor, tokens: torch.Tensor):
        queries = torch.cat([self.box_token(boxes)[:, None], self.queries.expand(boxes.shape[0], -1, -1)], dim=1)
        visual = self.qformer(query_embeds=queries, encoder_hidden_states=self.scene(scene)).last_hidden_state
        embeds = torch.cat([self.to_lm(visual[:, :1]), self.opt.get_input_embeddings()(tokens)], dim=1)
        return self.opt(inputs_embeds=embeds)


class DataclassOPTStack(nn.Module):
    classes, box_dim = 4, 9

    def __init__(self) -> None:
        super().__init__()
        self.perception = nn.Module()
        self.perception.det = BNDetector(self.classes, self.box_dim)
        self.language = BlipOPTCaptioner(self.box_dim)

    def forward(self, x: torch.Tensor) -> DetOut:
        return self.perception.det(x)

    def train_forward(self, batch) -> torch.Tensor:
        det = self.perception.det(batch["x"])
        qi = batch["query_index"]
        out = self.language(batch["x"][qi[:, 0]], det.boxes[qi[:, 0], qi[:, 1]], batch["tokens"])
        return base_losses(det.logits, det.boxes, out.logits, batch)


class LitHolder(MTAMixin, pl.LightningModule):
    """Stack B's LightningModule: holds the stack as ``self.net``; the README's three changes."""

    def __init__(self, mta_on: bool = True, readme_optimizer: bool = True) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.net = DataclassOPTStack()
        self.mta_on, self.readme_optimizer = mta_on, readme_optimizer

    def forward(self, x: torch.Tensor) -> DetOut:
        return self.net(x)

    def training_step(self, batch_ids, batch_idx):
        batch = step_inputs(self.global_step, self.net.classes, self.net.box_dim)
        loss = self.net.train_forward(batch)
        self.log("train/loss", loss, batch_size=M)
        if not self.mta_on:  # the user's bare training step
            return loss
        return loss + self.mta_loss(captions=batch["captions"], query_index=batch["query_index"],
                                    caption_mask=batch["caption_mask"], batch_size=M)

    def configure_optimizers(self):
        if self.readme_optimizer:
            return torch.optim.AdamW(self.mta_optimizer_param_groups(lr=3e-3), lr=3e-3)
        return torch.optim.AdamW(self.parameters(), lr=3e-3)


CONFIG_B = {
    "bla": {"tap": {"module": "net.language.qformer.encoder.layer.{layer_index}", "select": "[:, 0]"}, "layer": 1,
            "in_dim": H},
    "dca": {
        "cls_tap": "net.perception.det|.logits", "box_tap": "net.perception.det|.boxes",
        "caption_tap": "net.language.opt|.logits", "num_classes": 4, "box_dim": 9, "caption_dim": VOCAB,
        "dim": 8, "num_prompts": 4,
    },
}


# ---------------------------------------------------------------------------------------------- stack C


@dataclass
class Predictions(ModelOutput):
    class_logits: torch.Tensor | None = None
    box_regression: torch.Tensor | None = None


class RefiningDetector(nn.Module):
    """Two refinement iterations share one prediction head (it runs twice per forward)."""

    def __init__(self, classes: int = 3, box_dim: int = 8) -> None:
        super().__init__()
        self.embed = nn.Linear(6, H)
        self.refine = nn.GRUCell(box_dim, H)
        self.predict = PredictionHead(classes, box_dim)

    def forward(self, x: torch.Tensor) -> Predictions:
        h = torch.tanh(self.embed(x))
        first = self.predict(h)
        h = self.refine(first.box_regression.flatten(0, 1), h.flatten(0, 1)).view_as(h)
        return self.predict(h)


class PredictionHead(nn.Module):
    def __init__(self, classes: int, box_dim: int) -> None:
        super().__init__()
        self.cls_logits = nn.Linear(H, classes)
        self.bbox = nn.Linear(H, box_dim)

    def forward(self, h: torch.Tensor) -> Predictions:
        return Predictions(class_logits=self.cls_logits(h), box_regression=self.bbox(h))


@dataclass
class CaptionOutput:
    logits: torch.Tensor


class BertGRUCaptioner(nn.Module):
    def __init__(self, box_dim: int = 8) -> None:
        super().__init__()
        self.box_in = nn.Linear(box_dim, H)
        self.scene_in = nn.Linear(6, H)
        self.bridge = BertModel(BertConfig(vocab_size=VOCAB, hidden_size=H, num_hidden_layers=3, num_attention_heads=2,
                                           intermediate_size=32, max_position_embeddings=16, hidden_dropout_prob=0.0,
                                           attention_probs_dropout_prob=0.0), add_pooling_layer=False)
        self.word = nn.Embedding(VOCAB, H)
        self.rnn = nn.GRU(H, H, batch_first=True)
        self.vocab = nn.Linear(H, VOCAB)

    def forward(self, scene: torch.Tensor, boxes: torch.Tensor, tokens: torch.Tensor) -> CaptionOutput:
        x = torch.cat([self.box_in(boxes)[:, None], self.scene_in(scene)], dim=1)
        visual = self.bridge(inputs_embeds=x).last_hidden_state
        h, _ = self.rnn(torch.cat([visual[:, :1], self.word(tokens)], dim=1))
        return CaptionOutput(self.vocab(h))


class ModelOutputStack(nn.Module):
    classes, box_dim = 3, 8

    def __init__(self) -> None:
        super().__init__()
        self.rpn = RefiningDetector(self.classes, self.box_dim)
        self.describer = BertGRUCaptioner(self.box_dim)

    def forward(self, x: torch.Tensor) -> Predictions:
        return self.rpn(x)


class ComposedLit(MTAMixin, pl.LightningModule, ModelOutputStack):
    """Stack C: the LightningModule *is* the stack (multiple inheritance)."""

    def __init__(self, mta_on: bool = True, readme_optimizer: bool = True) -> None:
        torch.manual_seed(0)
        super().__init__()
        self.mta_on, self.readme_optimizer = mta_on, readme_optimizer

    def forward(self, x: torch.Tensor) -> Predictions:  # the README's fix: not LightningModule's `*args` forward
        return ModelOutputStack.forward(self, x)

    def training_step(self, batch_ids, batch_idx):
        batch = step_inputs(self.global_step, self.classes, self.box_dim)
        det = self.rpn(batch["x"])
        qi = batch["query_index"]
        out = self.describer(batch["x"][qi[:, 0]], det.box_regression[qi[:, 0], qi[:, 1]], batch["tokens"])
        loss = base_losses(det.class_logits, det.box_regression, out.logits, batch)
        self.log("train/loss", loss, batch_size=M)
        if not self.mta_on:
            return loss
        return loss + self.mta_loss(captions=batch["captions"], query_index=batch["query_index"],
                                    caption_mask=batch["caption_mask"], batch_size=M)

    def configure_optimizers(self):
        if self.readme_optimizer:
            return torch.optim.AdamW(self.mta_optimizer_param_groups(lr=3e-3), lr=3e-3)
        return torch.optim.AdamW(self.parameters(), lr=3e-3)


CONFIG_C = {
    "bla": {"tap": {"module": "describer.bridge.encoder.layer.{layer_index}", "select": "[:, 0]"}, "layer": 3,
            "in_dim": H},
    "dca": {
        # the head runs twice per step (refinement): the tap keeps the final prediction
        "cls_tap": {"module": "rpn.predict", "select": ".class_logits", "call": "last"},
        "box_tap": {"module": "rpn.predict", "select": ".box_regression", "call": "last"},
        "caption_tap": "describer|.logits", "num_classes": 3, "box_dim": 8, "caption_dim": VOCAB,
        "dim": 8, "num_prompts": 4,
    },
}
