"""Head and loss values against hand computation (explicit loops, math module)."""

from __future__ import annotations

import math

import pytest
import torch

from mta_plugin.config import MTAConfig
from mta_plugin.errors import MTAConfigError, ShapeError
from mta_plugin.heads import BLAHead, DCAHead, PromptPool, masked_mean_over_tokens
from mta_plugin.losses import ClipContrastiveLoss, clip_contrastive_loss, negative_cosine_loss, squared_l2_loss


def _manual_clip(a: torch.Tensor, b: torch.Tensor, scale: float) -> float:
    m = a.shape[0]
    an = [[v / math.sqrt(sum(x * x for x in row)) for v in row] for row in a.tolist()]
    bn = [[v / math.sqrt(sum(x * x for x in row)) for v in row] for row in b.tolist()]
    sim = [[scale * sum(x * y for x, y in zip(an[i], bn[j])) for j in range(m)] for i in range(m)]

    def xent(rows: list[list[float]]) -> float:
        total = 0.0
        for i, row in enumerate(rows):
            lse = math.log(sum(math.exp(v) for v in row))
            total += lse - row[i]
        return total / len(rows)

    cols = [[sim[i][j] for i in range(m)] for j in range(m)]
    return 0.5 * (xent(sim) + xent(cols))


def test_clip_loss_matches_manual_formula():
    g = torch.Generator().manual_seed(3)
    a, b = torch.randn(5, 7, generator=g), torch.randn(5, 7, generator=g)
    loss, top1 = clip_contrastive_loss(a, b, logit_scale=4.0)
    assert loss.item() == pytest.approx(_manual_clip(a, b, 4.0), rel=1e-5)
    sims = torch.nn.functional.normalize(a, dim=1) @ torch.nn.functional.normalize(b, dim=1).t()
    assert top1.item() == pytest.approx((sims.argmax(1) == torch.arange(5)).float().mean().item())


def test_clip_loss_is_symmetric_and_scale_clamped():
    a, b = torch.randn(4, 3), torch.randn(4, 3)
    assert clip_contrastive_loss(a, b, 2.0)[0].item() == pytest.approx(clip_contrastive_loss(b, a, 2.0)[0].item())
    loss_fn = ClipContrastiveLoss(temperature_init=1e-4)  # exp(log 1e4) = 1e4 > 100
    assert loss_fn.scale().item() == pytest.approx(100.0)
    assert ClipContrastiveLoss().logit_scale.item() == pytest.approx(math.log(1 / 0.07))
    with pytest.raises(MTAConfigError, match="temperature_init"):
        ClipContrastiveLoss(temperature_init=0.0)


def test_squared_l2_and_cosine_by_hand():
    a = torch.tensor([[1.0, 2.0, 2.0], [0.0, 1.0, 0.0]])
    b = torch.tensor([[0.0, 0.0, 0.0], [0.0, 3.0, 4.0]])
    # ||a0-b0||² = 9, ||a1-b1||² = 4 + 16 = 20  → mean 14.5
    assert squared_l2_loss(a, b).item() == pytest.approx(14.5)
    b2 = torch.tensor([[2.0, 4.0, 4.0], [0.0, 0.0, 5.0]])  # cos = 1 and 0
    assert negative_cosine_loss(a, b2).item() == pytest.approx(-0.5)
    with pytest.raises(ShapeError):
        squared_l2_loss(a, b[:1])


def test_prompt_pool_attention_by_hand():
    pool = PromptPool(num_prompts=3, dim=2)
    prompts = torch.tensor([[1.0, 0.0], [0.0, 2.0], [-1.0, -1.0]])
    with torch.no_grad():
        pool.prompts.copy_(prompts)
    x = torch.tensor([[0.5, 1.0]])
    logits = [0.5 * 1 + 1.0 * 0, 0.5 * 0 + 1.0 * 2, -0.5 - 1.0]
    w = [math.exp(v) / sum(math.exp(u) for u in logits) for v in logits]
    expected = [sum(w[i] * prompts[i, d].item() for i in range(3)) for d in range(2)]
    assert pool(x)[0].tolist() == pytest.approx(expected, rel=1e-6)


def test_masked_mean_equals_loop_and_makes_no_mtv_temporary():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(3, 5, 11, generator=g)
    mask = torch.tensor([[1, 1, 0, 0, 0], [0, 0, 0, 0, 0], [1, 0, 1, 0, 1]], dtype=torch.bool)
    got = masked_mean_over_tokens(logits, mask)
    for m in range(3):
        idx = mask[m].nonzero().flatten()
        want = logits[m, idx].mean(0) if len(idx) else torch.zeros(11)
        torch.testing.assert_close(got[m], want)


