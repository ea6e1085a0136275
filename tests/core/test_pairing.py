"""Each object is aligned with its own target: MTA's BLA and DCA terms against the heads on hand-selected rows.

The step has ``query_index`` out of batch order, a row dropped by ``valid``, a row dropped as an excluded
caption, a row whose empty caption mask drops it from DCA only, and captions shuffled against the batch
order. The test's own forward hooks capture the tapped modules' outputs; ``_pairing.paired_inputs`` selects the
rows by hand and the heads are applied to them. MTA's terms must equal these in value and in their gradient
into every tapped output (row by row). Each test also checks, on the same tensors, that swapping the targets of
any two objects moves that gradient far beyond the tolerance: an MTA that aligns an object with another
object's target fails here. Only public API is used (``MTA.attach`` / ``step`` / ``compute``,
``MTAMixin.mta_loss`` with ``MTACallback``, ``MTAModel.forward``), so the tests hold across refactors of the
controller.
"""

from __future__ import annotations

import lightning.pytorch as pl
import pytest
import torch
from torch.utils.data import DataLoader, Dataset

from mta_plugin import MTA, MTACallback, MTAMixin
from tests.core._pairing import (
    BLA_WEIGHT,
    DCA_WEIGHT,
    EXCLUDED,
    PairStack,
    assert_pairing_is_visible,
    assert_same,
    bla_rows,
    captured,
    dca_rows,
    expected_terms,
    make_step,
    mta_config,
    paired_inputs,
    randomise_heads,
    relative_distance,
    text_encoder,
)

pytestmark = pytest.mark.filterwarnings("ignore:.*all-False `caption_mask` row")


def _plain(cls_activation: str = "none", randomise: bool = True) -> tuple[PairStack, MTA]:
    torch.manual_seed(0)
    model = PairStack()
    mta = MTA.attach(model, mta_config(cls_activation=cls_activation), text_encoder=text_encoder())
    if randomise:
        randomise_heads(model.mta)
    return model, mta


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("text_embeddings", [False, True], ids=["captions", "text_embeddings"])
def test_plain_loop_aligns_each_object_with_its_own_target(seed, text_embeddings):
    model, mta = _plain()
    step = make_step(seed)
    kwargs = step.compute_kwargs(text_embeddings)
    if text_embeddings:  # no captions, so nothing is excluded by its text: drop that row with `valid` instead
        kwargs["valid"] = step.valid & torch.tensor([c != EXCLUDED for c in step.captions])
    with captured(model) as capture, mta.step():
        model.forward_train(step.x, step.query_index, step.tokens)
        out = mta.compute(**kwargs)
    inputs = paired_inputs(capture, step)
    assert_pairing_is_visible(model.mta, inputs, capture)
    bla, dca = expected_terms(model.mta, inputs)
    assert_same(out.bla, bla, capture)
    assert_same(out.dca, dca, capture)
    assert_same(out.loss, BLA_WEIGHT * bla + DCA_WEIGHT * dca, capture)
    assert out.num_objects == len(bla_rows(step)) == 4 and len(dca_rows(step)) == 3
    assert out.excluded_captions == (0 if text_embeddings else 1) and out.dca_empty_rows == 1


@pytest.mark.parametrize("cls_activation", ["sigmoid", "softmax"])
def test_dca_cls_activation_is_applied_to_the_class_scores(cls_activation):
    """``mta.dca.cls_activation`` reaches the head: the DCA term is the plain head's on activated scores."""
    model, mta = _plain(cls_activation)
    step = make_step(2)
    with captured(model) as capture, mta.step():
        model.forward_train(step.x, step.query_index, step.tokens)
        out = mta.compute(**step.compute_kwargs())
    assert_same(out.dca, expected_terms(model.mta, paired_inputs(capture, step, cls_activation))[1], capture)
    raw = expected_terms(model.mta, paired_inputs(capture, step, "none"))[1]
    assert relative_distance(raw, out.dca, capture) > 1e-2  # the activation matters for this step


