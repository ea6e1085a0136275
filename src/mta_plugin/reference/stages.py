"""Cached preparation stages of a run: a caption-pretrained LM (stage 0) and a detector (stage 1).

The paper trains MTA on a captioner whose LLM is pretrained and frozen (LLaMA-Adapter) and on a
detector that TOD3Cap first trains alone. ``experiment=paper_regime`` reproduces that shape on the
synthetic data with two stages that every arm of a comparison shares:

* **stage 0** (``stages.caption_lm``): the reference stack's in-code Llama trained as a plain
  language model on the training split's captions (no scene, no visual prefix), saved as a
  ``save_pretrained`` folder with its word-level tokenizer. The run then loads it through
  ``model.stack.llm_path``, so the LLM is frozen and only LLaMA-Adapter's prompts and gates (and the
  visual side) train, as with a real Llama checkpoint.
* **stage 1** (``stages.detector``): an ``mta-train`` run of the same stack with MTA off and the LM
  loss weight 0 (the detector alone); the run then starts from its ``last.ckpt`` through
  ``model.init_from`` / ``model.init_from_modules``.

Each stage lives in ``<stages.cache_dir>/<name>-<key>``, ``key`` being a hash of everything that
determines it (the caption corpus or the data, model and optimizer config, the stage's own settings
and seed). A folder is complete when its ``stage.json`` exists; it is built once under an exclusive
file lock, so parallel sweep processes wait for the first one and then reuse it. The arm's own
``seed`` never enters a stage: all arms start from the same stage-0 LM and stage-1 detector.
"""

from __future__ import annotations

import contextlib
import copy
import fcntl
import hashlib
import json
import logging
import math
import os
import shutil
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf, open_dict

from mta_plugin._fileio import atomic_write_json, make_dirs, staging_dir
from mta_plugin.errors import MTAConfigError

log = logging.getLogger("mta_plugin")

STAGE_FILE = "stage.json"
"""Written last into a stage folder: its presence marks the stage complete."""

CAPTION_LM_DEFAULTS: dict[str, Any] = {
    "enabled": True,
    "steps": 1500,
    "batch_size": 64,
    "lr": 3.0e-3,
    "weight_decay": 0.01,
    "warmup_steps": 50,
    "seed": 0,
}
"""``stages.caption_lm`` settings and their defaults."""

STAGE_LOG_EVERY_N_STEPS = 5
"""Stage 1 logs every 5 steps whatever the run's ``trainer.log_every_n_steps``."""

DETECTOR_DEFAULTS: dict[str, Any] = {
    "enabled": True,
    "epochs": 5,
    "seed": 0,
    "modules": ["stack.img_backbone", "stack.pts_bbox_head"],
}
"""``stages.detector`` settings and their defaults (``modules``: what the run loads from it)."""


def _settings(node: Any, defaults: Mapping[str, Any], key: str) -> dict[str, Any] | None:
    if node is None:
        return None
    plain = OmegaConf.to_container(node, resolve=True) if isinstance(node, DictConfig) else dict(node)
    unknown = sorted(set(plain) - set(defaults))
    if unknown:
        raise MTAConfigError(
            f"Expected `{key}` to hold only {sorted(defaults)}, got unknown {unknown}"
        )
    merged = {**defaults, **plain}
    if not merged["enabled"]:
        return None
    for name in ("steps", "batch_size", "epochs"):
        if name in merged and (not isinstance(merged[name], int) or merged[name] < 1):
            raise MTAConfigError(f"Expected `{key}.{name}` to be a positive int, got {merged[name]!r}")
    return merged


def _plain(value: Any) -> Any:
    return OmegaConf.to_container(value, resolve=True) if OmegaConf.is_config(value) else value


