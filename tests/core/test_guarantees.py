"""Issue 9: guarantees that hold on any stack — exact baseline, misuse refused, heads really trained.

Each test here failed before the fix it guards (the issue's "Why" bullets):
the optimizer helper overrode AdamW's weight decay, a second attach with another config
returned the old controller, integer or empty caption masks trained DCA on garbage, a
decoy call of a tapped module was aligned silently, and an optimizer built before attach
left the heads untrained without a word.
"""

from __future__ import annotations

import copy
import csv
import warnings
from pathlib import Path

import lightning.pytorch as pl
import pytest
import torch
from lightning.pytorch.loggers import CSVLogger

from mta_plugin import MTA, MTACallback, MTAMixin
from mta_plugin.core import get_mta, optimizer_param_groups
from mta_plugin.errors import MTAConfigError, MTAError, MTAWarning, ShapeError, TapError
from mta_plugin.text import HashingTextEncoder
from tests.core._stacks import DictStack, make_step_inputs, mta_config

# ----------------------------------------------------------------------------- 1. exact baseline


class ToyData(torch.utils.data.Dataset):
    def __len__(self) -> int:
        return 6

    def __getitem__(self, i: int) -> int:
        return i


def _base_loss(stack: DictStack, step: int) -> torch.Tensor:
    x, qi, tokens, _, _ = make_step_inputs(seed=step % 3)
    out, cap = stack.forward_train(x, qi, tokens)
    logits = cap[0]
    lm = torch.nn.functional.cross_entropy(logits[:, :-1].reshape(-1, logits.shape[-1]), tokens.reshape(-1))
    return out["all_cls_scores"][-1].pow(2).mean() + lm


class ReadmeLit(MTAMixin, pl.LightningModule):
    """configure_optimizers is the README's line, nothing else."""

    def __init__(self, optimizer: str) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.stack = DictStack()
        self.optimizer_name = optimizer

    def forward(self, x):
        return self.stack(x)

    def training_step(self, batch, batch_idx):
        return _base_loss(self.stack, self.global_step) + self.mta_loss()

    def configure_optimizers(self):
        if self.optimizer_name == "adamw":
            return torch.optim.AdamW(self.mta_optimizer_param_groups(lr=1e-2), lr=1e-2)
        return torch.optim.SGD(self.mta_optimizer_param_groups(lr=1e-2), lr=1e-2, momentum=0.9)


def _plain_loop(optimizer: str, steps: int) -> DictStack:
    torch.manual_seed(0)
    stack = DictStack()
    if optimizer == "adamw":
        opt = torch.optim.AdamW(stack.parameters(), lr=1e-2)  # weight_decay: AdamW's own default, 0.01
    else:
        opt = torch.optim.SGD(stack.parameters(), lr=1e-2, momentum=0.9)
    for step in range(steps):
        opt.zero_grad()
        _base_loss(stack, step).backward()
        opt.step()
    return stack


def _trainer(tmp_path: Path, callbacks, steps: int, logger: bool = False) -> pl.Trainer:
    return pl.Trainer(default_root_dir=tmp_path, max_steps=steps, accelerator="cpu", devices=1,
                      logger=CSVLogger(tmp_path) if logger else False, enable_checkpointing=False,
                      enable_progress_bar=False, enable_model_summary=False, callbacks=callbacks,
                      log_every_n_steps=1, deterministic=True)


@pytest.mark.parametrize("optimizer", ["adamw", "sgd_momentum"])
def test_readme_optimizer_line_with_mta_off_is_bitwise_the_plain_loop(tmp_path, optimizer):
    steps = 4
    lit = ReadmeLit(optimizer)
    _trainer(tmp_path, [MTACallback({"enabled": False})], steps).fit(lit, torch.utils.data.DataLoader(ToyData()))
    plain = _plain_loop(optimizer, steps)
    for (key, value), (_, ref) in zip(lit.stack.state_dict().items(), plain.state_dict().items(), strict=True):
        assert torch.equal(value, ref), key


def test_param_groups_write_only_the_hyper_parameters_given():
    torch.manual_seed(0)
    model = DictStack()
    [group] = optimizer_param_groups(model, lr=0.1)
    assert sorted(group) == ["lr", "params"]  # no weight_decay=0.0 overriding the optimizer's default
    MTA.attach(model, mta_config(DictStack), text_encoder=HashingTextEncoder(12))
    opt = torch.optim.AdamW(optimizer_param_groups(model, lr=0.1), lr=0.1)
    assert [g["weight_decay"] for g in opt.param_groups] == [0.01, 0.01]
    assert {id(p) for p in opt.param_groups[1]["params"]} == {id(p) for p in get_mta(model).parameters()}
    given = optimizer_param_groups(model, lr=0.1, weight_decay=0.05)
    assert [g["weight_decay"] for g in given] == [0.05, 0.05]
    get_mta(model).remove()
    own = MTA.attach(model, mta_config(DictStack, lr=0.5, weight_decay=0.0), text_encoder=HashingTextEncoder(12))
    heads = optimizer_param_groups(model, lr=0.1)[1]
    assert (heads["lr"], heads["weight_decay"], heads["name"]) == (0.5, 0.0, "mta") and own.attached


