"""FactReadout and DetectionCaptionAgreement against hand counts; the probe against separable and shuffled data;
the model's teacher-forced fact readout against a cross-entropy computed by hand from the same logits."""

from __future__ import annotations

import math

import pytest
import torch

from mta_plugin.errors import DataFormatError, MTAConfigError
from mta_plugin.metrics import DetectionCaptionAgreement, FactReadout
from mta_plugin.metrics.functional.readouts import (
    class_variance_share,
    fact_counts,
    fact_word,
    linear_probe_accuracy,
    scene_fold,
)

WORDS = ("red", "blue", "green", "yellow")


def _pred(captions, target, forced, nll, probe=None):
    out = {"gt_box_index": torch.arange(len(captions)), "gt_box_captions": captions,
           "gt_box_fact_target": torch.tensor(target), "gt_box_fact_forced": torch.tensor(forced),
           "gt_box_fact_nll": torch.tensor(nll, dtype=torch.float64)}
    if probe is not None:
        out["gt_box_probe"] = probe
    return out


def test_fact_word_reads_whole_words_only():
    assert fact_word("A Red car", WORDS) == "red"
    assert fact_word("A reddish car, bluebird", WORDS) is None
    assert fact_word("a car, green and red", WORDS) == "green"  # the first one named


def test_fact_counts_by_hand():
    generated = ["A red car.", "A blue car.", "A car.", "A green bus.", "A red truck."]
    references = ["A red car.", "A red car.", "A yellow car.", "A parked bus.", "A red truck."]
    # the 4th reference names no colour: not counted; correct: 1st and 5th; named: 1st, 2nd, 5th
    assert fact_counts(generated, references, WORDS) == {"total": 4, "correct": 2, "named": 3}
    with pytest.raises(DataFormatError, match="as many"):
        fact_counts(["a"], [], WORDS)


def test_fact_readout_values_by_hand_and_merged_states_equal_one_pass():
    preds = [_pred(["A red car.", "A car."], [0, 1], [0, 0], [0.25, 2.0]),
             _pred(["A yellow bus.", "A green bus."], [3, -1], [3, -1], [0.5, math.nan])]
    targets = [{"captions": ["A red car.", "A blue car."], "meta": {"scene_token": "a"}},
               {"captions": ["A yellow bus.", "A bus."], "meta": {"scene_token": "b"}}]
    one = FactReadout(WORDS, name="colour")
    one.update(preds, targets)
    got = {k: float(v) for k, v in one.compute().items()}
    assert got["colour/accuracy"] == pytest.approx(2 / 3) and got["colour/named"] == pytest.approx(2 / 3)
    assert got["colour/forced_accuracy"] == pytest.approx(2 / 3)  # rows with a fact: 3, forced right: 2
    assert got["colour/forced_top_share"] == pytest.approx(2 / 3)  # forced: red, red, yellow
    assert got["colour/nll"] == pytest.approx((0.25 + 2.0 + 0.5) / 3)
    assert got["colour/count"] == 3 and got["colour/forced_count"] == 3
    a, b = FactReadout(WORDS, name="colour"), FactReadout(WORDS, name="colour")
    a.update(preds[:1], targets[:1])
    b.update(preds[1:], targets[1:])
    a.merge_state(b)
    assert {k: float(v) for k, v in a.compute().items()} == got


def test_a_captioner_that_says_one_colour_for_every_object_has_a_top_share_of_one():
    # at chance either way, but only the constant one names one colour whatever it sees
    targets = [{"captions": ["A red car.", "A blue car.", "A green car.", "A yellow car."], "meta": {}}]
    for forced, top in (([1, 1, 1, 1], 1.0), ([1, 2, 3, 0], 0.25)):
        metric = FactReadout(WORDS, name="colour")
        metric.update([_pred(["A car."] * 4, [0, 1, 2, 3], forced, [1.0] * 4)], targets)
        got = {k: float(v) for k, v in metric.compute().items()}
        assert got["colour/forced_accuracy"] == pytest.approx(0.25 if top == 1.0 else 0.0)
        assert got["colour/forced_top_share"] == pytest.approx(top)


