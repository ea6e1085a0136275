"""TOD3CapLite: output contract, caption rows, hooks, PEFT, export, predict, save / load."""

from __future__ import annotations

import pytest
import torch

from mta_plugin.boxes import encode_boxes
from mta_plugin.errors import DataFormatError, MTAConfigError, ShapeError
from mta_plugin.reference import (
    build_reference_stack,
    decode_detections,
    load_reference_stack,
    preset,
    save_reference_stack,
)
from tests.reference._reference_helpers import SMALL_HW, cams, corpus_of, make_batch, tiny_model


def test_demo_preset_shapes_and_keys():
    batch = make_batch(2, (3, 0))
    model = build_reference_stack("demo", caption_corpus=corpus_of(batch))
    head_out = {}
    model.pts_bbox_head.register_forward_hook(lambda m, a, o: head_out.update(o))
    out = model(*cams(batch))
    assert set(out) == {"bev_embed", "all_cls_scores", "all_bbox_preds", "cls_scores", "bbox_preds"}
    assert out["bev_embed"].shape == (32 * 32, 2, 64)
    assert out["all_cls_scores"].shape == (2, 2, 256, 10)
    assert out["all_bbox_preds"].shape == (2, 2, 256, 10)
    assert out["cls_scores"].shape == out["bbox_preds"].shape == (2, 256, 10)
    assert set(head_out) == {"bev_embed", "all_cls_scores", "all_bbox_preds", "enc_cls_scores",
                             "enc_bbox_preds"}
    # metric centres inside the point cloud range
    assert float(out["bbox_preds"][..., :2].detach().abs().max()) <= 51.2

    train = model.forward_train(batch)
    assert set(train.losses) == {"loss_cls", "loss_bbox", "loss_heatmap", "loss_det", "loss_lm"}
    assert all(v.dim() == 0 and torch.isfinite(v) for v in train.losses.values())
    expected_det = (2.0 * train.losses["loss_cls"] + 0.25 * train.losses["loss_bbox"]
                    + 1.0 * train.losses["loss_heatmap"])
    assert torch.allclose(train.losses["loss_det"], expected_det)
    targets = train.caption_targets
    rows = 2 * 8
    logits = train.llm_output.logits
    assert logits.shape[:2] == targets["caption_mask"].shape
    assert logits.shape == (rows, targets["caption_mask"].shape[1], len(model.tokenizer))
    assert len(targets["captions"]) == rows
    assert targets["query_index"].shape == (rows, 2) and targets["query_index"].dtype == torch.int64
    assert targets["valid"].dtype == torch.bool and targets["valid"].shape == (rows,)
    assert int(targets["valid"].sum()) == 3
    assert len(train.assignment) == 2 and train.assignment[1].query_index.numel() == 0


def test_caption_rows_follow_the_assignment():
    batch = make_batch(3, (6, 2, 0), **SMALL_HW, seed=1)
    model = tiny_model(batch, caption_sampling="first")
    out = model.forward_train(batch)
    t, m = out.caption_targets, 4
    qi, gi, valid = t["query_index"], t["gt_index"], t["valid"]
    assert qi[:, 0].tolist() == [0] * m + [1] * m + [2] * m
    for b in range(3):
        pairs = dict(zip(out.assignment[b].gt_index.tolist(), out.assignment[b].query_index.tolist()))
        for r in range(b * m, (b + 1) * m):
            if gi[r] >= 0:
                assert pairs[int(gi[r])] == int(qi[r, 1])
                assert t["captions"][r] == batch["gt_captions"][b][int(gi[r])]
    # 6 matched objects, M = 4, "first": the four lowest GT indices, all valid
    assert gi[:4].tolist() == [0, 1, 2, 3] and valid[:4].all()
    # 2 matched: both valid, then repeated and marked invalid
    assert gi[4:8].tolist() == [0, 1, 0, 1] and valid[4:8].tolist() == [True, True, False, False]
    assert t["caption_mask"][6:8].any(dim=1).all()  # repeats still carry their caption tokens
    # no object: padding rows
    assert gi[8:].tolist() == [-1] * 4 and not valid[8:].any()
    assert t["captions"][8:] == [""] * 4 and not t["caption_mask"][8:].any()
    # supervised positions per row = caption tokens + </s>
    for r in range(8):
        n = len(model.tokenizer(t["captions"][r], add_special_tokens=False).input_ids)
        assert int(t["caption_mask"][r].sum()) == n + 1