def test_at_init_bla_cannot_tell_a_pairing():
    """Why the tests redraw the heads: BLA's zero last layer gives L_BLA = mean ||T||² and no gradient at init."""
    model, mta = _plain(randomise=False)
    step = make_step(0)
    with captured(model) as capture, mta.step():
        model.forward_train(step.x, step.query_index, step.tokens)
        out = mta.compute(**step.compute_kwargs())
    inputs = paired_inputs(capture, step)
    assert float(out.bla) == pytest.approx(float(inputs.targets.pow(2).sum(-1).mean()), abs=1e-6)
    with pytest.raises(AssertionError):
        assert_pairing_is_visible(model.mta, inputs, capture)


# ---------------------------------------------------------------------------------------------- Lightning
class Samples(Dataset):
    """Sample ids; each batch's step (queries, captioned objects in shuffled rows) is drawn from them."""

    def __len__(self) -> int:
        return 6

    def __getitem__(self, index: int) -> int:
        return index


class LitPair(MTAMixin, pl.LightningModule):
    """The README's three changes on PairStack; every step checks MTA's loss against the hand-computed one."""

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.stack = PairStack()
        self.checked = 0

    def forward(self, x: torch.Tensor):
        return self.stack(x)

    def on_train_start(self) -> None:
        randomise_heads(self.mta)

    def training_step(self, batch: torch.Tensor, batch_idx: int) -> torch.Tensor:
        step = make_step(100 + int(batch.sum()), batch=len(batch))
        with captured(self.stack) as capture:
            cls, box, logits = self.stack.forward_train(step.x, step.query_index, step.tokens)
        got = self.mta_loss(**step.compute_kwargs(), batch_size=len(batch))
        inputs = paired_inputs(capture, step)
        assert_pairing_is_visible(self.mta, inputs, capture)
        bla, dca = expected_terms(self.mta, inputs)
        assert_same(got, BLA_WEIGHT * bla + DCA_WEIGHT * dca, capture)
        self.checked += 1
        return self.stack.task_loss(cls, box, logits, step.tokens) + got

    def configure_optimizers(self):
        return torch.optim.AdamW(self.parameters(), lr=1e-2)


def test_lightning_mixin_aligns_each_object_with_its_own_target(tmp_path):
    model = LitPair()
    trainer = pl.Trainer(max_steps=3, accelerator="cpu", logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, default_root_dir=tmp_path,
                         callbacks=[MTACallback(mta_config("stack."), text_encoder=text_encoder())])
    trainer.fit(model, DataLoader(Samples(), batch_size=2, shuffle=True))
    assert model.checked == 3


# ---------------------------------------------------------------------------------------------- mmengine
def _mmengine_targets(model, inputs, data_samples, losses) -> dict:
    """The `targets` contract of MTAModel: MTA.compute's arguments for this step."""
    return data_samples["step"].compute_kwargs()


def test_mmengine_wrapper_aligns_each_object_with_its_own_target():
    pytest.importorskip("mmengine", reason="mmengine is not installed (pip install 'mta-plugin[mmengine]')")
    from mta_plugin.integrations.mmengine import MTAModel

    class MMPairStack(PairStack):
        def forward(self, inputs, data_samples=None, mode="tensor"):  # mmengine's calling convention
            if mode != "loss":
                return super().forward(inputs)
            step = data_samples["step"]
            cls, box, logits = self.forward_train(inputs, step.query_index, step.tokens)
            return {"loss_task": self.task_loss(cls, box, logits, step.tokens)}

    torch.manual_seed(0)
    user = MMPairStack()
    wrapper = MTAModel(model=user, mta=mta_config(), targets=_mmengine_targets, text_encoder=text_encoder())
    randomise_heads(user.mta)
    for seed in (3, 4):
        step = make_step(seed)
        with captured(user) as capture:
            losses = wrapper(step.x, {"step": step}, mode="loss")
        inputs = paired_inputs(capture, step)
        assert_pairing_is_visible(user.mta, inputs, capture)
        bla, dca = expected_terms(user.mta, inputs)
        assert_same(losses["loss_mta_bla"], BLA_WEIGHT * bla, capture)
        assert_same(losses["loss_mta_dca"], DCA_WEIGHT * dca, capture)
        torch.testing.assert_close(losses["mta_bla"], bla.detach(), rtol=1e-5, atol=1e-6)
        assert float(losses["mta_num_objects"]) == len(bla_rows(step))
