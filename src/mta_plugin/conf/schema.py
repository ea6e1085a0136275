"""The schema of every command's config: dataclasses, registered in Hydra's ConfigStore as the base of each file.

One schema per config, written once:

* ``mta:`` is :class:`mta_plugin.config.MTAConfig` and its sections (:func:`mta_plugin.config.default_mta_node`
  is stored as ``mta/schema``, the first entry of ``conf/mta/default.yaml``'s defaults list);
* each command's own keys are one dataclass below (stored as ``<command>_schema``, the first entry of
  ``conf/<command>.yaml``'s defaults list); a field with ``metadata={"group": ...}`` is a node that a config
  group composes (``model``, ``data``, ...), not a value of the schema.

The YAML files then hold only what differs from these defaults (the reference stack's tap paths, the demo's
sizes, ...), and :mod:`mta_plugin.cli._validate` reads its known keys, types and rules from the same
dataclasses (``tests/cli/test_schema.py`` checks that schema, YAML and validation agree). This module imports
no torch: ``--help`` composes the configs.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

POSITIVE = {"positive": True}
"""Field metadata: an int that must be >= 1 when set (a 0 would only fail at the evaluation after training)."""


def _group(instantiated: bool = False, passed: tuple[str, ...] = ()) -> Any:
    """A field composed by a config group; ``instantiated``: built with ``hydra.utils.instantiate``, its keys
    checked against its ``_target_``'s signature (``passed``: arguments the command passes itself)."""
    return field(default=None, metadata={"group": True, "instantiated": instantiated, "passed": passed})


@dataclass
class EvaluateSettings:
    """``evaluate:`` of ``mta-train``: the evaluation after fit.

    Attributes:
        after_fit: evaluate the trained model on ``split`` (``results.json["metrics"]``, the logger's ``val/*``).
        split: ``val`` | ``test``.
        bev_samples: BEV pictures written (and logged) after the run.
        gt_box_captions: also caption every GT object with a caption from its GT box (GT-CIDEr, GT-BLEU-4,
            GT-ROUGE-L) and score the GT captions teacher-forced (GT-NLL, nats per caption token; GT-PPL): the
            captioner's own quality, which m@IoU (≈ recall@k × caption quality) cannot show at a low mAP;
            applies to validation during fit too.
        gt_box_max_objects: at most this many GT objects per sample (lowest GT index first); null: all.
    """

    after_fit: bool = True
    split: Literal["val", "test"] = "val"
    bev_samples: int = 4
    gt_box_captions: bool = True
    gt_box_max_objects: int | None = field(default=None, metadata=POSITIVE)


@dataclass
class ExportSettings:
    """``export:`` of ``mta-train``: the bare model exported after fit (``export/model.pt2``, ``model.onnx``)."""

    enabled: bool = True
    onnx: bool = True
    torch_export: bool = True


def _loss_weights() -> dict[str, float]:
    return {"det": 10.0, "lm": 1.0}


def _optimizer() -> dict[str, Any]:
    return {"lr": 2.0e-4, "weight_decay": 0.01, "scheduler": "cosine", "warmup_steps": 0}


@dataclass
class TrainCommand:
    """``mta-train``'s own keys.

    Attributes:
        task_name: the run folder's parent (``outputs/<task_name>/<time>``); each experiment sets its own.
        seed: the run's seed (``mta.seed`` follows it: the heads' own stream).
        torch_threads: torch's intra-op threads (null: torch's default, the core count). The thread count changes
            how reductions round, and 800 steps amplify that: compare runs only at one thread count
            (``experiment=compare`` fixes it; ``results.json`` records it and ``mta-compare`` checks it).
        ckpt_path: a Lightning checkpoint (``last.ckpt``) to resume from: global step, optimizer, schedulers, MTA
            heads and counters.
        skip_completed: a multirun (``-m``) re-run into the same ``hydra.sweep.dir`` skips the runs that completed
            with the same config and redoes the unfinished ones (their folders moved aside); false: redo every run.
            Single runs always write a new folder (:mod:`mta_plugin.cli._resume`).
        warm_text_cache: encode the training captions into ``mta.text_cache_dir`` before fit, so no training step
            encodes (the cache's one fill rule gives the same BLA targets whether it was cold, warm or skipped).
        imports: modules imported before the config is checked, e.g. one that registers an objective
            (``imports: [my_pkg.my_objective]``; its section is then ``mta.<name>``).
        stages: cached preparation stages shared by every arm (``experiment=paper_regime``); null: none
            (:mod:`mta_plugin.reference.stages`).
        loss_weights: (α, β) of the detection and LM losses of the reference stack.
        optimizer: the reference stack's optimizer and schedule.
        evaluate, export: :class:`EvaluateSettings`, :class:`ExportSettings`.
    """

    task_name: str = "train"
    seed: int = 0
    torch_threads: int | None = field(default=None, metadata=POSITIVE)
    ckpt_path: str | None = None
    skip_completed: bool = True
    warm_text_cache: bool = True
    imports: list[str] = field(default_factory=list)
    stages: Any = None
    loss_weights: Any = field(default_factory=_loss_weights)
    optimizer: Any = field(default_factory=_optimizer)
    evaluate: EvaluateSettings = field(default_factory=EvaluateSettings)
    export: ExportSettings = field(default_factory=ExportSettings)
    mta: Any = _group()
    model: Any = _group(instantiated=True, passed=("tokenizer", "class_frequencies"))
    data: Any = _group(instantiated=True)
    trainer: Any = _group(instantiated=True, passed=("callbacks", "logger"))
    logger: Any = _group(instantiated=True)
    callbacks: Any = _group()
    paths: Any = _group()


