"""docs/guide_mmengine.md as written: its config file, targets function and export script run on a detector
whose language model is not a Hugging Face model, through mmengine's real Config and Runner."""

from __future__ import annotations

import contextlib
import inspect
import re
import sys
import types
import warnings
from pathlib import Path

import pytest
import torch

pytest.importorskip("mmengine", reason="mmengine is not installed (pip install 'mta-plugin[mmengine]')")

from mmengine.config import Config  # noqa: E402
from mmengine.model import BaseModel  # noqa: E402
from mmengine.registry import DATASETS, MODELS  # noqa: E402
from mmengine.runner import Runner  # noqa: E402
from torch import nn  # noqa: E402
from torch.nn import functional as F  # noqa: E402

from mta_plugin.errors import MTAWarning  # noqa: E402

GUIDE = Path(__file__).resolve().parents[2] / "docs" / "guide_mmengine.md"
IN, QUERIES, CLASSES, BOX, WIDTH, VOCAB, LAYERS, OBJECTS, TOKENS = 6, 8, 10, 10, 64, 1000, 2, 2, 4
CAPTIONS = ("a parked car", "a walking pedestrian", "a traffic cone", "a moving bus")


def _block(first_line: str) -> str:
    """The guide's ```python block that starts with ``first_line``."""
    blocks = re.findall(r"```python\n(.*?)```", GUIDE.read_text(), flags=re.DOTALL)
    found = [b for b in blocks if b.startswith(first_line)]
    assert len(found) == 1, f"expected one block starting with {first_line!r}"
    return found[0]