def _key(payload: Any) -> str:
    text = json.dumps(payload, sort_keys=True, default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:12]


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    make_dirs(path.parent)
    with open(path, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _complete(folder: Path) -> dict[str, Any] | None:
    file = folder / STAGE_FILE
    if not file.is_file():
        return None
    return json.loads(file.read_text())


def prepare_stages(cfg: DictConfig) -> DictConfig:
    """Build (or reuse) the stages ``cfg.stages`` asks for and point ``cfg.model`` at them.

    Returns ``cfg`` itself with ``model.stack.llm_path`` (stage 0) and ``model.init_from`` /
    ``model.init_from_modules`` (stage 1) set, and ``stages.used`` naming the folders; a config
    without ``stages`` (or ``stages: null``) is returned unchanged.

    Raises:
        MTAConfigError: an unknown stage or setting, or a run that sets what a stage provides.
    """
    stages = cfg.get("stages")
    if not stages:
        return cfg
    known = {"cache_dir", "caption_lm", "detector", "used"}
    unknown = sorted(set(stages) - known)
    if unknown:
        raise MTAConfigError(f"Expected `stages` to hold {sorted(known)}, got unknown {unknown}")
    cache = Path(str(stages.get("cache_dir") or ".cache/mta_stages"))
    used: dict[str, str] = {}
    lm = _settings(stages.get("caption_lm"), CAPTION_LM_DEFAULTS, "stages.caption_lm")
    det = _settings(stages.get("detector"), DETECTOR_DEFAULTS, "stages.detector")
    if lm is not None and (cfg.model.get("stack") or {}).get("llm_path"):
        raise MTAConfigError(
            "Expected `model.stack.llm_path` to be null with `stages.caption_lm` (stage 0 provides the LLM), got "
            f"{cfg.model.stack.llm_path!r}. HINT: stages.caption_lm.enabled=false to caption with your checkpoint"
        )
    if det is not None and cfg.model.get("init_from"):
        raise MTAConfigError(
            "Expected `model.init_from` to be null with `stages.detector` (stage 1 provides the detector), got "
            f"{cfg.model.init_from!r}. HINT: stages.detector.enabled=false to start from your checkpoint"
        )
    if det is not None:
        # stage 1 builds the stack as the run does, but with the in-code LM: it never trains the captioner
        folder = ensure_detector_stage(cfg, det, cache)
        used["detector"] = str(folder)
    if lm is not None:
        folder = ensure_caption_lm_stage(cfg, lm, cache)
        used["caption_lm"] = str(folder)
    with open_dict(cfg):
        if "detector" in used:
            cfg.model.init_from = str(Path(used["detector"]) / "checkpoints" / "last.ckpt")
            cfg.model.init_from_modules = list(det["modules"])
        if "caption_lm" in used:
            cfg.model.stack.llm_path = str(Path(used["caption_lm"]) / "llm")
        cfg.stages.used = used
    return cfg


# ------------------------------------------------------------------------------------------- stage 0
def _stack_settings(cfg: DictConfig) -> dict[str, Any]:
    from mta_plugin.reference.factory import preset

    stack = OmegaConf.to_container(cfg.model.stack, resolve=True) if cfg.model.get("stack") else {}
    settings = preset(str(stack.get("preset", "demo")))
    settings.update({k: v for k, v in stack.items() if k != "preset"})
    return settings


def ensure_caption_lm_stage(cfg: DictConfig, settings: Mapping[str, Any], cache: Path) -> Path:
    """The stage-0 folder (``llm/`` = LLM + tokenizer, ``stage.json``), built if missing."""
    from mta_plugin.cli._common import build_datamodule

    dm = build_datamodule(cfg, "fit")  # sets up the run's own train and val splits
    train, val = list(dm.all_captions(dm.train_split)), list(dm.all_captions(dm.val_split))
    stack = _stack_settings(cfg)
    sizes = {k: stack[k] for k in ("llm_hidden_size", "llm_layers", "llm_heads", "llm_intermediate_size",
                                   "num_visual_tokens", "max_caption_tokens")}
    corpus = hashlib.sha256("\n".join(sorted(train)).encode("utf-8")).hexdigest()
    key = _key({"stage": "caption_lm", "corpus": corpus, "sizes": sizes, "settings": dict(settings)})
    folder = cache / f"caption_lm-{key}"
    with _locked(cache / f"caption_lm-{key}.lock"):
        done = _complete(folder)
        if done is not None:
            log.info("Stage 0 (caption LM): reusing %s (val NLL %.4f)", folder, done["val_nll"])
            return folder
        shutil.rmtree(folder, ignore_errors=True)  # an incomplete earlier attempt
        with staging_dir(cache, folder.name) as staging:
            report = pretrain_caption_lm(train, val, sizes, settings, staging / "llm")
            report.update({"key": key, "corpus_sha256": corpus, "sizes": sizes, "settings": dict(settings)})
            atomic_write_json(staging / STAGE_FILE, report, indent=2)
            os.replace(staging, folder)
        log.info("Stage 0 (caption LM): wrote %s (val NLL %.4f)", folder, report["val_nll"])
    return folder


def _caption_batch(tokenizer: Any, captions: Sequence[str], max_tokens: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``<s> caption </s>`` ids padded, and the labels (pad positions ignored), as the captioner tokenizes."""
    from mta_plugin.reference.model import caption_token_ids

    rows = caption_token_ids(tokenizer, captions, max_tokens)
    width = max(len(r) for r in rows)
    ids = torch.full((len(rows), width), tokenizer.pad_token_id, dtype=torch.long)
    labels = torch.full((len(rows), width), -100, dtype=torch.long)
    for i, row in enumerate(rows):
        ids[i, : len(row)] = torch.tensor(row)
        labels[i, : len(row)] = torch.tensor(row)
    return ids, labels


def _nll(model: Any, tokenizer: Any, captions: Sequence[str], max_tokens: int, batch_size: int = 256) -> float:
    """Teacher-forced NLL per predicted token (nats) of ``captions``."""
    total, count = 0.0, 0
    model.eval()
    with torch.no_grad():
        for start in range(0, len(captions), batch_size):
            ids, labels = _caption_batch(tokenizer, captions[start : start + batch_size], max_tokens)
            logits = model(input_ids=ids, attention_mask=(labels != -100).long()).logits
            target = labels[:, 1:]
            loss = torch.nn.functional.cross_entropy(
                logits[:, :-1].reshape(-1, logits.shape[-1]), target.reshape(-1), ignore_index=-100, reduction="sum"
            )
            total += float(loss)
            count += int((target != -100).sum())
    model.train()
    return total / max(count, 1)


def pretrain_caption_lm(
    train_captions: Sequence[str],
    val_captions: Sequence[str],
    sizes: Mapping[str, int],
    settings: Mapping[str, Any],
    out: Path,
    progress: bool = True,
) -> dict[str, Any]:
    """Train the in-code Llama on captions alone (language modelling) and save it with its tokenizer.

    ``train_captions`` / ``val_captions`` are the splits' distinct captions (what the datamodule's
    ``all_captions`` lists); training draws them uniformly.

    The tokenizer is the word-level one ``mta-train`` would build from the same captions, the LLM has
    the stack's sizes, and its context fits the captioner's visual prefix plus a caption, so the
    folder loads through ``model.stack.llm_path`` like any local Llama checkpoint.

    Returns:
        The report: steps, wall time, the first and last training losses, train and val NLL.
    """
    from mta_plugin.reference.factory import build_stack_llm
    from mta_plugin.reference.tokenizer import build_word_tokenizer, save_tokenizer

    if not train_captions:
        raise MTAConfigError("Expected the training split to hold captions for stage 0, got none")
    start = time.perf_counter()
    tokenizer = build_word_tokenizer(train_captions)
    generator = torch.Generator().manual_seed(int(settings["seed"]))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(settings["seed"]))
        model = build_stack_llm(sizes, tokenizer)
    model.train()
    steps, warmup = int(settings["steps"]), int(settings["warmup_steps"])
    optimizer = torch.optim.AdamW(model.parameters(), lr=float(settings["lr"]),
                                  weight_decay=float(settings["weight_decay"]))

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / max(warmup, 1)
        return 0.5 * (1.0 + math.cos(math.pi * min((step - warmup) / max(steps - warmup, 1), 1.0)))

    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
    max_tokens = int(sizes["max_caption_tokens"])
    iterator: Any = range(steps)
    if progress:
        from tqdm.auto import tqdm

        iterator = tqdm(iterator, desc="stage 0: caption LM", leave=False)
    losses: list[float] = []
    for _ in iterator:
        pick = torch.randint(len(train_captions), (int(settings["batch_size"]),), generator=generator)
        ids, labels = _caption_batch(tokenizer, [train_captions[i] for i in pick.tolist()], max_tokens)
        loss = model(input_ids=ids, attention_mask=(labels != -100).long(), labels=labels).loss
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()
        scheduler.step()
        losses.append(float(loss.detach()))
    model.save_pretrained(out)
    save_tokenizer(tokenizer, out)
    val = sorted(set(val_captions))
    return {
        "steps": steps,
        "wall_time_s": round(time.perf_counter() - start, 2),
        "first_loss": losses[0],
        "last_loss": sum(losses[-20:]) / len(losses[-20:]),
        "train_nll": _nll(model, tokenizer, sorted(set(train_captions)), max_tokens),
        "val_nll": _nll(model, tokenizer, val, max_tokens) if val else float("nan"),
        "vocab_size": len(tokenizer),
        "train_captions": len(train_captions),
        "val_captions": len(val),
    }


# ------------------------------------------------------------------------------------------- stage 1
CAPTIONER_ONLY_KEYS = (
    "object_token", "oracle_colour", "visual_injection", "llm_trainable",
    "qformer_depth", "qformer_dim", "qformer_heads", "num_visual_tokens", "box_input", "object_image_gradient",
)
"""Build keys of the caption head alone, left out of stage 1 (a detector run with the LM loss weight 0: the
caption head's size and its box input do not change what the detector learns; the stage builds the preset's head)."""


def detector_stage_config(cfg: DictConfig, settings: Mapping[str, Any], folder: Path) -> DictConfig:
    """The ``mta-train`` config of stage 1: the run's data, model and optimizer, MTA off, LM loss 0."""
    stage = copy.deepcopy(cfg)
    with open_dict(stage):
        stage.stages = None
        stage.seed = int(settings["seed"])
        stage.mta.enabled = False
        stage.loss_weights.lm = 0.0
        stage.trainer.max_epochs = int(settings["epochs"])
        # what the run's own trainer settings say about its length or its console does not reach stage 1
        # (they would also change the stage's key: a 40-step monitored run would rebuild the detector)
        stage.trainer.max_steps = -1
        stage.trainer.log_every_n_steps = STAGE_LOG_EVERY_N_STEPS
        stage.trainer.enable_progress_bar = True
        callbacks = stage.get("callbacks") or {}
        if not any(str((node or {}).get("_target_", "")).endswith("ModelCheckpoint") for node in callbacks.values()):
            stage.callbacks = {**callbacks, "model_checkpoint": {
                "_target_": "lightning.pytorch.callbacks.ModelCheckpoint",
                "dirpath": "${paths.output_dir}/checkpoints", "save_last": True}}
        stage.model.init_from = None
        stage.model.init_from_modules = None
        stage.model.pop("bla_targets", None)  # what BLA aligns with: MTA is off in stage 1
        if stage.get("optimizer") is not None:
            stage.optimizer.pop("gate_lr", None)  # the caption head's gates: stage 1 does not caption
        if stage.model.get("stack") is not None:
            stage.model.stack.llm_path = None
            # caption-head options: stage 1 trains the detector alone and the run loads only `modules` from it, so
            # every arm of a comparison (the oracle's fact embedding included) shares one stage 1: the keys go, and
            # the stage builds the preset's caption head
            for key in CAPTIONER_ONLY_KEYS:
                stage.model.stack.pop(key, None)
        stage.paths.output_dir = str(folder)
        stage.ckpt_path = None
        stage.evaluate.gt_box_captions = False
        stage.evaluate.bev_samples = 0
        stage.export.enabled = False
    return stage


def detector_stage_key(cfg: DictConfig, settings: Mapping[str, Any]) -> str:
    """The hash of what stage 1 trains: its seed, data, model, optimizer, loss weights, trainer and threads."""
    probe = detector_stage_config(cfg, settings, Path("."))
    determined = {k: _plain(probe[k])
                  for k in ("seed", "data", "model", "optimizer", "loss_weights", "trainer", "torch_threads")
                  if k in probe}
    for key in ("metrics", "generation"):  # evaluation settings: they do not change what stage 1 trains
        determined["model"].pop(key, None)
    return _key({"stage": "detector", "config": determined})


def ensure_detector_stage(cfg: DictConfig, settings: Mapping[str, Any], cache: Path) -> Path:
    """The stage-1 folder (an ``mta-train`` run folder with ``checkpoints/last.ckpt``), built if missing."""
    key = detector_stage_key(cfg, settings)
    folder = cache / f"detector-{key}"
    with _locked(cache / f"detector-{key}.lock"):
        done = _complete(folder)
        if done is not None:
            log.info("Stage 1 (detector): reusing %s (mAP %s)", folder, done.get("mAP"))
            return folder
        shutil.rmtree(folder, ignore_errors=True)
        from mta_plugin.cli._fit import fit_run

        log.info("Stage 1 (detector): training into %s", folder)
        results = fit_run(detector_stage_config(cfg, settings, folder))  # the run's config, checked; no stages
        metrics = results.get("metrics", {})
        report = {"key": key, "global_step": results["global_step"], "wall_time_s": results["wall_time_s"],
                  "mAP": metrics.get("mAP"), "NDS": metrics.get("NDS"), "settings": dict(settings)}
        if not (folder / "checkpoints" / "last.ckpt").is_file():
            raise MTAConfigError(
                f"Expected stage 1 to write `{folder}/checkpoints/last.ckpt`, got none. HINT: the run's "
                "ModelCheckpoint callback needs save_last: true"
            )
        atomic_write_json(folder / STAGE_FILE, report, indent=2)
    return folder
