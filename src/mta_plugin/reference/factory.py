"""Presets, the ``build_reference_stack`` factory and saving / loading a model directory.

A model directory written by :func:`save_reference_stack` holds ``config.json`` (the flat
build config), ``model.safetensors`` (the state dict; when ``llm_path`` points to a real
checkpoint the frozen base LLM weights are left out and reloaded from there) and
``tokenizer/``, so evaluation and export after training use the same vocabulary.
"""

from __future__ import annotations

import copy
import json
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import torch

from mta_plugin._fileio import atomic_path, atomic_write_text, to_plain
from mta_plugin.errors import DataFormatError, MTAConfigError
from mta_plugin.reference.backbone import ImageBackbone
from mta_plugin.reference.bev_head import DEFAULT_POINT_CLOUD_RANGE, BEVFormerLiteHead
from mta_plugin.reference.caption_head import LLaMAAdapterCaptioner
from mta_plugin.reference.llm import (
    apply_llama_adapter,
    build_small_llama,
    load_llama,
    set_llm_trainable,
)
from mta_plugin.reference.model import TOD3CapLite
from mta_plugin.reference.nms_free_coder import BEVFORMER_POST_CENTER_RANGE, NMSFreeCoder
from mta_plugin.reference.tokenizer import build_word_tokenizer, load_tokenizer, save_tokenizer

_DEMO: dict[str, Any] = {
    # detector
    "num_classes": 10,
    "backbone_channels": [32, 64],  # output stride 4: 40x23 feature maps of 160x90 images
    "embed_dims": 64,
    "num_queries": 256,  # a 16x16 grid of reference points (reference_init="grid")
    "num_layers": 2,
    "bev_h": 32,  # 3.2 m cells
    "bev_w": 32,
    "point_cloud_range": list(DEFAULT_POINT_CLOUD_RANGE),
    "num_points_in_pillar": 8,  # 1 m apart in z; the lift keeps them apart (depth cue)
    "num_encoder_layers": 2,
    "num_heads": 4,
    "num_points": 4,
    "ffn_dims": 128,
    "reference_init": "grid",
    "bev_query_content": True,
    "loss_heatmap_weight": 1.0,
    # caption head
    "qformer_dim": 128,
    "qformer_heads": 4,
    "qformer_depth": 8,
    "bev_token_stride": 8,  # 4x4 BEV tokens
    "num_visual_tokens": 4,
    # not in TOD3Cap, for the positive control (experiment=positive_control): "box+bev" adds the BEV feature at
    # the box centre to the object token, "box+lift" the lift's, "box+image" the cameras' first-stage image features
    # at the box centre's projection; oracle_colour hands the caption head each
    # object's paint colour
    "object_token": "box",
    "oracle_colour": False,
    "object_image_gradient": True,  # "box+image": the caption losses reach the backbone through the sampled features
    # how the visual tokens reach the LLM: "prefix" (inputs_embeds before the caption) or "adapter" (TOD3Cap's
    # zero-init gated attention in the last adapter_layers layers; reference/visual_adapter.py)
    "visual_injection": "prefix",
    # language model
    "llm_path": None,
    "llm_hidden_size": 128,
    "llm_layers": 2,
    "llm_heads": 4,
    "llm_intermediate_size": 256,
    "adapter_layers": 2,
    "adapter_len": 4,
    "llm_trainable": "auto",
    # captioning
    "captions_per_sample": 8,
    "max_caption_tokens": 40,
    "box_input": "pred",  # the matched query's predicted box code, with gradient (paper Eq. 1)
    "caption_sampling": "random",
    "num_predictions": 30,  # (query, class) pairs captioned at evaluation (TOD3Cap: 64)
    # detection evaluation boxes: BEVFormer's NMSFreeCoder (top pairs, post-center range)
    "det_max_num": 300,
    "det_score_threshold": None,
    "det_post_center_range": list(BEVFORMER_POST_CENTER_RANGE),
}

_PAPER_CHANGES: dict[str, Any] = {
    "backbone_channels": [64, 128, 256],
    "embed_dims": 256,
    "num_queries": 900,
    "num_layers": 6,
    "bev_h": 50,
    "bev_w": 50,
    "num_points_in_pillar": 4,
    "num_encoder_layers": 3,
    "num_heads": 8,
    "ffn_dims": 512,
    "qformer_dim": 768,
    "qformer_heads": 16,
    "qformer_depth": 8,
    "bev_token_stride": 5,
    "num_visual_tokens": 10,
    "llm_hidden_size": 256,
    "llm_layers": 4,
    "llm_heads": 8,
    "llm_intermediate_size": 688,
    "adapter_layers": 3,
    "adapter_len": 10,
    "max_caption_tokens": 64,
    "num_predictions": 64,  # TOD3Cap captions the top 64 (query, class) pairs
}

