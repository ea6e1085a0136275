"""What MTA must compute for one step, worked out by hand from tensors the test captures with its own hooks.

The tests of ``test_pairing.py`` (plain loop, Lightning, mmengine) run a step through the public API
(``MTA.compute``, ``MTAMixin.mta_loss``, ``MTAModel.forward(mode="loss")``) and compare its BLA and DCA terms
with the heads applied to rows this module selects itself:

* BLA: row ``m`` of the Q-Former output (object token ``[:, 0]``) against the text embedding of ``captions[m]``,
  for the rows that are ``valid`` and whose caption is not excluded;
* DCA: the detection outputs at ``query_index[m]`` (batch, query) and the masked token mean of caption logits
  row ``m``, for those rows whose ``caption_mask`` is not empty.

The captured tensors come from ``register_forward_hook`` calls of this module, not from MTA's taps, and stay
in the autograd graph: the comparison is in value and in the gradient into each tapped output, row by row. The
expected values never go through the controller's row selection, so an object aligned with another object's
target (a row shifted, an index ignored, a dropped row kept) gives another gradient;
:func:`assert_pairing_is_visible` shows that, for every swap of two rows, on the very tensors of the step.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import torch
from torch import nn

from mta_plugin.heads import DCAHead
from mta_plugin.text import HashingTextEncoder

IN, D, Q, C, BOX, V, T, B = 6, 8, 5, 4, 3, 11, 3, 2
TEXT_DIM = 12
BLA_WEIGHT, DCA_WEIGHT = 1.0, 0.5
EXCLUDED = "The object is ignored"
ACTIVATIONS = {"none": lambda c: c, "sigmoid": torch.sigmoid, "softmax": lambda c: torch.softmax(c, dim=-1)}


class Block(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.lin = nn.Linear(D, D)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + torch.tanh(self.lin(x))


class TinyLM(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.embed = nn.Embedding(V, D)
        self.head = nn.Linear(D, V)

    def forward(self, prefix: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        h = torch.cat([prefix, self.embed(tokens)], dim=1)
        h = torch.cumsum(h, dim=1) / torch.arange(1, h.shape[1] + 1)[None, :, None]
        return self.head(h)  # [M, 1 + T, V]


class PairStack(nn.Module):
    """Detector ``[B, Q, IN] → (cls [B, Q, C], box [B, Q, BOX])`` and a captioner of the objects at ``query_index``."""

    def __init__(self) -> None:
        super().__init__()
        self.encoder = nn.Linear(IN, D)
        self.cls_head = nn.Linear(D, C)
        self.box_head = nn.Linear(D, BOX)
        self.box_token = nn.Linear(BOX, D)
        self.qformer = nn.ModuleList(Block() for _ in range(3))
        self.lm = TinyLM()

    def detect(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        h = torch.tanh(self.encoder(x))
        return h, self.cls_head(h), self.box_head(h)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        _, cls, box = self.detect(x)
        return cls, box

    def forward_train(self, x: torch.Tensor, query_index: torch.Tensor, tokens: torch.Tensor):
        h, cls, box = self.detect(x)
        b, q = query_index.unbind(1)
        z = torch.stack([self.box_token(box[b, q]), h[b, q]], dim=1)  # [M, 2, D]: the object token first
        for block in self.qformer:
            z = block(z)
        return cls, box, self.lm(z[:, :1], tokens)

    def task_loss(self, cls: torch.Tensor, box: torch.Tensor, logits: torch.Tensor, tokens: torch.Tensor):
        lm = nn.functional.cross_entropy(logits[:, :-1].reshape(-1, V), tokens.reshape(-1))
        return cls.logsumexp(-1).mean() + box.pow(2).mean() + lm


BLA_MODULE = "qformer.1"  # mta.bla.layer = 2


def mta_config(prefix: str = "", cls_activation: str = "none", bla_weight: float = BLA_WEIGHT,
               dca_weight: float = DCA_WEIGHT) -> dict:
    """BLA on ``qformer.1`` (ℓ = 2), DCA on ``cls_head`` / ``box_head`` / ``lm``; every width given."""
    return {
        "bla": {"tap": {"module": prefix + "qformer.{layer_index}", "select": "[:, 0]"}, "layer": 2, "in_dim": D,
                "weight": bla_weight},
        "dca": {"cls_tap": prefix + "cls_head", "box_tap": prefix + "box_head", "caption_tap": prefix + "lm",
                "num_classes": C, "box_dim": BOX, "caption_dim": V, "dim": 8, "num_prompts": 4,
                "caption_projection": "low_rank", "cls_activation": cls_activation, "weight": dca_weight},
        "exclude_captions": [EXCLUDED],
    }


def text_encoder() -> HashingTextEncoder:
    return HashingTextEncoder(dim=TEXT_DIM)


@dataclass
class Step:
    """One step's inputs: ``query_index`` not in batch order, a row not ``valid``, an excluded caption, a row
    with an empty ``caption_mask`` (left out of DCA only) and a row masked over part of its caption."""

    x: torch.Tensor
    query_index: torch.Tensor
    tokens: torch.Tensor
    captions: list[str]
    caption_mask: torch.Tensor
    valid: torch.Tensor

    def compute_kwargs(self, text_embeddings: bool = False) -> dict:
        kwargs = {"query_index": self.query_index, "caption_mask": self.caption_mask, "valid": self.valid}
        if text_embeddings:
            kwargs["text_embeddings"] = text_encoder().encode(self.captions)
        else:
            kwargs["captions"] = self.captions
        return kwargs


def make_step(seed: int, batch: int = B) -> Step:
    """A step of six captioned objects over ``batch`` samples, rows shuffled against the batch order."""
    g = torch.Generator().manual_seed(seed)
    m = 6
    pairs = [(b, q) for b in range(batch) for q in range(Q)]
    order = torch.randperm(len(pairs), generator=g)[:m].tolist()
    query_index = torch.tensor([pairs[i] for i in order])
    if batch > 1 and query_index[:, 0].tolist() == sorted(query_index[:, 0].tolist()):
        query_index = query_index.flip(0)  # keep the rows out of batch-major order
    captions = [f"object {seed}.{i} with {int(torch.randint(0, 50, (1,), generator=g))} points" for i in range(m)]
    captions[4] = EXCLUDED
    mask = torch.zeros(m, T + 1, dtype=torch.bool)
    mask[:, :T] = True  # logits positions 0..T-1 predict the caption's T tokens
    mask[3] = False     # an empty caption: left out of DCA, kept by BLA
    mask[5, 1:] = False  # a caption masked at one position: its mean is that position's logits
    valid = torch.ones(m, dtype=torch.bool)
    valid[1] = False
    return Step(x=torch.randn(batch, Q, IN, generator=g), query_index=query_index,
                tokens=torch.randint(0, V, (m, T), generator=g), captions=captions, caption_mask=mask, valid=valid)


TAPPED = (BLA_MODULE, "cls_head", "box_head", "lm")


class Capture:
    """Forward hooks of the test's own on the modules MTA taps: each one's latest output, left in the autograd
    graph (the very tensors MTA's taps select from: gradients of MTA's terms and of the expected ones reach them)."""

    def __init__(self, model: nn.Module, prefix: str = "") -> None:
        self.outputs: dict[str, torch.Tensor] = {}
        self.handles = []
        for name in TAPPED:
            module = model.get_submodule(prefix + name)
            self.handles.append(module.register_forward_hook(self._keep(name)))

    def _keep(self, name: str):
        def hook(module: nn.Module, args: tuple, output: torch.Tensor) -> None:
            self.outputs[name] = output

        return hook

    def remove(self) -> None:
        for handle in self.handles:
            handle.remove()


@contextmanager
def captured(model: nn.Module, prefix: str = "") -> Iterator[Capture]:
    capture = Capture(model, prefix)
    try:
        yield capture
    finally:
        capture.remove()


def bla_rows(step: Step) -> list[int]:
    """The rows BLA aligns: valid, and a caption that is not the excluded one."""
    return [m for m in range(len(step.captions)) if bool(step.valid[m]) and step.captions[m] != EXCLUDED]


def dca_rows(step: Step) -> list[int]:
    """BLA's rows whose caption mask is not empty."""
    return [m for m in bla_rows(step) if bool(step.caption_mask[m].any())]