def test_random_caption_sampling_picks_distinct_matched_objects():
    batch = make_batch(1, (7,), **SMALL_HW, seed=2)
    model = tiny_model(batch).train()
    torch.manual_seed(3)
    gi = model.forward_train(batch).caption_targets["gt_index"]
    assert len(set(gi.tolist())) == 4 and min(gi.tolist()) >= 0


def test_hooks_fire_once_per_training_step_and_not_on_inference():
    batch = make_batch(2, (3, 1), **SMALL_HW)
    model = tiny_model(batch)
    calls: dict[str, list] = {}
    paths = ["pts_bbox_head", "caption_head", "caption_head.llm"] + [
        f"caption_head.visual_blocks.{i}" for i in range(len(model.caption_head.visual_blocks))
    ]
    modules = dict(model.named_modules())
    for path in paths:
        calls[path] = []
        modules[path].register_forward_hook(lambda m, a, o, p=path: calls[p].append(o))
    out = model.forward_train(batch)
    assert {p: len(v) for p, v in calls.items()} == {p: 1 for p in paths}
    n_tokens = 1 + model.caption_head.num_bev_tokens
    assert model.caption_head.num_bev_tokens == 4  # 10x10 BEV, stride 5
    for i in range(2):
        assert calls[f"caption_head.visual_blocks.{i}"][0].shape == (2 * 4, n_tokens, 64)
    assert calls["caption_head.llm"][0].logits is out.llm_output.logits
    assert calls["pts_bbox_head"][0]["all_cls_scores"] is out.det_outputs["all_cls_scores"]
    for v in calls.values():
        v.clear()
    model(*cams(batch))
    assert len(calls["pts_bbox_head"]) == 1
    assert all(len(calls[p]) == 0 for p in paths if p.startswith("caption_head"))


def test_peft_adapter_is_the_only_trainable_part_of_the_llm():
    batch = make_batch(1, (2,), **SMALL_HW)
    for mode, extra in (("adapter", set()), ("auto", {"embed_tokens.weight", "lm_head.weight"})):
        model = tiny_model(batch, llm_trainable=mode, adapter_layers=1, adapter_len=3)
        llm = model.caption_head.llm
        trainable = {n for n, p in llm.named_parameters() if p.requires_grad}
        adapters = {n for n in trainable if n.split(".")[-1].startswith("adaption_")}
        # adapter_layers=1 → only the top (second) decoder layer is adapted
        assert adapters == {
            "base_model.model.model.layers.1.self_attn.adaption_prompt",
            "base_model.model.model.layers.1.self_attn.adaption_gate",
        }
        assert {n.split("model.")[-1] for n in trainable - adapters} == extra
        assert sum(p.numel() for n, p in llm.named_parameters() if n in adapters) == 3 * 64 + 1
        own = [p for n, p in model.caption_head.named_parameters() if not n.startswith("llm.")]
        assert own and all(p.requires_grad for p in own)
        out = model.forward_train(batch)
        out.losses["loss_lm"].backward()
        frozen = [p for n, p in llm.named_parameters() if n not in trainable]
        assert frozen and all(p.grad is None for p in frozen)


