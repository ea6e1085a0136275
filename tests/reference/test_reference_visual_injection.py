"""The positive control's caption-head options: TOD3Cap's gated visual injection, the BEV feature at the box centre,
the oracle fact embedding. Checked against the bare LLM's own outputs, a hand gated attention, and grid_sample-free
hand interpolation."""

from __future__ import annotations

import math

import pytest
import torch

from mta_plugin.errors import MTAConfigError
from mta_plugin.reference import build_reference_stack
from mta_plugin.reference.lit import probe_batch
from mta_plugin.reference.llm import build_small_llama
from mta_plugin.reference.visual_adapter import VisualAdapter, decoder_layers

CORPUS = ["a red car about 8 meters away in front of the ego car .", "a blue truck ."]


def _small_llm():
    torch.manual_seed(0)
    return build_small_llama(vocab_size=20, hidden_size=16, num_layers=2, num_heads=2, intermediate_size=32)


def test_closed_gates_leave_the_llm_exactly_as_it_was_and_open_ones_add_a_gated_attention():
    llm = _small_llm()
    adapter = VisualAdapter(llm, num_layers=1)
    ids = torch.randint(0, 20, (3, 5))
    visual = torch.randn(3, 4, 16)
    bare = llm(input_ids=ids, output_hidden_states=True)
    with adapter.injecting(visual):
        closed = llm(input_ids=ids).logits
    assert torch.equal(closed, bare.logits)
    # by hand: the last layer's attention output gets o_proj(g · softmax(q k_vᵀ/√d) v_v), its input the layer's
    # input-normed hidden state
    layer = decoder_layers(llm)[-1]
    captured = {}
    handle = layer.self_attn.register_forward_hook(
        lambda _m, _a, kw, out: captured.update(h=kw["hidden_states"], out=out[0]), with_kwargs=True)
    llm(input_ids=ids)
    plain_out = captured["out"]
    adapter.gates.data.fill_(0.7)
    with adapter.injecting(visual):
        opened = llm(input_ids=ids).logits
    handle.remove()
    attn = layer.self_attn
    h = captured["h"]
    q = attn.q_proj(h).view(3, 5, 2, 8).transpose(1, 2)
    k = attn.k_proj(visual).view(3, 4, 2, 8).transpose(1, 2)
    v = attn.v_proj(visual).view(3, 4, 2, 8).transpose(1, 2)
    hand = attn.o_proj((0.7 * torch.softmax(q @ k.transpose(2, 3) / math.sqrt(8), -1) @ v).transpose(1, 2)
                       .reshape(3, 5, 16))
    torch.testing.assert_close(captured["out"], plain_out + hand, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(opened, bare.logits)
    # outside `injecting` nothing is added
    assert torch.equal(llm(input_ids=ids).logits, bare.logits)


def test_adapter_injection_trains_the_gates_first_and_reads_no_prefix():
    torch.manual_seed(0)
    model = build_reference_stack("demo", caption_corpus=CORPUS, visual_injection="adapter")
    assert model.caption_head.prefix_len == 0
    out = model.forward_train(probe_batch())
    text_len = out.caption_targets["caption_mask"].shape[1]
    assert out.llm_output.logits.shape[1] == text_len  # no visual positions in the logits
    out.losses["loss_lm"].backward()
    head = model.caption_head
    assert float(head.visual_adapter.gates.grad.abs().sum()) > 0
    assert float(head.visual_proj.weight.grad.abs().sum()) == 0.0  # gates at 0: nothing reaches the tokens yet
    head.visual_adapter.gates.data.fill_(0.5)
    model.zero_grad()
    model.forward_train(probe_batch()).losses["loss_lm"].backward()
    assert float(head.visual_proj.weight.grad.abs().sum()) > 0
    assert isinstance(model.predict(probe_batch(), max_new_tokens=4)[0]["captions"], list)  # generation runs


def test_prefix_injection_is_the_default_and_unchanged():
    torch.manual_seed(0)
    model = build_reference_stack("demo", caption_corpus=CORPUS)
    assert model.caption_head.visual_adapter is None and model.caption_head.object_bev_proj is None
    assert model.caption_head.fact_embed is None and model.caption_head.prefix_len == 4


def test_object_token_adds_the_bev_feature_at_the_box_centre():
    torch.manual_seed(0)
    model = build_reference_stack("demo", caption_corpus=CORPUS, object_token="box+bev", bev_h=4, bev_w=4,
                                  bev_token_stride=1,
                                  point_cloud_range=[-4.0, -4.0, -5.0, 4.0, 4.0, 3.0])
    head = model.caption_head
    bev = torch.randn(2, 64, 4, 4)
    # cell (row i, col j) has its centre at x = -4 + (j + 0.5) * 2, y = -4 + (i + 0.5) * 2
    codes = torch.zeros(3, 10)
    codes[0, :2] = torch.tensor([-3.0, -3.0])  # cell (0, 0) centre
    codes[1, :2] = torch.tensor([1.0, 3.0])    # cell (3, 2) centre
    codes[2, :2] = torch.tensor([0.0, -3.0])   # halfway between cells (0, 1) and (0, 2)
    sample = torch.tensor([0, 1, 1])
    got = head.bev_at_centres(bev, codes, sample)
    torch.testing.assert_close(got[0], bev[0, :, 0, 0])
    torch.testing.assert_close(got[1], bev[1, :, 3, 2])
    torch.testing.assert_close(got[2], 0.5 * (bev[1, :, 0, 1] + bev[1, :, 0, 2]))
    token = head.object_tokens(bev, codes, sample, None)
    torch.testing.assert_close(token, head.box_proj(codes) + head.object_bev_proj(got))


def _one_camera(focal: float = 10.0, hw: tuple[int, int] = (20, 40)):
    """One camera at the ego origin looking along ego +x (camera z = ego x, camera x = -ego y, camera y = -ego z)."""
    intrinsics = torch.tensor([[focal, 0.0, hw[1] / 2], [0.0, focal, hw[0] / 2], [0.0, 0.0, 1.0]])
    cam2ego = torch.eye(4)
    cam2ego[:3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    return intrinsics, cam2ego


def test_image_object_token_samples_the_cameras_at_the_box_centre_projection():
    from mta_plugin.reference.caption_head import CaptionMap

    torch.manual_seed(0)
    model = build_reference_stack("demo", caption_corpus=CORPUS, object_token="box+image")
    head = model.caption_head
    channels = head.object_image_proj.in_features
    assert head.object_bev_proj is None
    assert channels == model.img_backbone.stages[0].out_channels  # the first stage's width
    hw = (20, 40)
    k, c2e = _one_camera(10.0, hw)
    # two samples, two cameras each: camera 1 of sample 1 is camera 0 turned to look backwards (ego -x)
    back = c2e.clone()
    back[:3, :3] = torch.diag(torch.tensor([-1.0, -1.0, 1.0])) @ c2e[:3, :3]
    intrinsics = k.expand(2, 2, 3, 3).clone()
    cam2ego = torch.stack([torch.stack([c2e, c2e]), torch.stack([c2e, back])])
    feats = torch.randn(2, 2, channels, hw[0], hw[1])  # one feature per pixel (stride 1 here)
    views = CaptionMap(torch.zeros(2, 64, 32, 32), feats, intrinsics, cam2ego, hw)
    codes = torch.zeros(3, 10)
    # (x, y, z) = (10, 0, 0) projects to pixel (u, v) = (20, 10) (project_to_cameras: pixel i's centre at i), the
    # feature at row 10, column 20; (10, -10.5, 0) to (30.5, 10): halfway between columns 30 and 31
    codes[0, [0, 1, 4]] = torch.tensor([10.0, 0.0, 0.0])
    codes[1, [0, 1, 4]] = torch.tensor([10.0, -10.5, 0.0])
    codes[2, [0, 1, 4]] = torch.tensor([-10.0, 0.0, 0.0])  # behind sample 1's camera 0, ahead of its camera 1
    sample = torch.tensor([0, 1, 1])
    got = head.image_at_centres(views, codes, sample)
    # sample 0: both cameras look ahead and see it: their mean
    torch.testing.assert_close(got[0], 0.5 * (feats[0, 0, :, 10, 20] + feats[0, 1, :, 10, 20]))
    # sample 1: only camera 0 sees a point ahead; only camera 1 (looking back) sees the point behind
    torch.testing.assert_close(got[1], 0.5 * (feats[1, 0, :, 10, 30] + feats[1, 0, :, 10, 31]))
    torch.testing.assert_close(got[2], feats[1, 1, :, 10, 20])
    token = head.object_tokens(views, codes, sample, None)
    torch.testing.assert_close(token, head.box_proj(codes) + head.object_image_proj(got))
    with pytest.raises(Exception, match="CaptionMap"):
        head.object_tokens(views.bev, codes, sample, None)


def test_image_object_token_trains_and_evaluates_and_leaves_the_detector_bitwise():
    torch.manual_seed(0)
    plain = build_reference_stack("demo", caption_corpus=CORPUS)
    torch.manual_seed(0)
    model = build_reference_stack("demo", caption_corpus=CORPUS, object_token="box+image")
    model.load_state_dict(plain.state_dict(), strict=False)
    batch = probe_batch()
    images = batch["images"]
    out, first = model.img_backbone.forward_with_first_stage(images.flatten(0, 1))
    assert torch.equal(out, model.img_backbone(images.flatten(0, 1)))
    assert first.shape[-2:] == ((images.shape[-2] + 1) // 2, (images.shape[-1] + 1) // 2)
    model.eval()
    plain.eval()
    with torch.no_grad():  # the inference graph does not read the caption head
        bare = plain(batch["images"], batch["intrinsics"], batch["cam2ego"])
        mine = model(batch["images"], batch["intrinsics"], batch["cam2ego"])
    assert all(torch.equal(bare[key], mine[key]) for key in bare)
    model.train()
    loss = model.forward_train(batch).losses["loss_lm"]
    loss.backward()
    assert float(model.caption_head.object_image_proj.weight.grad.abs().sum()) > 0
    assert float(model.img_backbone.stages[0].weight.grad.abs().sum()) > 0  # the LM loss reaches the first stage
    found = model.caption_gt_boxes(dict(batch), generate=True, max_new_tokens=4)
    assert len(found.captions) == len(found.references) > 0


def test_lift_and_image_object_token_adds_both():
    from mta_plugin.reference.caption_head import CaptionMap

    torch.manual_seed(0)
    model = build_reference_stack("demo", caption_corpus=CORPUS, object_token="box+lift+image")
    head = model.caption_head
    lift = head.object_bev_proj.in_features
    hw = (20, 40)
    k, c2e = _one_camera(10.0, hw)
    feats = torch.randn(1, 1, head.object_image_proj.in_features, *hw)
    bev = torch.randn(1, 64 + lift, 32, 32)
    views = CaptionMap(bev, feats, k.view(1, 1, 3, 3), c2e.view(1, 1, 4, 4), hw)
    codes = torch.zeros(2, 10)
    codes[:, [0, 1, 4]] = torch.tensor([[10.0, 0.0, 0.0], [20.0, 2.0, 1.0]])
    sample = torch.zeros(2, dtype=torch.long)
    token = head.object_tokens(views, codes, sample, None)
    expected = (head.box_proj(codes) + head.object_image_proj(head.image_at_centres(views, codes, sample))
                + head.object_bev_proj(head.bev_at_centres(bev[:, 64:], codes, sample)))
    torch.testing.assert_close(token, expected)
    model.train()
    model.forward_train(probe_batch()).losses["loss_lm"].backward()
    assert float(head.object_bev_proj.weight.grad.abs().sum()) > 0
    assert float(head.object_image_proj.weight.grad.abs().sum()) > 0


def test_oracle_colour_hands_the_caption_colour_as_a_fact():
    torch.manual_seed(0)
    model = build_reference_stack("demo", caption_corpus=CORPUS, oracle_colour=True)
    facts = model.caption_facts(["A blue car.", "A car.", ""], torch.device("cpu"))
    from mta_plugin.data.synthetic.paint import PAINT_NAMES

    assert facts.tolist() == [1 + PAINT_NAMES.index("blue"), 0, 0]
    assert model.caption_head.fact_embed.num_embeddings == 1 + len(PAINT_NAMES)


def test_bad_options_are_refused():
    with pytest.raises(MTAConfigError, match="visual_injection"):
        build_reference_stack("demo", caption_corpus=CORPUS, visual_injection="cross")
    with pytest.raises(MTAConfigError, match="object_token"):
        build_reference_stack("demo", caption_corpus=CORPUS, object_token="bev")
    with pytest.raises(MTAConfigError, match="num_layers"):
        VisualAdapter(_small_llm(), num_layers=3)


def test_gate_lr_puts_the_visual_adapter_gates_in_a_group_of_their_own():
    from mta_plugin.reference.lit import ReferenceLitModule

    def groups(**optimizer):
        torch.manual_seed(0)
        module = ReferenceLitModule(stack={"preset": "demo", "visual_injection": "adapter"}, caption_corpus=CORPUS,
                                    optimizer={"lr": 1e-3, **optimizer})
        return module, module._param_groups()

    module, plain = groups()
    gates = module.stack.caption_head.visual_adapter.gates
    assert len(plain) == 1 and any(p is gates for p in plain[0]["params"])
    module, split = groups(gate_lr=1e-2)
    gates = module.stack.caption_head.visual_adapter.gates
    assert [len(g["params"]) for g in split] == [len(plain[0]["params"]) - 1, 1]
    assert split[1]["params"][0] is gates and split[1]["lr"] == 1e-2 and split[1]["weight_decay"] == 0.0
    with pytest.raises(MTAConfigError, match="gate_lr"):
        groups(gate_lr=-1)


def test_box_plus_lift_samples_the_lift_behind_the_bev_channels():
    torch.manual_seed(0)
    model = build_reference_stack("demo", caption_corpus=CORPUS, object_token="box+lift")
    head = model.caption_head
    batch = probe_batch()
    det = model._detect(batch["images"], batch["intrinsics"], batch["cam2ego"], caption_map=True)
    caption_map = det["caption_map"]
    encoder = model.pts_bbox_head.transformer.encoder
    lifted = encoder.lift(model.extract_feat(batch["images"]), batch["intrinsics"], batch["cam2ego"],
                          tuple(batch["images"].shape[-2:]))
    torch.testing.assert_close(caption_map[:, : head.bev_dims], model.bev_map(det["bev_embed"]))
    torch.testing.assert_close(caption_map[:, head.bev_dims:], lifted)
    codes = torch.zeros(1, 10)
    codes[0, :2] = torch.tensor([8.0, 0.0])  # the probe batch's object
    token = head.object_tokens(caption_map, codes, torch.zeros(1, dtype=torch.long), None)
    want = head.box_proj(codes) + head.object_bev_proj(head.bev_at_centres(lifted, codes, torch.zeros(1).long()))
    torch.testing.assert_close(token, want)
    assert head.object_bev_proj.in_features == lifted.shape[1]