@dataclass
class Inputs:
    """The heads' inputs for the right pairing, row by row (rows of :func:`bla_rows` / :func:`dca_rows`)."""

    tokens: torch.Tensor
    targets: torch.Tensor
    cls: torch.Tensor
    box: torch.Tensor
    features: torch.Tensor


def paired_inputs(capture: Capture, step: Step, cls_activation: str = "none") -> Inputs:
    """Select every row by hand: row m of the captioner, query_index[m] of the detector, captions[m]."""
    out = capture.outputs
    rows, det_rows = bla_rows(step), dca_rows(step)
    token = out[BLA_MODULE][:, 0]
    logits, mask = out["lm"], step.caption_mask
    act = ACTIVATIONS[cls_activation]
    return Inputs(
        tokens=torch.stack([token[m] for m in rows]),
        targets=text_encoder().encode([step.captions[m] for m in rows]),
        cls=act(torch.stack([out["cls_head"][tuple(step.query_index[m].tolist())] for m in det_rows])),
        box=torch.stack([out["box_head"][tuple(step.query_index[m].tolist())] for m in det_rows]),
        features=torch.stack([logits[m][mask[m]].mean(dim=0) for m in det_rows]),
    )


def plain_dca_head(heads: nn.Module) -> DCAHead:
    """A DCA head with the attached one's weights and ``cls_activation="none"`` (the activation is applied by
    :func:`paired_inputs`, so the class-score activation the config names is checked too)."""
    twin = DCAHead(num_classes=C, box_dim=BOX, caption_dim=V, dim=8, num_prompts=4, caption_projection="low_rank")
    twin.load_state_dict(heads.dca.state_dict(), strict=True)
    return twin