def test_a_forced_choice_outside_the_words_is_an_error_naming_it():
    metric = FactReadout(WORDS, name="colour")
    bad = _pred(["A car."], [0], [4], [1.0])  # 4 words: index 4 is none of them
    with pytest.raises(DataFormatError, match=r"gt_box_fact_forced'\]` to index the 4 words, got \[4\]"):
        metric.update([bad], [{"captions": ["A red car."], "meta": {}}])


def test_linear_probe_on_separable_features_and_on_noise():
    g = torch.Generator().manual_seed(0)
    labels = torch.arange(200) % 4
    centres = torch.randn(4, 16, generator=g) * 3
    features = centres[labels] + 0.3 * torch.randn(200, 16, generator=g)
    folds = (torch.arange(200) // 7) % 2
    assert linear_probe_accuracy(features, labels, folds, 4) == 1.0
    noise = torch.randn(200, 16, generator=g)
    assert linear_probe_accuracy(noise, labels, folds, 4) < 0.45  # chance 0.25
    assert math.isnan(linear_probe_accuracy(features, labels, torch.zeros(200, dtype=torch.long), 4))


def test_class_variance_share_by_hand():
    # class 0 at (0, ±1), class 1 at (2, ±1), class 2 at (2, ±3): grand mean (4/3, 0); between:
    # 2·(16/9) + 2·(4/9) + 2·(4/9) = 48/9; total: between + within (2·1 + 2·1 + 2·9 = 22)
    x = torch.tensor([[0.0, 1.0], [0.0, -1.0], [2.0, 1.0], [2.0, -1.0], [2.0, 3.0], [2.0, -3.0]])
    y = torch.tensor([0, 0, 1, 1, 2, 2])
    assert class_variance_share(x, y, 3) == pytest.approx((48 / 9) / (48 / 9 + 22))
    assert class_variance_share(x, y, 4) == pytest.approx((48 / 9) / (48 / 9 + 22))  # an absent class adds nothing
    assert class_variance_share(x[:, 1:], y, 3) == 0.0  # the second coordinate does not tell the classes apart
    assert math.isnan(class_variance_share(x[:0], y[:0], 3))
    with pytest.raises(DataFormatError, match="labels"):
        class_variance_share(x, y[:3], 3)


def test_fact_readout_probe_folds_by_scene():
    g = torch.Generator().manual_seed(1)
    centres = torch.randn(4, 8, generator=g) * 3
    preds, targets = [], []
    scenes = [f"scene-{i}" for i in range(12)]
    assert {scene_fold(s) for s in scenes} == {0, 1}
    for i, scene in enumerate(scenes):
        labels = [(i + j) % 4 for j in range(4)]
        feats = centres[torch.tensor(labels)] + 0.1 * torch.randn(4, 8, generator=g)
        preds.append(_pred([f"A {WORDS[k]} car." for k in labels], labels, labels, [0.1] * 4, probe=feats))
        targets.append({"captions": [f"A {WORDS[k]} car." for k in labels], "meta": {"scene_token": scene}})
    metric = FactReadout(WORDS, name="colour", probe_dim=8)
    metric.update(preds, targets)
    out = metric.compute()
    assert float(out["colour/probe_accuracy"]) == 1.0
    features = torch.cat([p["gt_box_probe"] for p in preds])
    labels = torch.cat([p["gt_box_fact_target"] for p in preds])
    assert float(out["colour/probe_variance_share"]) == pytest.approx(class_variance_share(features, labels, 4))
    assert 0.9 < float(out["colour/probe_variance_share"]) < 1.0  # centres 3 apart, noise 0.1
    bad = FactReadout(WORDS, name="colour", probe_dim=5)
    with pytest.raises(DataFormatError, match="gt_box_probe"):
        bad.update(preds, targets)


def test_fact_readout_arguments_are_checked():
    with pytest.raises(MTAConfigError, match="words"):
        FactReadout(())
    with pytest.raises(MTAConfigError, match="probe_dim"):
        FactReadout(WORDS, probe_dim=-1)
    with pytest.raises(DataFormatError, match="gt_box_fact_target"):
        FactReadout(WORDS).update([{"gt_box_index": torch.arange(0), "gt_box_captions": []}], [{"captions": []}])


def test_detection_caption_agreement_by_hand():
    # GT: car, truck, construction_vehicle (indices 0, 1, 2); detections say car, construction_vehicle, truck
    preds = [{"matched_gt_index": torch.tensor([0, 1, 2, 1]), "matched_labels": torch.tensor([0, 2, 1, 2]),
              "matched_captions": ["A red car.", "A blue construction vehicle.", "A red truck.", "A bright thing."]}]
    targets = [{"labels": torch.tensor([0, 1, 2])}]
    metric = DetectionCaptionAgreement(classes=["truck", "construction_vehicle"])
    metric.update(preds, targets)
    got = {k: float(v) for k, v in metric.compute().items()}
    # the 4th caption names no class: not checkable; the 3 others follow their detection, which is wrong twice
    assert got["agreement/count"] == 3 and got["agreement/caption_follows_detector"] == 1.0
    assert got["agreement/detector_errors"] == 2 and got["agreement/on_detector_errors"] == 1.0
    assert got["agreement/caption_correct"] == pytest.approx(1 / 3)
    assert got["agreement/detector_correct"] == pytest.approx(1 / 3)
    assert got["agreement/subset_count"] == 2 and got["agreement/subset_caption_correct"] == 0.0
    with pytest.raises(DataFormatError, match="matched_labels"):
        metric.update([{"matched_gt_index": torch.tensor([0])}], targets)


def test_model_fact_readout_matches_a_hand_cross_entropy():
    from mta_plugin.reference import build_reference_stack

    captions = [f"A {c} parked car about {d} meters away." for c in WORDS for d in (3, 7)]
    torch.manual_seed(0)
    model = build_reference_stack("demo", caption_corpus=captions, num_queries=16, bev_h=8, bev_w=8,
                                  bev_token_stride=4, qformer_depth=2, llm_layers=1, adapter_layers=1)
    model.fact_words = WORDS
    model.probe_layer = 2
    model.eval()
    bev = torch.randn(1, 64, 8, 8)
    codes = torch.randn(len(captions), 10)
    sample = torch.zeros(len(captions), dtype=torch.long)
    with torch.no_grad():
        out = model._teacher_forced_nll(bev, codes, sample, captions)
        ids, mask, lengths = model.tokenize_captions(captions, torch.ones(len(captions), dtype=torch.bool))
        logits = model.caption_head(bev, codes, sample, ids, mask).logits
    colour_ids = [model.tokenizer(w, add_special_tokens=False)["input_ids"][0] for w in WORDS]
    prefix = model.caption_head.num_visual_tokens
    for r, caption in enumerate(captions):
        want = WORDS.index(caption.split()[1])
        pos = prefix + 1  # logits after `<s> a` predict the colour (token 2 of the caption: "a", colour, ...)
        assert out["fact_target"][r] == want
        assert out["fact_forced"][r] == int(logits[r, pos, colour_ids].argmax())
        hand = -torch.log_softmax(logits[r, pos].double(), -1)[colour_ids[want]]
        assert float(out["fact_nll"][r]) == pytest.approx(float(hand), rel=1e-5)
    assert out["probe_features"].shape == (len(captions), model.caption_head.box_proj.out_features)


@pytest.mark.parametrize("module", ["mta_plugin.metrics.readouts", "mta_plugin.metrics.functional.readouts",
                                    "mta_plugin.data.synthetic.paint", "mta_plugin.reference.visual_adapter",
                                    "mta_plugin.objectives.bla"])
def test_docstring_examples_run(module):
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module(module), optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0