# ------------------------------------------------------------------------- the guide's `MyDetector`, in small
class DetHead(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.layers = nn.ModuleList(nn.Linear(WIDTH, WIDTH) for _ in range(LAYERS))
        self.cls_branches = nn.ModuleList(nn.Linear(WIDTH, CLASSES) for _ in range(LAYERS))
        self.reg_branches = nn.ModuleList(nn.Linear(WIDTH, BOX) for _ in range(LAYERS))

    def forward(self, feats: torch.Tensor) -> dict[str, torch.Tensor]:
        cls, box = [], []
        for layer, cls_branch, reg_branch in zip(self.layers, self.cls_branches, self.reg_branches):
            feats = feats + torch.tanh(layer(feats))
            cls.append(cls_branch(feats))
            box.append(reg_branch(feats))
        return {"all_cls_scores": torch.stack(cls), "all_bbox_preds": torch.stack(box)}


class Block(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.norm, self.mlp = nn.LayerNorm(WIDTH), nn.Sequential(nn.Linear(WIDTH, WIDTH), nn.GELU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.mlp(self.norm(x))


class PlainLM(nn.Module):
    """Not a Hugging Face model: no get_output_embeddings(), just an embedding, a mixer and `output`."""

    def __init__(self) -> None:
        super().__init__()
        self.embed = nn.Embedding(VOCAB, WIDTH)
        self.mix = nn.Linear(WIDTH, WIDTH)
        self.output = nn.Linear(WIDTH, VOCAB, bias=False)

    def forward(self, prefix: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        h = torch.cat([prefix, self.embed(tokens)], dim=1)
        h = torch.cumsum(torch.tanh(self.mix(h)), dim=1) / torch.arange(1, h.shape[1] + 1)[None, :, None]
        return self.output(h)  # [M, 1 + T, V]: position t predicts token t (the prefix predicts the first)


class CaptionHead(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.box_token = nn.Linear(BOX, WIDTH)
        self.visual_blocks = nn.ModuleList(Block() for _ in range(2))
        self.llm = PlainLM()

    def forward(self, boxes: torch.Tensor, feats: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        x = torch.stack([self.box_token(boxes), feats], dim=1)  # [M, 2, W]: the object token first
        for block in self.visual_blocks:
            x = block(x)
        return self.llm(x[:, :1], tokens)


@MODELS.register_module(name="MyDetector", force=True)
class MyDetector(BaseModel):
    def __init__(self, data_preprocessor=None, init_cfg=None) -> None:
        super().__init__(data_preprocessor=data_preprocessor, init_cfg=init_cfg)
        self.backbone = nn.Linear(IN, WIDTH)
        self.pts_bbox_head = DetHead()
        self.caption_head = CaptionHead()

    def forward(self, inputs, data_samples=None, mode="tensor"):
        feats = torch.tanh(self.backbone(inputs))
        outs = self.pts_bbox_head(feats)
        if mode == "tensor":
            return outs["all_cls_scores"][-1], outs["all_bbox_preds"][-1]
        if mode == "predict":
            return [{"scores": c.sigmoid(), "boxes": b} for c, b in zip(outs["all_cls_scores"][-1],
                                                                      outs["all_bbox_preds"][-1])]
        return self.loss(feats, outs, data_samples)

    def loss(self, feats, outs, data_samples):
        cls, box = outs["all_cls_scores"][-1], outs["all_bbox_preds"][-1]
        labels, boxes = data_samples["labels"], data_samples["boxes"]  # [B, OBJECTS], [B, OBJECTS, BOX]
        cost = torch.cdist(box.detach(), boxes)  # the "assigner": each GT object to its nearest free query
        sample_of_row, query_of_row = [], []
        for b in range(len(cost)):
            taken: set[int] = set()
            for g in range(OBJECTS):
                q = next(int(i) for i in cost[b, :, g].argsort() if int(i) not in taken)
                taken.add(q)
                sample_of_row.append(b)
                query_of_row.append(q)
        sample_of_row, query_of_row = torch.tensor(sample_of_row), torch.tensor(query_of_row)
        loss_det = F.cross_entropy(cls[sample_of_row, query_of_row], labels.reshape(-1)) + F.l1_loss(
            box[sample_of_row, query_of_row], boxes.reshape(-1, BOX))
        tokens = data_samples["tokens"].reshape(-1, TOKENS)
        logits = self.caption_head(box[sample_of_row, query_of_row], feats[sample_of_row, query_of_row], tokens)
        lm_labels_of_row = torch.cat([torch.full((len(tokens), 1), -100), tokens], dim=1)  # HF style, unshifted
        loss_cap = F.cross_entropy(logits[:, :-1].reshape(-1, VOCAB), lm_labels_of_row[:, 1:].reshape(-1))
        caption_of_row = [CAPTIONS[i] for i in data_samples["caption_ids"].reshape(-1).tolist()]
        self.mta_rows = {"query_index": torch.stack([sample_of_row, query_of_row], dim=1),
                         "captions": caption_of_row, "labels": lm_labels_of_row}
        return {"loss_det": loss_det, "loss_cap": loss_cap}


@DATASETS.register_module(name="MyGuideDataset", force=True)
class MyGuideDataset(torch.utils.data.Dataset):
    def __init__(self, size: int = 4) -> None:
        g = torch.Generator().manual_seed(7)
        self.items = []
        for _ in range(size):
            ids = torch.randint(0, len(CAPTIONS), (OBJECTS,), generator=g)
            self.items.append({"inputs": torch.randn(QUERIES, IN, generator=g), "data_samples": {
                "labels": ids % CLASSES, "boxes": torch.randn(OBJECTS, BOX, generator=g), "caption_ids": ids,
                "tokens": (ids[:, None] * 7 + torch.arange(TOKENS) + 3) % VOCAB}})
        self.metainfo = {"name": "guide"}

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict:
        return self.items[index]


RUNNER = """
work_dir = {work_dir!r}
train_dataloader = dict(dataset=dict(type="MyGuideDataset"), sampler=dict(type="DefaultSampler", shuffle=False),
                        batch_size=2, num_workers=0, collate_fn=dict(type="default_collate"))
train_cfg = dict(by_epoch=False, max_iters=2)
default_hooks = dict(logger=dict(type="LoggerHook", interval=1),
                     checkpoint=dict(type="CheckpointHook", interval=2, by_epoch=False))
randomness = dict(seed=0)
log_level = "WARNING"
"""


@pytest.fixture(scope="module")
def guide_targets_module():
    """``my_project.mta_targets`` is the guide's targets block, importable as the config names it."""
    package = types.ModuleType("my_project")
    package.__path__ = []
    module = types.ModuleType("my_project.mta_targets")
    exec(compile(_block("# my_project/mta_targets.py"), "my_project/mta_targets.py", "exec"), module.__dict__)
    package.mta_targets = module
    saved = {name: sys.modules.get(name) for name in ("my_project", "my_project.mta_targets")}
    sys.modules.update({"my_project": package, "my_project.mta_targets": module})
    yield module
    for name, old in saved.items():
        if old is None:
            sys.modules.pop(name, None)
        else:
            sys.modules[name] = old


@pytest.fixture(scope="module")
def trained(tmp_path_factory, guide_targets_module):
    folder = tmp_path_factory.mktemp("guide")
    config_file = folder / "mta_detector.py"
    config_file.write_text(_block("# my_project/configs/mta_detector.py") + RUNNER.format(work_dir=str(folder)))
    cfg = Config.fromfile(str(config_file))  # runs custom_imports, as mmengine's tools/train.py does
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        runner = Runner.from_cfg(cfg)
        runner.train()
    return folder, runner, [w for w in caught if issubclass(w.category, MTAWarning)]


def test_the_guide_config_trains_and_logs_what_the_guide_says(trained):
    folder, runner, mta_warnings = trained
    assert mta_warnings == []  # in particular no low_rank fallback: output_embedding names the LM's weight
    scalars = {k: float(v.current()) for k, v in runner.message_hub.log_scalars.items()}
    for key in ("loss_mta_bla", "loss_mta_dca", "mta_bla", "mta_dca", "mta_bla_cosine", "mta_dca_top1",
                "mta_num_objects", "grad_norm", "mta_grad_norm"):
        assert f"train/{key}" in scalars, sorted(scalars)
    assert scalars["train/loss_mta_dca"] == pytest.approx(0.01 * scalars["train/mta_dca"], rel=1e-5)  # λ2
    assert scalars["train/loss_mta_bla"] == pytest.approx(scalars["train/mta_bla"], rel=1e-5)  # λ1 = 1
    assert runner.model.mta.taps["bla"].spec.module == "caption_head.visual_blocks.1"  # layer=2 → index 1
    assert {p.name for p in folder.glob("bare_*.pth")} == {"bare_iter_2.pth", "bare_final.pth"}
    assert "mta_rng_state" in torch.load(folder / "iter_2.pth", weights_only=False)


def test_the_guide_export_script_runs_as_written(trained, monkeypatch):
    folder, runner, _ = trained
    monkeypatch.chdir(folder)
    assert isinstance(runner.model.bare(), contextlib.AbstractContextManager)  # not the model itself
    namespace = {"runner": runner}
    exec(compile(_block("# export.py"), "export.py", "exec"), namespace)
    deployed = namespace["deployed"]
    expected = {k: v for k, v in runner.model.model.state_dict().items() if not k.startswith("mta.")}
    assert deployed.state_dict().keys() == expected.keys()
    assert all(torch.equal(deployed.state_dict()[k], v) for k, v in expected.items())
    assert hasattr(runner.model.model, "mta")  # the heads are back after the `with` block


def test_the_loss_lines_the_guide_shows_are_the_detectors():
    shown = [line.strip() for line in _block("# in MyDetector.loss()").splitlines()[1:] if line.strip()]
    source = " ".join(line.strip() for line in inspect.getsource(MyDetector.loss).splitlines())
    assert " ".join(shown) in source


def test_without_output_embedding_a_plain_lm_falls_back_to_low_rank_with_a_warning(guide_targets_module, tmp_path):
    config_file = tmp_path / "cfg.py"
    config_file.write_text(_block("# my_project/configs/mta_detector.py"))
    cfg = Config.fromfile(str(config_file))
    cfg.model.mta.dca.pop("output_embedding")
    with pytest.warns(MTAWarning, match="low_rank"):
        MODELS.build(cfg.model)