def expected_terms(heads: nn.Module, inputs: Inputs) -> tuple[torch.Tensor, torch.Tensor]:
    """(L_BLA, L_DCA) of the right pairing: the heads applied to the hand-selected rows (with gradient)."""
    bla = heads.bla(inputs.tokens, inputs.targets).loss
    dca = plain_dca_head(heads)(inputs.cls, inputs.box, inputs.features).loss
    return bla, dca


def gradients(loss: torch.Tensor, capture: Capture) -> dict[str, torch.Tensor]:
    """d loss / d (each tapped module's output); zeros where the loss does not reach it."""
    outputs = [capture.outputs[name] for name in TAPPED]
    grads = torch.autograd.grad(loss, outputs, retain_graph=True, allow_unused=True)
    return {name: torch.zeros_like(o) if g is None else g for name, o, g in zip(TAPPED, outputs, grads)}


def assert_same(got: torch.Tensor, want: torch.Tensor, capture: Capture, rtol: float = 1e-5) -> None:
    """``got`` equals ``want`` in value and in its gradient into every tapped output, row by row.

    Values to ``rtol``; each gradient to ``rtol`` and an absolute ``rtol`` of its largest entry (the masked mean is
    a matrix product in MTA and a plain mean here: they round apart in the last bits).
    """
    torch.testing.assert_close(got, want, rtol=rtol, atol=rtol * 1e-1)
    g_got, g_want = gradients(got, capture), gradients(want, capture)
    for name in TAPPED:
        scale = float(g_want[name].abs().max())
        torch.testing.assert_close(g_got[name], g_want[name], rtol=rtol, atol=rtol * scale + 1e-12,
                                   msg=lambda m, n=name: f"gradient into `{n}`: {m}")


def relative_distance(a: torch.Tensor, b: torch.Tensor, capture: Capture) -> float:
    """How far the gradients of two losses into the tapped outputs are apart, relative to the second's norm."""
    g_a, g_b = gradients(a, capture), gradients(b, capture)
    return _distance(g_a, g_b) / _norm(g_b)


def _swaps(n: int) -> Iterator[list[int]]:
    for i in range(n):
        for j in range(i + 1, n):
            order = list(range(n))
            order[i], order[j] = j, i
            yield order


def _distance(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    return float(torch.sqrt(sum((a[k] - b[k]).pow(2).sum() for k in a)))


def _norm(a: dict[str, torch.Tensor]) -> float:
    return float(torch.sqrt(sum(v.pow(2).sum() for v in a.values())))


def assert_pairing_is_visible(heads: nn.Module, inputs: Inputs, capture: Capture, margin: float = 1e-2) -> None:
    """The premise of every pairing test: swapping the targets of any two objects moves the gradient of L_BLA,
    and of L_DCA, into the tapped outputs by more than ``margin`` of its norm (a thousand times the relative
    tolerance the tests compare with), so an object aligned with another object's target cannot pass them."""
    twin = plain_dca_head(heads)
    right_bla, right_dca = expected_terms(heads, inputs)
    swapped_bla = [heads.bla(inputs.tokens, inputs.targets[o]).loss for o in _swaps(len(inputs.targets))]
    swapped_dca = [twin(inputs.cls, inputs.box, inputs.features[o]).loss for o in _swaps(len(inputs.features))]
    for name, right, swapped in (("bla", right_bla, swapped_bla), ("dca", right_dca, swapped_dca)):
        want = gradients(right, capture)
        assert swapped and _norm(want) > 0, name
        moved = [_distance(gradients(wrong, capture), want) / _norm(want) for wrong in swapped]
        assert min(moved) > margin, (name, moved)


def randomise_heads(heads: nn.Module, seed: int = 0) -> None:
    """Redraw the heads' matrices (N(0, 1/fan_in)) and vectors (N(0, 0.1²)); scalars (the CLIP temperature) stay.

    At init BLA's last layer is zero: no gradient reaches the stack and every pairing gives the same loss, which
    would hide a mispairing (see ``test_pairing.py::test_at_init_bla_cannot_tell_a_pairing``).
    """
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in heads.parameters():
            if p.dim() == 2:
                p.copy_(torch.randn(p.shape, generator=g) / p.shape[1] ** 0.5)
            elif p.dim() == 1:
                p.copy_(torch.randn(p.shape, generator=g) * 0.1)