# ----------------------------------------------------------------------------- 3. attach idempotent only if equal


def test_second_attach_with_another_config_is_refused_naming_the_keys():
    torch.manual_seed(0)
    model = DictStack()
    mta = MTA.attach(model, mta_config(DictStack, layer=1), text_encoder=HashingTextEncoder(12))
    with pytest.raises(MTAConfigError, match=r"`bla.layer`.*remove\(\)") as err:
        MTA.attach(model, mta_config(DictStack, layer=2))
    assert "`dca." not in str(err.value)
    with pytest.raises(MTAConfigError, match=r"`bla.layer`, `dca.weight`"):
        MTA.attach(model, mta_config(DictStack, layer=2, dca__weight=0.5))
    with pytest.raises(MTAConfigError, match="text_encoder"):
        MTA.attach(model, mta_config(DictStack, layer=1), text_encoder=HashingTextEncoder(10))
    assert MTA.attach(model, mta_config(DictStack, layer=1), text_encoder=HashingTextEncoder(12)) is mta  # same id
    assert model.caption_head.visual_blocks[0] is mta.taps["bla"].module  # still the old taps, untouched
    # the same config written another way is equal: the same controller comes back
    same = mta_config(DictStack, layer=1)
    same["bla"]["tap"] = "caption_head.visual_blocks.{layer_index}|[:, 0]"
    mta.detach()
    assert MTA.attach(model, same) is mta and mta.attached
    mta.remove()
    again = MTA.attach(model, mta_config(DictStack, layer=2), text_encoder=HashingTextEncoder(12))
    assert again is not mta and again.taps["bla"].module is model.caption_head.visual_blocks[1]


def test_callback_refuses_a_model_attached_with_another_config(tmp_path):
    lit = ReadmeLit("adamw")
    prefixed = _prefixed(mta_config(DictStack, layer=1))
    MTA.attach(lit, prefixed, text_encoder=HashingTextEncoder(12))
    other = _prefixed(mta_config(DictStack, layer=3))
    with pytest.raises(MTAConfigError, match="`bla.layer`"):
        _trainer(tmp_path, [MTACallback(other, text_encoder=HashingTextEncoder(12))], 1).fit(
            lit, torch.utils.data.DataLoader(ToyData())
        )


def _prefixed(cfg: dict) -> dict:
    for section in ("bla", "dca"):
        for key in ("tap", "cls_tap", "box_tap", "caption_tap"):
            value = cfg[section].get(key)
            if isinstance(value, str):
                cfg[section][key] = "stack." + value
            elif isinstance(value, dict):
                cfg[section][key] = {**value, "module": "stack." + value["module"]}
    return cfg


# ----------------------------------------------------------------------------- 4. caption_mask checked


def _attached(**overrides):
    torch.manual_seed(0)
    model = DictStack()
    return model, MTA.attach(model, mta_config(DictStack, **overrides), text_encoder=HashingTextEncoder(12))


def _compute(model, mta, mask=None, valid=None, seed=0):
    x, qi, tokens, default_mask, captions = make_step_inputs(seed=seed)
    with mta.step():
        model.forward_train(x, qi, tokens)
        return mta.compute(captions=captions, query_index=qi,
                           caption_mask=default_mask if mask is None else mask, valid=valid)


def test_integer_token_ids_as_caption_mask_are_refused():
    model, mta = _attached()
    tokens, mask = make_step_inputs()[2], make_step_inputs()[3]
    ids = torch.cat([tokens, torch.zeros(4, 1, dtype=torch.long)], dim=1)  # token ids, the mask's shape
    with pytest.raises(MTAError, match=r"`caption_mask` to be a bool tensor.*torch.int64.*HINT"):
        _compute(model, mta, mask=ids)
    with pytest.raises(MTAError, match="torch.float32"):
        _compute(model, mta, mask=mask.float())
    with pytest.raises(ShapeError, match=r"`caption_mask` to have shape \[4, 6\]"):
        _compute(model, mta, mask=mask[:, :-1])


