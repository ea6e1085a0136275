"""``ReferenceLitModule.mta_manipulation_checks``: MTA's val-split manipulation checks (BLA cosine, DCA top-1 against
its chance, prompt-attention entropy) with the trained heads, written into ``results.json`` by ``mta-train``. They are
the object-weighted means of what ``MTA.compute`` reports per batch, and reading them changes nothing of the model."""

from __future__ import annotations

import math

import torch

from mta_plugin.core import MTA
from mta_plugin.data import collate_caption_batch
from mta_plugin.reference.lit import ReferenceLitModule
from mta_plugin.reference.tokenizer import build_word_tokenizer
from tests.scale._scale_helpers import REFERENCE_TINY, ReferenceScenes, reference_mta_config

KEYS = {"mta/bla", "mta/bla_cosine", "mta/dca", "mta/dca_top1", "mta/dca_top1_chance", "mta/dca_attention_entropy"}


def _module(tmp_path, attach: bool = True):
    torch.manual_seed(0)
    scenes = ReferenceScenes([2, 2, 2, 1, 0, 2])
    build_word_tokenizer(scenes.captions(), save_dir=tmp_path / "tokenizer")
    module = ReferenceLitModule(stack=REFERENCE_TINY, tokenizer=str(tmp_path / "tokenizer"))
    if attach:
        MTA.attach(module, reference_mta_config(), probe=module.mta_probe_forward)
    loader = [collate_caption_batch([scenes[i] for i in idx]) for idx in ((0, 1), (2, 3), (4, 5))]
    return module, loader


def test_the_checks_are_the_object_weighted_means_of_each_batch_and_change_nothing(tmp_path):
    module, loader = _module(tmp_path)
    mta = module.mta_controller
    module.train()
    state = {k: v.clone() for k, v in module.state_dict().items()}
    rng, counters = torch.get_rng_state(), mta.stats.state_dict()
    checks = module.mta_manipulation_checks(loader)
    assert set(checks) == KEYS
    # nothing changed: weights and buffers (BatchNorm statistics included), the random stream, the counters, the mode
    assert all(torch.equal(state[k], v) for k, v in module.state_dict().items())
    assert torch.equal(torch.get_rng_state(), rng) and mta.stats.state_dict() == counters and module.training
    # by hand, batch by batch in eval mode
    module.eval()
    rows = []
    for batch in loader:
        with mta.step():
            t = module.stack.forward_train(batch).caption_targets
            out = mta.compute(captions=t["captions"], query_index=t["query_index"], caption_mask=t["caption_mask"],
                              valid=t["valid"])
        rows.append((out.num_objects, float(out.metrics["bla_cosine"]), float(out.metrics["dca_top1"]),
                     float(out.terms["bla"])))
    rows = [r for r in rows if r[0] > 0]
    total = sum(r[0] for r in rows)
    assert [r[0] for r in rows] == [4, 3, 2]  # the batch without objects counts for nothing
    assert math.isclose(checks["mta/bla_cosine"], sum(m * c for m, c, _, _ in rows) / total, rel_tol=1e-6)
    assert math.isclose(checks["mta/dca_top1"], sum(m * a for m, _, a, _ in rows) / total, rel_tol=1e-6)
    assert math.isclose(checks["mta/bla"], sum(m * b for m, _, _, b in rows) / total, rel_tol=1e-6)
    assert math.isclose(checks["mta/dca_top1_chance"], (1 / 4 * 4 + 1 / 3 * 3 + 1 / 2 * 2) / 9)  # chance 1/M per batch
    assert 0.0 <= checks["mta/dca_attention_entropy"] <= math.log(4) + 1e-6  # 4 prompts: ln 4 is uniform
    assert -1.0 <= checks["mta/bla_cosine"] <= 1.0


def test_without_mta_there_is_nothing_to_check(tmp_path):
    module, loader = _module(tmp_path, attach=False)
    assert module.mta_manipulation_checks(loader) == {}
