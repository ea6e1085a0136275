"""Wrap a stack MTA has never seen — its own module names and output types — and train it with Lightning.

Run:  python examples/wrap_your_stack.py          (CPU, ~20 s)

The stack below stands for yours: a detector whose head returns a *tuple* ``(logits, boxes)``
and a captioner whose Q-Former blocks live in ``fusion.layers`` and whose language model returns
a Hugging Face-style output with ``.logits``. Nothing in mta_plugin knows these names; the
config below names them. The last lines prove that the exported graph is the bare model's.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import lightning.pytorch as pl
import torch
from torch import nn

from mta_plugin import MTACallback, MTAMixin, compare_to_bare, get_mta
from mta_plugin.text import HashingTextEncoder  # use {"kind": "minilm"} (the default) for real runs

NUM_CLASSES, QUERIES, VOCAB, DIM = 10, 20, 40, 32


@dataclass
class LMOutput:
    logits: torch.Tensor


class MyDetector(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.encoder = nn.Sequential(nn.Linear(16, DIM), nn.ReLU())
        self.queries = nn.Parameter(torch.randn(QUERIES, DIM) * 0.1)
        self.head = nn.ModuleDict({"cls": nn.Linear(DIM, NUM_CLASSES), "box": nn.Linear(DIM, 10)})

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        bev = self.encoder(x)  # [B, DIM]
        q = self.queries[None] + bev[:, None]
        return self.head["cls"](q), self.head["box"](q), bev


class MyLM(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.embed = nn.Embedding(VOCAB, DIM)
        self.rnn = nn.GRU(DIM, DIM, batch_first=True)
        self.out = nn.Linear(DIM, VOCAB)

    def forward(self, prefix: torch.Tensor, tokens: torch.Tensor) -> LMOutput:
        h, _ = self.rnn(torch.cat([prefix[:, None], self.embed(tokens)], dim=1))
        return LMOutput(self.out(h))


class MyCaptioner(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.box_in = nn.Linear(10, DIM)
        self.fusion = nn.Module()
        self.fusion.layers = nn.ModuleList(
            nn.TransformerEncoderLayer(DIM, 4, 64, dropout=0.0, batch_first=True) for _ in range(4)
        )
        self.lm = MyLM()

    def forward(self, bev: torch.Tensor, boxes: torch.Tensor, tokens: torch.Tensor) -> LMOutput:
        x = torch.stack([self.box_in(boxes), bev], dim=1)  # [M, 2, DIM]: object token first
        for layer in self.fusion.layers:
            x = layer(x)
        return self.lm(x[:, 0], tokens)


class MyStack(MTAMixin, pl.LightningModule):
    """Your LightningModule: one mixin in the bases and one call in training_step."""

    def __init__(self) -> None:
        super().__init__()
        self.det = MyDetector()
        self.cap = MyCaptioner()

    def forward(self, x: torch.Tensor):  # the inference graph
        return self.det(x)

    def training_step(self, batch, batch_idx):
        x, obj_batch, obj_query, tokens, captions = batch
        cls, boxes, bev = self.det(x)
        out = self.cap(bev[obj_batch], boxes[obj_batch, obj_query], tokens)
        lm = nn.functional.cross_entropy(out.logits[:, :-1].reshape(-1, VOCAB), tokens.reshape(-1))
        det = nn.functional.cross_entropy(cls.reshape(-1, NUM_CLASSES), torch.zeros(cls.shape[0] * QUERIES,
                                          dtype=torch.long))
        mask = torch.zeros(out.logits.shape[:2], dtype=torch.bool)
        mask[:, :-1] = True  # positions 0..T-1 predict the caption tokens
        mta = self.mta_loss(captions=captions, query_index=torch.stack([obj_batch, obj_query], 1),
                            caption_mask=mask, batch_size=x.shape[0])
        self.log("train/loss", det + lm, batch_size=x.shape[0])
        return det + lm + mta

    def configure_optimizers(self):
        return torch.optim.AdamW(self.mta_optimizer_param_groups(lr=3e-3), lr=3e-3)


MY_MTA_CONFIG = {
    "bla": {"tap": {"module": "cap.fusion.layers.{layer_index}", "select": "[:, 0]"}, "layer": 2, "in_dim": DIM},
    "dca": {
        "cls_tap": {"module": "det", "select": "[0]"},
        "box_tap": {"module": "det", "select": "[1]"},
        "caption_tap": {"module": "cap.lm", "select": ".logits"},
        "num_classes": NUM_CLASSES, "box_dim": 10, "caption_dim": VOCAB, "dim": 64, "num_prompts": 8,
        # Φ^cap projects the logits through the LM's output embedding: MyLM is no Hugging Face model, so name it
        "output_embedding": "cap.lm.out.weight",
    },
}


def toy_batches(n: int = 32):
    g = torch.Generator().manual_seed(0)
    out = []
    for _ in range(n):
        m = 6
        tokens = torch.randint(0, VOCAB, (m, 5), generator=g)
        captions = [" ".join(f"w{int(t)}" for t in row) for row in tokens]
        out.append((torch.randn(2, 16, generator=g), torch.arange(m) % 2, torch.randperm(QUERIES, generator=g)[:m],
                    tokens, captions))
    return out


def main() -> None:
    torch.manual_seed(0)
    model = MyStack()
    bare = copy.deepcopy(model)  # the same weights without MTA, to compare the export against
    trainer = pl.Trainer(max_epochs=2, accelerator="cpu", logger=False, enable_checkpointing=False,
                         callbacks=[MTACallback(MY_MTA_CONFIG, text_encoder=HashingTextEncoder(dim=32))])
    trainer.fit(model, torch.utils.data.DataLoader(toy_batches(), batch_size=None))
    print({k: round(float(v), 4) for k, v in trainer.callback_metrics.items() if "mta" in k})
    bare.load_state_dict(model.mta_inference_state_dict(), strict=True)  # no MTA key in it
    report = compare_to_bare(model, bare, (torch.randn(2, 16),))
    print("export identical to the bare model:", report.ok, report.as_dict())
    assert report.ok and get_mta(model).attached  # heads are back after the export


if __name__ == "__main__":
    main()