PRESETS: dict[str, dict[str, Any]] = {"demo": _DEMO, "paper": {**_DEMO, **_PAPER_CHANGES}}
"""``demo``: small, trains on 2 CPU cores. ``paper``: TOD3Cap's sizes (900 queries, 6 layers,
256-d, 50x50 BEV, 8 Q-Former blocks of 768 / 16 heads, 100 BEV + 1 box tokens, 10 visual
tokens, the top 64 (query, class) pairs captioned at evaluation) with a small LLM unless
``llm_path`` is given. Both presets decode the detection-metric boxes as BEVFormer does
(``det_max_num=300``, no score threshold, ``det_post_center_range`` =
``[-61.2, -61.2, -10, 61.2, 61.2, 10]``; :mod:`mta_plugin.reference.nms_free_coder`).

``llm_trainable="auto"`` means ``"adapter"`` for a checkpoint given by ``llm_path`` (LLaMA-Adapter:
only adaption prompts and gates train) and ``"adapter+vocab"`` for the in-code random LLM (also
its token embeddings and ``lm_head``; see :mod:`mta_plugin.reference.llm`)."""


def preset(name: str) -> dict[str, Any]:
    """A copy of a named build config (``"demo"`` or ``"paper"``).

    Example:
        >>> preset("paper")["num_queries"], preset("demo")["bev_h"]
        (900, 32)
    """
    if name not in PRESETS:
        raise MTAConfigError(f"Expected `preset` to be one of {sorted(PRESETS)}, got {name!r}")
    return copy.deepcopy(PRESETS[name])


def build_reference_stack(
    preset_name: str = "demo",
    tokenizer: Any = None,
    caption_corpus: Iterable[str] | None = None,
    **overrides: Any,
) -> TOD3CapLite:
    """Build a :class:`~mta_plugin.reference.model.TOD3CapLite` from a preset plus overrides.

    The tokenizer comes from, in this order: ``tokenizer`` (a tokenizer object or a folder),
    ``llm_path`` (``AutoTokenizer`` of the checkpoint), or ``caption_corpus`` (a new
    word-level vocabulary, :func:`~mta_plugin.reference.tokenizer.build_word_tokenizer`).

    Args:
        preset_name: ``"demo"`` or ``"paper"``.
        tokenizer: tokenizer object or tokenizer folder.
        caption_corpus: captions to train a word-level tokenizer on.
        **overrides: any key of :func:`preset` (e.g. ``num_queries=300``).

    Returns:
        The model, with ``build_config`` (the flat config) set for :func:`save_reference_stack`.

    Raises:
        MTAConfigError: for an unknown key or when no tokenizer source is given.

    Example:
        >>> model = build_reference_stack("demo", caption_corpus=["a car is parked ."])
        >>> type(model.pts_bbox_head).__name__, len(model.caption_head.visual_blocks)
        ('BEVFormerLiteHead', 8)
    """
    cfg = preset(preset_name)
    unknown = sorted(set(overrides) - set(cfg))
    if unknown:
        raise MTAConfigError(f"Expected build config keys among {sorted(cfg)}, got unknown {unknown}")
    cfg.update(to_plain(overrides, strict=True, what="build config"))
    tok = _resolve_tokenizer(tokenizer, cfg["llm_path"], caption_corpus)
    model = TOD3CapLite(
        img_backbone=ImageBackbone(cfg["backbone_channels"], cfg["embed_dims"]),
        pts_bbox_head=_build_head(cfg),
        caption_head=_build_caption_head(cfg, tok),
        tokenizer=tok,
        captions_per_sample=cfg["captions_per_sample"],
        max_caption_tokens=cfg["max_caption_tokens"],
        box_input=cfg["box_input"],
        caption_sampling=cfg["caption_sampling"],
        num_predictions=cfg["num_predictions"],
        detection_coder=NMSFreeCoder(
            cfg["det_max_num"], cfg["det_score_threshold"], cfg["det_post_center_range"]
        ),
        oracle_colour=cfg["oracle_colour"],
    )
    model.build_config = cfg
    return model


def _resolve_tokenizer(tokenizer: Any, llm_path: str | None, corpus: Iterable[str] | None) -> Any:
    if tokenizer is not None:
        return load_tokenizer(tokenizer) if isinstance(tokenizer, (str, os.PathLike)) else tokenizer
    if llm_path is not None:
        return load_tokenizer(llm_path)
    if corpus is not None:
        return build_word_tokenizer(corpus)
    raise MTAConfigError(
        "Expected `tokenizer` (object or folder), `llm_path` or `caption_corpus` to be given, "
        "got none of them"
    )


def _build_head(cfg: dict[str, Any]) -> BEVFormerLiteHead:
    keys = (
        "num_classes", "embed_dims", "num_queries", "num_layers", "bev_h", "bev_w",
        "point_cloud_range", "num_points_in_pillar", "num_encoder_layers", "num_heads",
        "num_points", "ffn_dims", "reference_init", "bev_query_content",
        "loss_heatmap_weight",
    )
    return BEVFormerLiteHead(**{k: cfg[k] for k in keys})


