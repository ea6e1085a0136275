"""Pieces shared by the entry points: building data, tokenizer and model from a composed config."""

from __future__ import annotations

import logging
import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from typing_extensions import override

from mta_plugin.cli._load import RUN_CONFIG_KEY, resolve_hparams
from mta_plugin.errors import DataFormatError, MTAConfigError, MTAWarning

log = logging.getLogger("mta_plugin")

SYNTHETIC_MANIFEST = "mta_synthetic.json"
"""Written into a generated dataset folder: the generator settings it was written with."""


def output_dir(cfg: DictConfig) -> Path:
    path = Path(cfg.paths.output_dir)
    path.mkdir(parents=True, exist_ok=True)
    return path


def build_datamodule(cfg: DictConfig | Mapping[str, Any], stage: str = "fit") -> Any:
    """The datamodule of ``cfg.data`` (or of ``cfg`` itself when it is the data node), prepared and set up.

    A generated synthetic dataset is checked against the generator settings it was written with
    (:data:`SYNTHETIC_MANIFEST`): a folder written with other settings is refused, never reused silently.
    """
    node = cfg["data"] if "data" in cfg else cfg
    if not isinstance(node, DictConfig):
        node = OmegaConf.create(dict(node))
    dm = instantiate(node, _convert_="all")
    settings = _generator_settings(dm)
    if settings is not None:
        _check_manifest(Path(dm.data_root), settings, generated_before=dm.has_dataset())
    dm.prepare_data()
    if settings is not None and not (Path(dm.data_root) / SYNTHETIC_MANIFEST).is_file():
        from mta_plugin._fileio import atomic_write_json
        from mta_plugin.cli._app import RUN_JSON

        atomic_write_json(Path(dm.data_root) / SYNTHETIC_MANIFEST, settings, **RUN_JSON)
    dm.setup(stage)
    return dm


def _generator_settings(dm: Any) -> dict[str, Any] | None:
    generate = getattr(dm, "generate_if_missing", None)
    if not generate:
        return None
    return {"generate_if_missing": dict(generate), "image_size": [int(v) for v in dm.image_size],
            "version": str(dm.version)}


def _check_manifest(root: Path, settings: dict[str, Any], generated_before: bool) -> None:
    """Refuse a generated dataset whose recorded settings differ from ``settings``; warn when none is recorded."""
    import json

    if not generated_before:
        return
    manifest = root / SYNTHETIC_MANIFEST
    if not manifest.is_file():
        warnings.warn(f"`{root}` holds a dataset without `{SYNTHETIC_MANIFEST}`: cannot check that it was generated "
                      f"with `data.generate_if_missing` = {settings['generate_if_missing']}; using it as it is.",
                      MTAWarning, stacklevel=3)
        return
    recorded = json.loads(manifest.read_text())
    differ = sorted(k for k in set(recorded) | set(settings) if recorded.get(k) != settings.get(k))
    if differ:
        raise DataFormatError(
            f"Expected the dataset at `{root}` to be generated with the configured settings, got one generated "
            f"with others ({', '.join(f'{k}: {recorded.get(k)} there, {settings.get(k)} now' for k in differ)}). "
            "HINT: point `data.data_root` at another folder (the default name follows the settings), or delete "
            "this one to regenerate it."
        )


def prepare_tokenizer(cfg: DictConfig, dm: Any, out: Path) -> str | None:
    """The tokenizer folder for the model: given, from the LLM checkpoint, or built from the training captions.

    A built one goes to ``<run>/tokenizer``, which :func:`build_model` records relative to the run folder.
    """
    if cfg.model.get("tokenizer"):
        return str(cfg.model.tokenizer)
    if (cfg.model.get("stack") or {}).get("llm_path"):
        return None  # AutoTokenizer of the checkpoint
    from mta_plugin.reference import build_word_tokenizer

    folder = out / "tokenizer"
    build_word_tokenizer(dm.all_captions("train"), save_dir=folder)
    return str(folder)


def build_model(cfg: DictConfig, dm: Any, out: Path) -> Any:
    """The configured LightningModule; a tokenizer built into the run folder is stored as a relative path.

    ``tokenizer`` and ``class_frequencies`` (the reference module's arguments) are passed only to a ``_target_``
    whose signature names them, so any LightningModule works as ``model``. A tokenizer is stored relative to the
    run folder, so no checkpoint of the run names an absolute path: loaders resolve ``tokenizer`` against the run
    folder (:func:`~mta_plugin.cli._load.resolve_hparams`), wherever it has been copied to.
    """
    takes = _named_arguments(cfg.model.get("_target_"), ("tokenizer", "class_frequencies"))
    extra: dict[str, Any] = {}
    if "tokenizer" in takes:
        extra["tokenizer"] = prepare_tokenizer(cfg, dm, out)
    if "class_frequencies" in takes:
        extra["class_frequencies"] = dm.class_frequencies("train") if hasattr(dm, "class_frequencies") else None
    model = instantiate(cfg.model, **extra, _convert_="all")
    tokenizer = extra.get("tokenizer")
    hparams = getattr(model, "hparams", None)
    if tokenizer and hparams is not None and "tokenizer" in hparams and _inside(Path(tokenizer), out):
        hparams["tokenizer"] = os.path.relpath(Path(tokenizer).resolve(), out.resolve())
    return model