def test_rows_with_an_empty_caption_mask_are_left_out_of_dca_and_counted():
    model, mta = _attached(bla={"enabled": False})
    mask = make_step_inputs()[3].clone()
    mask[1] = False
    with pytest.warns(MTAWarning, match="all-False `caption_mask`"):
        out = _compute(model, mta, mask=mask)
    # independent reference: the same step with row 1 marked invalid (so DCA never sees it)
    ref = _compute(model, mta, valid=torch.tensor([True, False, True, True]))
    assert out.dca_empty_rows == 1 and not out.dca_skipped and mta.stats.dca_empty_rows == 1
    assert torch.equal(out.dca, ref.dca)
    # padded rows (valid=False) with an empty mask are not counted: they are not captioned objects
    _compute(model, mta, mask=mask, valid=torch.tensor([True, False, True, True]))
    assert mta.stats.dca_empty_rows == 1


def test_a_step_whose_rows_are_all_empty_skips_dca_and_counts_it():
    model, mta = _attached()
    empty = torch.zeros(4, 6, dtype=torch.bool)
    with pytest.warns(MTAWarning):
        out = _compute(model, mta, mask=empty)
    assert out.dca_skipped and out.dca.item() == 0.0 and out.num_objects == 4 and out.bla.item() > 0
    assert mta.stats.dca_skipped_steps == 1 and mta.stats.dca_empty_rows == 4
    out.loss.backward()  # still connected to every head parameter (no DDP unused-parameter error)
    assert all(p.grad is not None for p in mta.heads.dca.parameters())


class EmptyRowLit(ReadmeLit):
    def __init__(self) -> None:
        super().__init__("adamw")

    def training_step(self, batch, batch_idx):
        x, qi, tokens, mask, captions = make_step_inputs()
        mask = mask.clone()
        mask[0] = False
        self.stack.forward_train(x, qi, tokens)
        return self.mta_loss(captions=captions, query_index=qi, caption_mask=mask)


def test_empty_caption_rows_are_logged_with_the_other_diagnostics(tmp_path):
    trainer = _trainer(tmp_path, [MTACallback(_prefixed(mta_config(DictStack)), text_encoder=HashingTextEncoder(12))],
                       steps=2, logger=True)
    with pytest.warns(MTAWarning, match="all-False"):
        trainer.fit(EmptyRowLit(), torch.utils.data.DataLoader(ToyData()))
    with open(Path(trainer.logger.log_dir) / "metrics.csv") as f:
        rows = [r for r in csv.DictReader(f) if r.get("train/mta/dca_empty_rows_step")]
    assert [float(r["train/mta/dca_empty_rows_step"]) for r in rows] == [1.0, 1.0]
    assert {float(r["train/mta/dca_skipped_steps_step"]) for r in rows} == {0.0}


# ----------------------------------------------------------------------------- 5. tapped module called twice


def test_a_second_call_of_a_tapped_module_is_refused_naming_module_and_count():
    model, mta = _attached(layer=2)
    x, qi, tokens, mask, captions = make_step_inputs()
    with mta.step():
        model.caption_head.visual_blocks[1](torch.randn(4, 3, DictStack.dim))  # a decoy of the same shape
        model.forward_train(x, qi, tokens)
        with pytest.raises(TapError, match=r"`caption_head.visual_blocks.1` \(tap `bla`\).*ran 2 times.*call: last"):
            mta.compute(captions=captions, query_index=qi, caption_mask=mask)


@pytest.mark.parametrize(("call", "want_decoy"), [("first", True), (0, True), ("last", False), (1, False),
                                                 (-1, False), (-2, True)])
def test_call_policy_picks_the_named_call(call, want_decoy):
    cfg = mta_config(DictStack, layer=2)
    cfg["bla"]["tap"] = {**cfg["bla"]["tap"], "call": call}
    torch.manual_seed(0)
    model = DictStack()
    mta = MTA.attach(model, cfg, text_encoder=HashingTextEncoder(12))
    x, qi, tokens, mask, captions = make_step_inputs()
    with mta.step():
        decoy = model.caption_head.visual_blocks[1](torch.randn(4, 3, DictStack.dim))[:, 0]
        model.forward_train(x, qi, tokens)
        got = mta.taps["bla"].get()
        assert torch.equal(got, decoy) == want_decoy
        mta.compute(captions=captions, query_index=qi, caption_mask=mask)


def test_call_policy_errors():
    cfg = mta_config(DictStack, layer=2)
    cfg["bla"]["tap"] = {**cfg["bla"]["tap"], "call": "second"}
    with pytest.raises(TapError, match="'first', 'last', 'all' or an int"):
        MTA.attach(DictStack(), cfg, text_encoder=HashingTextEncoder(12))
    cfg["bla"]["tap"]["call"] = 3
    model = DictStack()
    mta = MTA.attach(model, cfg, text_encoder=HashingTextEncoder(12))
    x, qi, tokens, mask, captions = make_step_inputs()
    with mta.step():
        model.forward_train(x, qi, tokens)
        with pytest.raises(TapError, match=r"at least 4 times.*ran 1 times"):
            mta.compute(captions=captions, query_index=qi, caption_mask=mask)
    string = mta_config(DictStack)
    string["dca"]["cls_tap"] = "det_head|['all_cls_scores'][-1]|last"
    assert MTA.attach(DictStack(), string, text_encoder=HashingTextEncoder(12)).taps["dca_cls"].spec.call == "last"