def test_box_input_pred_lets_the_lm_loss_reach_the_regression_branch():
    batch = make_batch(1, (3,), **SMALL_HW)
    grads = {}
    for mode in ("gt", "pred", None):  # None: the default, which must be "pred" (paper Eq. 1)
        model = tiny_model(batch) if mode is None else tiny_model(batch, box_input=mode)
        seen = {}
        model.caption_head.register_forward_pre_hook(lambda m, a, seen=seen: seen.update(codes=a[1]))
        out = model.forward_train(batch)
        out.losses["loss_lm"].backward()
        grad = model.pts_bbox_head.reg_branches[-1][-1].weight.grad
        grads[mode] = 0.0 if grad is None else float(grad.abs().sum())
        # the BEV feeds the caption head in both modes
        assert model.pts_bbox_head.bev_embedding.weight.grad.abs().sum() > 0
        # the box token is the matched query's predicted code (pred) or the GT's code (gt)
        b, q = out.caption_targets["query_index"].unbind(1)
        predicted = out.det_outputs["all_bbox_preds"][-1][b, q].detach()
        if mode == "gt":
            gt = batch["gt_boxes"][0][out.caption_targets["gt_index"]]
            torch.testing.assert_close(seen["codes"], encode_boxes(gt))
            assert not seen["codes"].requires_grad
        else:
            torch.testing.assert_close(seen["codes"].detach(), predicted, rtol=0, atol=0)
            assert seen["codes"].requires_grad
    assert grads["gt"] == 0.0 and grads["pred"] > 0.0 and grads[None] == grads["pred"]
    assert preset("demo")["box_input"] == preset("paper")["box_input"] == "pred"


def test_torch_export_of_the_inference_graph():
    batch = make_batch(2, (1, 1), **SMALL_HW)
    model = tiny_model(batch).eval()
    program = torch.export.export(model, cams(batch), strict=False)
    got, want = program.module()(*cams(batch)), model(*cams(batch))
    assert set(got) == set(want)
    for key in want:
        torch.testing.assert_close(got[key], want[key])
    # the caption head is not part of the graph: its lifted parameters have no users
    caption_inputs = [
        n for n in program.graph.nodes if n.op == "placeholder" and "caption_head" in n.name
    ]
    assert caption_inputs and all(len(n.users) == 0 for n in caption_inputs)


def test_predict_returns_k_boxes_with_captions():
    batch = make_batch(2, (2, 0), **SMALL_HW)
    model = tiny_model(batch).train()
    results = model.predict(batch, max_new_tokens=6)
    assert model.training  # mode restored
    assert len(results) == 2
    for res in results:
        assert res["boxes"].shape == (5, 9) and res["scores"].shape == (5,)
        assert res["labels"].dtype == torch.int64 and int(res["labels"].max()) < 10
        assert torch.all(res["scores"][:-1] >= res["scores"][1:])
        assert len(res["captions"]) == 5 and all(isinstance(c, str) for c in res["captions"])
    sampled = model.predict(batch, max_new_tokens=4, top_p=0.9, temperature=0.7, num_boxes=3)
    assert [len(r["captions"]) for r in sampled] == [3, 3]
    with pytest.raises(MTAConfigError, match="top_p"):
        model.predict(batch, top_p=1.5)
    with pytest.raises(MTAConfigError, match="temperature"):
        model.predict(batch, top_p=0.9, temperature=0.0)


def test_decode_detections_by_hand():
    cls = torch.full((1, 4, 10), -5.0)
    cls[0, 2, 7] = 3.0
    cls[0, 0, 1] = 1.0
    codes = torch.zeros(1, 4, 10)
    codes[0, 2] = torch.tensor([5.0, -3.0, 0.0, 0.6931, 1.0, 0.0, 1.0, 0.0, 0.5, 0.0])
    res = decode_detections(cls, codes, num_boxes=2)[0]
    assert res["query_index"].tolist() == [2, 0]
    assert res["labels"].tolist() == [7, 1]
    assert res["scores"].tolist() == pytest.approx([torch.sigmoid(torch.tensor(3.0)).item(),
                                                    torch.sigmoid(torch.tensor(1.0)).item()])
    assert res["boxes"][0].tolist() == pytest.approx(
        [5.0, -3.0, 1.0, 1.0, 2.0, 1.0, 1.5707963, 0.5, 0.0], abs=1e-4
    )