def _named_arguments(target: Any, names: Sequence[str]) -> set[str]:
    """Which of ``names`` the ``_target_`` (a dotted path) takes as named parameters (``**kwargs`` does not count)."""
    import inspect

    from hydra.utils import get_object

    obj = get_object(str(target))
    try:
        parameters = inspect.signature(obj).parameters
    except (TypeError, ValueError):  # no signature to read (a builtin): pass nothing extra
        return set()
    named = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    return {n for n in names if n in parameters and parameters[n].kind in named}


def _inside(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
    except ValueError:
        return False
    return True


def run_config(cfg: DictConfig) -> dict[str, Any]:
    """The run's config as stored in its checkpoints: resolved, plain, without ``paths`` / ``hydra`` / resume.

    ``paths`` names where this run happened to be written; a copy of the run folder elsewhere must not point
    back there, so it is left out, and every value under the run folder (checkpoint folder, logger folder)
    is written back as ``${paths.output_dir}/...``, relative to wherever the run folder is now.
    """
    plain = OmegaConf.to_container(cfg, resolve=True)
    assert isinstance(plain, dict)
    out = str(cfg.paths.output_dir) if "paths" in cfg and cfg.paths.get("output_dir") else None
    for key in ("paths", "hydra", "ckpt_path"):
        plain.pop(key, None)
    return _relative_to_run(plain, out) if out else plain


def _relative_to_run(value: Any, out: str) -> Any:
    if isinstance(value, dict):
        return {k: _relative_to_run(v, out) for k, v in value.items()}
    if isinstance(value, list):
        return [_relative_to_run(v, out) for v in value]
    if isinstance(value, str):
        scheme = next((s for s in ("file://", "file:") if value.startswith(s + out)), "")  # MLflow's tracking_uri
        rest = value[len(scheme):]
        if rest == out or rest.startswith(out.rstrip("/") + "/"):
            return scheme + "${paths.output_dir}" + rest[len(out.rstrip("/")):]
    return value


class RunConfigCallback(pl.Callback):
    """Stores the run's config (:func:`run_config`) in every Lightning checkpoint, under :data:`RUN_CONFIG_KEY`.

    ``mta-eval`` and ``mta-export`` read their data settings from it, so a checkpoint is evaluated on the data
    it was trained on, not on whatever the command's defaults are.
    """

    def __init__(self, config: Mapping[str, Any], run_dir: str | os.PathLike | None = None) -> None:
        self.config = dict(config)
        self.run_dir = None if run_dir is None else str(run_dir)

    @override
    def on_save_checkpoint(self, trainer: pl.Trainer, pl_module: pl.LightningModule,
                           checkpoint: dict[str, Any]) -> None:
        """Store the config; callback states that name files of the run (ModelCheckpoint's ``dirpath``,
        ``best_model_path``, ...) get them relative to the run folder, so the checkpoint names no absolute path
        into it (a resumed run writes into its own folder, so these are informative only)."""
        checkpoint[RUN_CONFIG_KEY] = self.config
        if self.run_dir is not None and isinstance(checkpoint.get("callbacks"), dict):
            checkpoint["callbacks"] = _relpaths(checkpoint["callbacks"], self.run_dir)


class RandomStateCallback(pl.Callback):
    """Saves the global random streams in every Lightning checkpoint and restores them when a run resumes from one.

    Lightning's checkpoints hold no random state: a run resumed with ``ckpt_path`` would draw the next epoch's
    shuffle order, dropout masks and caption subsets from the streams as ``seed_everything`` left them, not as
    the interrupted run had them, and train other weights than the uninterrupted run. Saved here (as
    :mod:`mta_plugin.integrations._rng` does for mmengine and mmcv): the torch CPU generator, CUDA's when
    initialised, NumPy's and Python's, as plain tensors and numbers (the checkpoint still loads with
    ``weights_only=True``); put back as Lightning restores the checkpoint, before the loop draws.

    A run resumed from a checkpoint written at the end of an epoch then trains bitwise as the uninterrupted run
    (single process, deterministic ops; ``tests/cli/test_resume_by_weights.py``). Resumed mid-epoch, a plain
    ``DataLoader`` still starts a new shuffled pass. Lightning writes rank 0's checkpoint, so under DDP every
    rank resumes with rank 0's streams.
    """

    @property
    @override
    def state_key(self) -> str:
        return "RandomState"

    @override
    def state_dict(self) -> dict[str, Any]:
        from mta_plugin.integrations._rng import rng_state

        return rng_state()

    @override
    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        from mta_plugin.integrations._rng import set_rng_state

        set_rng_state(state_dict)


def _relpaths(value: Any, run_dir: str) -> Any:
    if isinstance(value, dict):
        return {k: _relpaths(v, run_dir) for k, v in value.items()}
    if isinstance(value, list):
        return [_relpaths(v, run_dir) for v in value]
    if isinstance(value, str) and os.path.isabs(value) and _inside(Path(value), Path(run_dir)):
        return os.path.relpath(Path(value).resolve(), Path(run_dir).resolve())
    return value


def finish_loggers(loggers: Sequence[Any]) -> None:
    """Close what a logger keeps open after fit, at the very end of a run (rank 0, after the final evaluation).

    ``WandbLogger`` leaves its run as the process's ``wandb.run``, and a later ``WandbLogger`` reuses that run:
    the next job of a multirun (``-m``, one process) would log into this job's run. ``wandb.finish`` also writes
    the offline run's ``files/wandb-summary.json``.
    """
    from lightning.pytorch.loggers import WandbLogger  # imports no wandb

    for logger in loggers:
        if isinstance(logger, WandbLogger):
            logger.experiment.finish()


def build_callbacks(cfg: DictConfig) -> list[pl.Callback]:
    """The callbacks of ``cfg.callbacks`` (in key order, ``null`` entries left out), then :class:`RunConfigCallback`
    and :class:`RandomStateCallback`.

    Every node is instantiated alike, from its config alone.
    """
    callbacks: list[pl.Callback] = []
    for name, node in (cfg.get("callbacks") or {}).items():
        if node is None:
            continue
        callback = instantiate(node, _convert_="all")
        if not isinstance(callback, pl.Callback):
            raise MTAConfigError(f"Expected `callbacks.{name}` to build a Lightning Callback, got "
                                 f"{type(callback).__name__}")
        callbacks.append(callback)
    callbacks.append(RunConfigCallback(run_config(cfg), run_dir=cfg.paths.output_dir))
    callbacks.append(RandomStateCallback())
    return callbacks


def find_callback(callbacks: Sequence[pl.Callback], cls: type) -> Any:
    """The first callback of type ``cls``, or None."""
    return next((c for c in callbacks if isinstance(c, cls)), None)


def export_example(batch: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return batch["images"][:1], batch["intrinsics"][:1], batch["cam2ego"][:1]


def rebuild_bare(module: Any, run_dir: Path | None = None) -> Any:
    """A fresh module of the same class and hyper-parameters, loaded with the inference state dict (strict).

    ``run_dir`` resolves a tokenizer stored relative to the run folder (as :func:`build_model` stores it).
    """
    from mta_plugin.export import inference_state_dict

    hparams = resolve_hparams(module.hparams, run_dir)
    bare = type(module)(**hparams)
    bare.load_state_dict(inference_state_dict(module), strict=True)
    return bare.to(module.device)


def save_program_atomic(program: torch.export.ExportedProgram, path: Path) -> Path:
    """``torch.export.save`` through :func:`~mta_plugin._fileio.atomic_open`: the previous ``path`` stays intact
    and no partial file is left when saving fails midway (disk full, an unserialisable node)."""
    from mta_plugin._fileio import atomic_open

    with atomic_open(path, "wb") as handle:
        torch.export.save(program, handle)
    return path


def export_artifacts(module: Any, batch: dict[str, Any], directory: Path, onnx: bool = True,
                     program: bool = True, run_dir: Path | None = None) -> dict[str, Any]:
    """Export the bare inference graph and prove it equals the bare model's; returns the report."""
    from mta_plugin.export import compare_to_bare, export_onnx, export_program

    directory.mkdir(parents=True, exist_ok=True)
    module = module.eval()
    args = tuple(t.to(module.device) for t in export_example(batch))
    report: dict[str, Any] = {}
    bare = rebuild_bare(module, run_dir).eval()
    if program:
        ep = export_program(module, args)
        save_program_atomic(ep, directory / "model.pt2")
        result = compare_to_bare(module, bare, args, program=ep)  # the program just saved, not a second export
        report.update(result.as_dict())
        report["torch_export"] = str(directory / "model.pt2")
    if onnx:
        try:
            path = export_onnx(module, directory / "model.onnx", args, dynamo=False, opset_version=17,
                               input_names=["images", "intrinsics", "cam2ego"])
            report["onnx"] = str(path)
        except Exception as err:  # ONNX support depends on the installed onnx/torch pair
            log.warning("ONNX export failed: %s", err)
            report["onnx_error"] = f"{type(err).__name__}: {err}"
    return report