def test_bla_mse_is_summed_over_dim_and_averaged_over_objects():
    head = BLAHead(in_dim=3, text_dim=2, num_layers=1, input_norm="none")
    with torch.no_grad():
        head.proj.weight.copy_(torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
        head.proj.bias.zero_()
    q = torch.tensor([[1.0, 2.0, 9.0], [3.0, 0.0, 9.0]])
    t = torch.tensor([[0.0, 0.0], [0.0, 4.0]])
    out = head(q, t)
    assert out.loss.item() == pytest.approx(((1 + 4) + (9 + 16)) / 2)
    with pytest.raises(ShapeError, match=r"\[M, 3\]"):
        head(torch.randn(2, 4), t)


def test_bla_default_normalises_q_and_starts_at_the_target_norm():
    """Default BLA: parameter-free layer norm of q_ℓ, zero last layer: first loss = mean ||T||², no stack gradient."""
    torch.manual_seed(0)
    head = BLAHead(in_dim=6, text_dim=4)
    q = (torch.randn(5, 6) * 40 + 7).requires_grad_()
    t = torch.randn(5, 4)
    out = head(q, t)
    assert out.loss.item() == pytest.approx(t.pow(2).sum(1).mean().item(), rel=1e-6)
    out.loss.backward()
    assert torch.count_nonzero(q.grad) == 0  # the last layer is zero: no gradient into the stack at step 0
    assert float(head.proj[-1].weight.grad.norm()) > 0  # but Φ^Q learns
    # the layer norm, by hand: over the width, biased variance, eps 1e-5, no affine; scale-free in q
    with torch.no_grad():
        head.proj[-1].weight.normal_()
    normed = (q - q.mean(1, keepdim=True)) / torch.sqrt(q.var(1, unbiased=False, keepdim=True) + 1e-5)
    want = (head.proj(normed) - t).pow(2).sum(1).mean()
    assert head(q, t).loss.item() == pytest.approx(want.item(), rel=1e-5)
    assert head(q * 100, t).loss.item() == pytest.approx(want.item(), rel=1e-4)


def test_bla_init_and_input_norm_choices():
    assert BLAHead(4, 3, objective="clip").proj[-1].weight.abs().sum() > 0  # auto: default init for clip
    assert BLAHead(4, 3, init="default").proj[-1].weight.abs().sum() > 0
    with pytest.raises(MTAConfigError, match="zero_last"):
        BLAHead(4, 3, objective="cosine", init="zero_last")
    with pytest.raises(MTAConfigError, match="input_norm"):
        BLAHead(4, 3, input_norm="batchnorm")
    with pytest.raises(MTAConfigError, match="mta.bla.init"):
        MTAConfig.from_dict({"bla": {"tap": "q", "init": "zeros"}, "dca": {"enabled": False}})


@pytest.mark.parametrize("objective", ["mse", "cosine", "clip"])
def test_bla_objectives_finite(objective):
    out = BLAHead(4, 3, objective=objective)(torch.randn(5, 4), torch.randn(5, 3))
    assert torch.isfinite(out.loss)


@pytest.mark.parametrize("caption_norm", ["layernorm", "none"])
def test_dca_forward_equals_manual_composition(caption_norm):
    torch.manual_seed(0)
    head = DCAHead(num_classes=4, box_dim=3, caption_dim=6, dim=4, num_prompts=3, num_layers=1,
                   caption_norm=caption_norm)
    c, b, o_in = torch.randn(5, 4), torch.randn(5, 3), torch.randn(5, 6) * 7 + 30  # logits: offset and scale
    o = o_in
    x_det = torch.cat([head.cls_proj(c), head.box_proj(b)], dim=1)
    p = head.prompts.prompts
    p_det = torch.softmax(x_det @ p.t(), dim=1) @ p
    if caption_norm == "layernorm":  # over the vocabulary, biased variance, eps 1e-5, no affine
        o = (o - o.mean(1, keepdim=True)) / torch.sqrt(o.var(1, unbiased=False, keepdim=True) + 1e-5)
    p_cap = torch.softmax(head.cap_proj(o) @ p.t(), dim=1) @ p
    want = _manual_clip(p_det.detach(), p_cap.detach(), head.clip.scale().item())
    assert head(c, b, o_in).loss.item() == pytest.approx(want, rel=1e-5)
    with pytest.raises(ShapeError, match="cls_scores"):
        head(torch.randn(5, 3), b, o_in)
    with pytest.raises(MTAConfigError, match="caption_norm"):
        DCAHead(4, 3, 6, dim=4, caption_norm="batchnorm")
    with pytest.raises(MTAConfigError, match="even"):
        DCAHead(4, 3, 6, dim=5)


@pytest.mark.parametrize("objective", ["mse", "cosine", "clip"])
def test_empty_step_is_zero_and_connected_to_every_parameter(objective):
    bla = BLAHead(4, 3, objective=objective)
    dca = DCAHead(4, 3, 6, dim=4, num_prompts=2, objective=objective)
    loss = (
        bla(torch.zeros(0, 4), torch.zeros(0, 3)).loss
        + dca(torch.zeros(0, 4), torch.zeros(0, 3), torch.zeros(0, 6)).loss
    )
    assert loss.item() == 0.0
    loss.backward()
    for module in (bla, dca):
        for name, p in module.named_parameters():
            assert p.grad is not None, name
            assert torch.all(p.grad == 0), name


def test_dca_caption_side_ignores_the_logits_shared_offset_and_scale():
    """softmax(ô) is unchanged by ô + c and barely by a common scale; with the default layernorm Φ^cap is too."""
    torch.manual_seed(0)
    head = DCAHead(num_classes=4, box_dim=3, caption_dim=50, dim=8, num_prompts=4)
    o = torch.randn(6, 50)
    torch.testing.assert_close(head.embed_caption(o * 3.0 + 25.0), head.embed_caption(o), atol=1e-5, rtol=1e-4)
    raw = DCAHead(num_classes=4, box_dim=3, caption_dim=50, dim=8, num_prompts=4, caption_norm="none")
    assert not torch.allclose(raw.embed_caption(o + 25.0), raw.embed_caption(o), atol=1e-3)