@dataclass
class EvalCommand:
    """``mta-eval``'s own keys.

    Attributes:
        checkpoint: the checkpoint to evaluate (``last.ckpt`` or ``inference.ckpt``); required.
        split: ``val`` | ``test``.
        meteor: also METEOR (needs Java).
        mode: ``paper`` | ``tod3cap_compat`` (null: as trained).
        bev_samples: BEV pictures written.
        gt_box_captions: GT-CIDEr / GT-BLEU-4 / GT-ROUGE-L from GT boxes and GT-NLL / GT-PPL (teacher-forced).
        gt_box_max_objects: at most this many GT objects per sample for them; null: all with a caption.
        coherence: ``coherence/class``, ``/direction``, ``/distance``: each caption against its own box.
        allow_pickle: Lightning checkpoints hold only plain data; set true only for files you trust.
    """

    task_name: str = "eval"
    checkpoint: str = "???"
    split: Literal["val", "test"] = "val"
    meteor: bool = False
    mode: Literal["paper", "tod3cap_compat"] | None = None
    bev_samples: int = 4
    gt_box_captions: bool = True
    gt_box_max_objects: int | None = field(default=None, metadata=POSITIVE)
    coherence: bool = True
    allow_pickle: bool = False
    data: Any = _group(instantiated=True)
    paths: Any = _group()


@dataclass
class ExportCommand:
    """``mta-export``'s own keys: ``checkpoint`` (required), the two exports, ``allow_pickle`` (as ``mta-eval``)."""

    task_name: str = "export"
    checkpoint: str = "???"
    onnx: bool = True
    torch_export: bool = True
    allow_pickle: bool = False
    data: Any = _group(instantiated=True)
    paths: Any = _group()


@dataclass
class InspectCommand:
    """``mta-inspect``'s own keys: ``depth`` (null: every module), ``filter`` (only paths containing it), and the
    reference stack's ``loss_weights`` / ``optimizer`` (as ``mta-train``)."""

    task_name: str = "inspect"
    depth: int | None = None
    filter: str | None = None
    loss_weights: Any = field(default_factory=_loss_weights)
    optimizer: Any = field(default_factory=_optimizer)
    model: Any = _group(instantiated=True, passed=("tokenizer", "class_frequencies"))
    data: Any = _group(instantiated=True)
    paths: Any = _group()


@dataclass
class CacheTextCommand:
    """``mta-cache-text``'s own keys.

    Attributes:
        splits: the dataset splits whose captions are encoded.
        batch_size: captions per encoder call, for batch-invariant encoders (or ``exact=false``).
        chunk_size: captions between two flushes to disk: a killed run loses at most this many.
        exact: encode each caption alone: embeddings equal whichever way the cache is filled.
        progress: a tqdm progress bar on stderr.
        imports: modules imported before the config is checked (as ``mta-train``'s).
    """

    task_name: str = "cache_text"
    splits: list[str] = field(default_factory=lambda: ["train", "val"])
    batch_size: int = 256
    chunk_size: int = 256
    exact: bool = True
    progress: bool = True
    imports: list[str] = field(default_factory=list)
    mta: Any = _group()
    data: Any = _group(instantiated=True)
    paths: Any = _group()


COMMANDS: dict[str, type] = {"train": TrainCommand, "eval": EvalCommand, "export": ExportCommand,
                             "inspect": InspectCommand, "cache_text": CacheTextCommand}
"""Each command's config name (``conf/<name>.yaml``) and its schema."""


def schema_node(schema: type) -> dict[str, Any]:
    """The defaults of ``schema`` as a plain nested dict, without the group fields (their groups compose them).

    Example:
        >>> schema_node(ExportCommand)
        {'task_name': 'export', 'checkpoint': '???', 'onnx': True, 'torch_export': True, 'allow_pickle': False}
    """
    values = dataclasses.asdict(schema())
    return {f.name: values[f.name] for f in dataclasses.fields(schema) if not f.metadata.get("group")}


def register_schemas() -> None:
    """Store every schema in Hydra's ConfigStore: ``<command>_schema`` and ``mta/schema``."""
    from hydra.core.config_store import ConfigStore

    from mta_plugin.config import default_mta_node

    store = ConfigStore.instance()
    for name, schema in COMMANDS.items():
        store.store(name=f"{name}_schema", node=schema_node(schema))
    store.store(group="mta", name="schema", node=default_mta_node())