def test_bad_inputs_raise_clear_errors():
    batch = make_batch(1, (2,), **SMALL_HW)
    model = tiny_model(batch)
    broken = dict(batch)
    del broken["gt_captions"]
    with pytest.raises(DataFormatError, match="gt_captions"):
        model.forward_train(broken)
    broken = {**batch, "gt_captions": [["only one"]]}
    with pytest.raises(DataFormatError, match=r"gt_captions'\]\[0\]"):
        model.forward_train(broken)
    broken = {**batch, "gt_captions": [["a car.", None]]}
    with pytest.raises(DataFormatError, match=r"gt_captions'\]\[0\]\[1\]"):
        model.forward_train(broken)
    with pytest.raises(ShapeError, match="intrinsics"):
        model(batch["images"], batch["intrinsics"][:, :5], batch["cam2ego"])
    with pytest.raises(MTAConfigError, match="unknown"):
        build_reference_stack("demo", caption_corpus=["a"], num_querys=3)
    with pytest.raises(MTAConfigError, match="preset"):
        preset("huge")
    with pytest.raises(MTAConfigError, match="caption_corpus"):
        build_reference_stack("demo")
    with pytest.raises(MTAConfigError, match="box_input"):
        tiny_model(batch, box_input="both")
    with pytest.raises(MTAConfigError, match="adapter_layers"):
        tiny_model(batch, adapter_layers=5)


def test_save_and_load_reproduce_the_model(tmp_path):
    from omegaconf import OmegaConf

    batch = make_batch(1, (3,), **SMALL_HW)
    # list values as Hydra passes them (ListConfig) must still serialise
    model = tiny_model(
        batch, caption_sampling="first", backbone_channels=OmegaConf.create([8, 16])
    ).eval()
    assert model.build_config["backbone_channels"] == [8, 16]
    save_reference_stack(model, tmp_path / "run")
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == [
        "config.json", "model.safetensors", "tokenizer"
    ]
    again = load_reference_stack(tmp_path / "run").eval()
    assert again.tokenizer.get_vocab() == model.tokenizer.get_vocab()
    torch.testing.assert_close(again(*cams(batch))["cls_scores"], model(*cams(batch))["cls_scores"])
    with torch.no_grad():
        a, b = model.forward_train(batch), again.forward_train(batch)
    torch.testing.assert_close(a.llm_output.logits, b.llm_output.logits)
    with pytest.raises(DataFormatError, match="config.json"):
        load_reference_stack(tmp_path)


def test_local_llama_checkpoint_path(tmp_path):
    from mta_plugin.reference import build_small_llama, build_word_tokenizer

    batch = make_batch(1, (2,), **SMALL_HW)
    ckpt = tmp_path / "llama"
    tok = build_word_tokenizer(corpus_of(batch), save_dir=ckpt)
    build_small_llama(len(tok), hidden_size=48, num_layers=3, num_heads=4).save_pretrained(ckpt)
    model = tiny_model(batch, llm_path=str(ckpt), adapter_layers=2)
    assert model.caption_head.llm.config.num_hidden_layers == 3
    assert model.caption_head.visual_proj.out_features == 48
    trainable = [n for n, p in model.caption_head.llm.named_parameters() if p.requires_grad]
    assert len(trainable) == 4 and all(".adaption_" in n for n in trainable)
    save_reference_stack(model, tmp_path / "run")
    from safetensors.torch import load_file

    saved = load_file(str(tmp_path / "run" / "model.safetensors"))
    assert not any("q_proj" in k for k in saved)  # frozen base weights stay in the checkpoint
    model.eval()
    again = load_reference_stack(tmp_path / "run").eval()
    with torch.no_grad():
        a, b = model.forward_train(batch), again.forward_train(batch)
    torch.testing.assert_close(a.llm_output.logits, b.llm_output.logits)


def test_paper_preset_constructs_and_runs():
    batch = make_batch(1, (2,), **SMALL_HW)
    model = build_reference_stack("paper", caption_corpus=corpus_of(batch))
    head, cap = model.pts_bbox_head, model.caption_head
    assert (head.num_queries, len(head.cls_branches), head.embed_dims) == (900, 6, 256)
    assert (head.bev_h, head.bev_w) == (50, 50)
    assert len(cap.visual_blocks) == 8 and cap.num_bev_tokens == 100
    assert cap.visual_blocks[0].attn.num_heads == 16 and cap.box_proj.out_features == 768
    with torch.no_grad():
        out = model.forward_train(batch)
    assert out.det_outputs["all_cls_scores"].shape == (6, 1, 900, 10)
    assert out.det_outputs["bev_embed"].shape == (2500, 1, 256)
    assert out.llm_output.logits.shape[:2] == out.caption_targets["caption_mask"].shape
    assert out.llm_output.logits.shape[0] == 8
