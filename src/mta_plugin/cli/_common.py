"""Pieces shared by the entry points: building data, tokenizer and model from a composed config."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf, open_dict

from mta_plugin.errors import MTAConfigError

log = logging.getLogger("mta_plugin")


def output_dir(cfg: DictConfig) -> Path:
    path = Path(cfg.paths.output_dir)
    path.mkdir(parents=True, exist_ok=True)
    return path


def build_datamodule(cfg: DictConfig, stage: str = "fit") -> Any:
    dm = instantiate(cfg.data, _convert_="all")
    dm.prepare_data()
    dm.setup(stage)
    return dm


def prepare_tokenizer(cfg: DictConfig, dm: Any, out: Path) -> str | None:
    """The tokenizer folder for the model: given, from the LLM checkpoint, or built from the training captions."""
    if cfg.model.get("tokenizer"):
        return str(cfg.model.tokenizer)
    if cfg.model.stack.get("llm_path"):
        return None  # AutoTokenizer of the checkpoint
    from mta_plugin.reference import build_word_tokenizer

    folder = out / "tokenizer"
    build_word_tokenizer(dm.all_captions("train"), save_dir=folder)
    return str(folder)


def build_model(cfg: DictConfig, dm: Any, out: Path) -> Any:
    tokenizer = prepare_tokenizer(cfg, dm, out)
    frequencies = dm.class_frequencies("train") if hasattr(dm, "class_frequencies") else None
    return instantiate(cfg.model, tokenizer=tokenizer, class_frequencies=frequencies, _convert_="all")


def export_example(batch: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return batch["images"][:1], batch["intrinsics"][:1], batch["cam2ego"][:1]


def rebuild_bare(module: Any) -> Any:
    """A fresh module of the same class and hyper-parameters, loaded with the inference state dict (strict)."""
    from mta_plugin.export import inference_state_dict

    hparams = dict(module.hparams)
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
                     program: bool = True) -> dict[str, Any]:
    """Export the bare inference graph and prove it equals the bare model's; returns the report."""
    from mta_plugin.export import compare_to_bare, export_onnx, export_program

    directory.mkdir(parents=True, exist_ok=True)
    module = module.eval()
    args = tuple(t.to(module.device) for t in export_example(batch))
    report: dict[str, Any] = {}
    bare = rebuild_bare(module).eval()
    if program:
        ep = export_program(module, args)
        save_program_atomic(ep, directory / "model.pt2")
        result = compare_to_bare(module, bare, args)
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


def mta_config(cfg: DictConfig) -> dict[str, Any]:
    if "mta" not in cfg:
        raise MTAConfigError("Expected an `mta` section in the run config")
    return OmegaConf.to_container(cfg.mta, resolve=True)  # type: ignore[return-value]


def set_output(cfg: DictConfig, out: Path) -> None:
    with open_dict(cfg):
        cfg.paths.output_dir = str(out)