def build_stack_llm(sizes: Mapping[str, Any], tokenizer: Any):
    """The in-code Llama of a stack with these preset sizes (``llm_*``, ``num_visual_tokens``,
    ``max_caption_tokens``): its context holds the visual prefix, a caption and 64 spare positions."""
    return build_small_llama(
        vocab_size=len(tokenizer),
        hidden_size=sizes["llm_hidden_size"],
        num_layers=sizes["llm_layers"],
        num_heads=sizes["llm_heads"],
        intermediate_size=sizes["llm_intermediate_size"],
        max_position_embeddings=sizes["num_visual_tokens"] + sizes["max_caption_tokens"] + 64,
        pad_token_id=tokenizer.pad_token_id,
        bos_token_id=tokenizer.bos_token_id,
        eos_token_id=tokenizer.eos_token_id,
    )


def _build_caption_head(cfg: dict[str, Any], tokenizer: Any) -> LLaMAAdapterCaptioner:
    base = load_llama(cfg["llm_path"]) if cfg["llm_path"] is not None else build_stack_llm(cfg, tokenizer)
    llm = apply_llama_adapter(base, cfg["adapter_layers"], cfg["adapter_len"])
    trainable = cfg["llm_trainable"]
    if trainable == "auto":
        trainable = "adapter" if cfg["llm_path"] is not None else "adapter+vocab"
    set_llm_trainable(llm, trainable)
    return LLaMAAdapterCaptioner(
        llm,
        bev_dims=cfg["embed_dims"],
        bev_h=cfg["bev_h"],
        bev_w=cfg["bev_w"],
        qformer_dim=cfg["qformer_dim"],
        qformer_heads=cfg["qformer_heads"],
        qformer_depth=cfg["qformer_depth"],
        bev_token_stride=cfg["bev_token_stride"],
        num_visual_tokens=cfg["num_visual_tokens"],
        object_token=cfg["object_token"],
        point_cloud_range=cfg["point_cloud_range"],
        num_facts=_num_facts(cfg),
        visual_injection=cfg["visual_injection"],
        adapter_layers=cfg["adapter_layers"],
        lift_channels=cfg["num_points_in_pillar"] * cfg["embed_dims"],
        image_channels=cfg["backbone_channels"][0],
        object_image_gradient=cfg["object_image_gradient"],
    )


def _num_facts(cfg: Mapping[str, Any]) -> int:
    """The caption head's oracle fact vocabulary: the paint colours with ``oracle_colour``, else none."""
    if not cfg["oracle_colour"]:
        return 0
    from mta_plugin.data.synthetic.paint import PAINT_NAMES

    return len(PAINT_NAMES)


def _saved_state(model: TOD3CapLite) -> dict[str, torch.Tensor]:
    """The state dict to save: everything, except the frozen base weights of a real LLM."""
    state = model.state_dict()
    if model.build_config.get("llm_path") is None:
        return state
    trainable = {name for name, p in model.named_parameters() if p.requires_grad}
    llm_prefix = "caption_head.llm."
    return {k: v for k, v in state.items() if not k.startswith(llm_prefix) or k in trainable}


def save_reference_stack(model: TOD3CapLite, directory: str | os.PathLike) -> Path:
    """Write ``config.json``, ``model.safetensors`` and ``tokenizer/`` to ``directory``.

    Every file is written through :mod:`mta_plugin._fileio` (atomic, fsynced, umask modes).

    Raises:
        MTAConfigError: if ``model`` was not built by :func:`build_reference_stack`.
    """
    from safetensors.torch import save_file

    if not isinstance(getattr(model, "build_config", None), dict):
        raise MTAConfigError(
            "Expected `model` to be built by build_reference_stack (it has no `build_config`)"
        )
    target = Path(directory)
    target.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().cpu() for k, v in _saved_state(model).items()}
    with atomic_path(target / "model.safetensors") as tmp:
        save_file(state, str(tmp))
    atomic_write_text(target / "config.json", json.dumps(model.build_config, indent=2, sort_keys=True))
    save_tokenizer(model.tokenizer, target / "tokenizer")
    return target


def load_reference_stack(directory: str | os.PathLike, map_location: str = "cpu") -> TOD3CapLite:
    """Rebuild a model saved by :func:`save_reference_stack` (same config, vocabulary, weights).

    Raises:
        DataFormatError: if a file is missing or the weights do not fit the config.
    """
    from safetensors.torch import load_file

    folder = Path(directory)
    for name in ("config.json", "model.safetensors", "tokenizer"):
        if not (folder / name).exists():
            raise DataFormatError(f"Expected `{folder / name}` to exist in the model directory")
    try:
        cfg = json.loads((folder / "config.json").read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise DataFormatError(f"Expected `{folder / 'config.json'}` to be JSON, got: {err}") from err
    model = build_reference_stack(tokenizer=folder / "tokenizer", **cfg)
    state = load_file(str(folder / "model.safetensors"), device=map_location)
    result = model.load_state_dict(state, strict=False)
    expected_missing = set(model.state_dict()) - set(_saved_state(model))
    missing = set(result.missing_keys) - expected_missing
    if missing or result.unexpected_keys:
        raise DataFormatError(
            f"Expected `{folder / 'model.safetensors'}` to match its config, got missing "
            f"{sorted(missing)[:5]} and unexpected {sorted(result.unexpected_keys)[:5]}"
        )
    return model