# ----------------------------------------------------------------------------- 6. heads not optimized


def _plain_training(model, mta, opt, steps: int = 3) -> None:
    for step in range(steps):
        x, qi, tokens, mask, captions = make_step_inputs(seed=step)
        with mta.step():
            out, cap = model.forward_train(x, qi, tokens)
            loss = out["all_cls_scores"].pow(2).mean() + cap[0].mean()
            loss = loss + mta.compute(captions=captions, query_index=qi, caption_mask=mask).loss
        opt.zero_grad()
        loss.backward()
        opt.step()


def test_optimizer_built_before_attach_warns_by_the_second_step():
    torch.manual_seed(0)
    model = DictStack()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)  # before attach: the heads do not exist yet
    mta = MTA.attach(model, mta_config(DictStack), text_encoder=HashingTextEncoder(12))
    with pytest.warns(MTAWarning, match=r"none of the \d+ MTA head parameters.*add_param_group") as record:
        _plain_training(model, mta, opt, steps=2)
    assert sum("MTA head parameters" in str(w.message) for w in record) == 1


@pytest.mark.parametrize("how", ["after_attach", "fused", "add_param_group", "accumulate"])
def test_optimizer_that_trains_the_heads_gives_no_warning(how):
    torch.manual_seed(0)
    model = DictStack()
    early = torch.optim.AdamW(model.parameters(), lr=1e-2)
    mta = MTA.attach(model, mta_config(DictStack), text_encoder=HashingTextEncoder(12))
    if how == "after_attach":
        opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    elif how == "fused":  # fused kernels do not bump version counters: the step hook sees them
        opt = torch.optim.AdamW(model.parameters(), lr=1e-2, fused=True)
    elif how == "add_param_group":
        early.add_param_group({"params": list(mta.parameters())})
        opt = early
    else:
        opt = torch.optim.SGD(model.parameters(), lr=1e-2)
    with warnings.catch_warnings():
        warnings.simplefilter("error", MTAWarning)
        if how == "accumulate":  # steps without an optimizer step decide nothing
            for seed in range(3):
                x, qi, tokens, mask, captions = make_step_inputs(seed=seed)
                with mta.step():
                    model.forward_train(x, qi, tokens)
                    mta.compute(captions=captions, query_index=qi, caption_mask=mask).loss.backward()
        _plain_training(model, mta, opt)
    before = copy.deepcopy(list(mta.parameters()))
    _plain_training(model, mta, opt, steps=1)
    assert any(not torch.equal(a, b) for a, b in zip(before, mta.parameters()))


def test_plain_loop_recipe_builds_the_optimizer_after_attach_and_trains_the_heads(capsys):
    import runpy

    recipe = Path(__file__).parents[2] / "examples" / "recipes" / "plain_pytorch_loop.py"
    with warnings.catch_warnings():
        warnings.simplefilter("error", MTAWarning)
        runpy.run_path(str(recipe), run_name="__main__")
    assert "heads trained: 416 parameters" in capsys.readouterr().out


def test_fallback_captions_are_left_out_of_bla_and_dca_and_counted():
    """TOD3Cap's "The object is ignored" is no caption: by default its rows are excluded like `valid=False` rows."""
    from mta_plugin.config import MTAConfig

    assert MTAConfig().exclude_captions == ["The object is ignored"]
    captions = ["a red car parked", "The object is ignored", "a bus turning left", " the object is ignored. "]
    losses = {}
    for how in ("default", "valid"):
        torch.manual_seed(0)
        model = DictStack()
        mta = MTA.attach(model, mta_config(DictStack), text_encoder=HashingTextEncoder(dim=12))
        x, qi, tokens, mask, _ = make_step_inputs(m=4)
        valid = None if how == "default" else torch.tensor([True, False, True, False])
        if how == "valid":
            mta.config.exclude_captions = []
        with mta.step():
            model.forward_train(x, qi, tokens)
            out = mta.compute(captions=captions, query_index=qi, caption_mask=mask, valid=valid)
        losses[how] = (out.bla.item(), out.dca.item(), out.num_objects, out.excluded_captions)
        if how == "default":
            assert mta.stats.excluded_captions == 2
    assert losses["default"][:3] == pytest.approx(losses["valid"][:3], rel=1e-6)
    assert losses["default"][3] == 2 and losses["valid"][3] == 0
    with pytest.raises(MTAConfigError, match="exclude_captions"):
        MTAConfig.from_dict({**mta_config(DictStack), "exclude_captions": "The object is ignored"})
