"""A Hugging Face CLIP text encoder (the paper's choice of ``T`` for BLA)."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from mta_plugin.errors import MTAConfigError, MTAError, MTAWarning
from mta_plugin.text._io import check_captions, preview
from mta_plugin.text.protocol import check_embeddings

CLIP_INSTALL = "pip install transformers"


@contextlib.contextmanager
def _quiet_transformers() -> Iterator[None]:
    """Silence transformers' load report while loading a full CLIP checkpoint.

    Loading only the text tower of a CLIPModel checkpoint reports every vision
    weight as "unexpected"; missing text weights are checked explicitly instead.
    """
    from transformers.utils import logging as hf_logging

    previous = hf_logging.get_verbosity()
    hf_logging.set_verbosity_error()
    try:
        yield
    finally:
        hf_logging.set_verbosity(previous)


def state_dict_sha256(module: torch.nn.Module) -> str:
    """Hex SHA-256 over a module's state_dict: names, dtypes, shapes and raw bytes.

    Example:
        >>> a, b = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
        >>> _ = b.load_state_dict(a.state_dict())
        >>> state_dict_sha256(a) == state_dict_sha256(b)
        True
    """
    hasher = hashlib.sha256()
    for name, tensor in sorted(module.state_dict().items()):
        flat = tensor.detach().cpu().contiguous().reshape(-1)
        hasher.update(f"{name}|{flat.dtype}|{list(tensor.shape)}|".encode())
        hasher.update(flat.view(torch.uint8).numpy().tobytes())
    return hasher.hexdigest()


def _tokenizer_sha256(tokenizer: Any) -> str:
    vocab = sorted(tokenizer.get_vocab().items())
    return hashlib.sha256(json.dumps(vocab, ensure_ascii=False).encode("utf-8")).hexdigest()


class HFCLIPTextEncoder:
    """Frozen CLIP text tower (``CLIPTextModelWithProjection``) from a local folder or hub id.

    The output is ``text_embeds``: the final-layer-norm hidden state at the
    end-of-text token, passed through the text projection (``projection_dim``
    values, 512 for ViT-B CLIP), optionally L2-normalised (CLIP compares
    normalised embeddings). Works with text-only checkpoints and with full
    ``CLIPModel`` checkpoints (the vision tower is ignored). Weights are frozen
    (``requires_grad=False``, eval mode) and loaded eagerly in float32.

    Captions longer than ``max_length`` tokens (default: the model's position
    limit, 77 for CLIP) are truncated with one :class:`MTAWarning` per call that
    truncates, or rejected when ``truncate=False``.

    The ``identity`` is ``hf-clip:<name>:<sha256[:16]>:<l2|raw>:max<max_length>``,
    the hash taken over the loaded text weights and the tokenizer vocabulary.

    Args:
        name_or_path: Local model folder or hub id (``openai/clip-vit-base-patch32``).
        normalize: L2-normalise the projected embeddings.
        max_length: Token limit including start/end tokens; at most the model's
            ``max_position_embeddings``.
        truncate: Truncate long captions (warn) instead of raising.
        batch_size: Captions per forward pass.
        device: Torch device the model runs on; outputs are always on CPU.
        local_files_only: Never contact the hub (default); set False to allow a
            download where a hub is reachable.
        revision: Hub revision (branch, tag or commit) for a hub id.

    Raises:
        ModuleNotFoundError: transformers is missing.
        MTAConfigError: The model cannot be loaded, lacks text weights, or an
            argument is out of range.
    """

    def __init__(
        self,
        name_or_path: str | os.PathLike[str],
        *,
        normalize: bool = True,
        max_length: int | None = None,
        truncate: bool = True,
        batch_size: int = 64,
        device: str = "cpu",
        local_files_only: bool = True,
        revision: str | None = None,
    ) -> None:
        if not isinstance(batch_size, int) or batch_size < 1:
            raise MTAConfigError(f"Expected `batch_size` to be a positive int, got {batch_size!r}")
        source = str(name_or_path)
        self._tokenizer, self._model = self._load(source, local_files_only, revision)
        limit = int(self._model.config.max_position_embeddings)
        if max_length is None:
            max_length = limit
        if not isinstance(max_length, int) or not 3 <= max_length <= limit:
            raise MTAConfigError(
                f"Expected `max_length` to be an int in [3, {limit}] (the model's "
                f"max_position_embeddings), got {max_length!r}"
            )
        self._max_length = max_length
        self._truncate = bool(truncate)
        self._normalize = bool(normalize)
        self._batch_size = batch_size
        self._device = torch.device(device)
        self._dim = int(self._model.text_projection.out_features)
        digest = hashlib.sha256(
            (state_dict_sha256(self._model) + _tokenizer_sha256(self._tokenizer)).encode()
        ).hexdigest()
        name = Path(source).name if os.path.isdir(source) else source
        norm = "l2" if self._normalize else "raw"
        self._identity = f"hf-clip:{name}:{digest[:16]}:{norm}:max{max_length}"
        self._model.to(self._device)

    @staticmethod
    def _load(source: str, local_files_only: bool, revision: str | None) -> tuple[Any, Any]:
        try:
            from transformers import AutoConfig, AutoTokenizer, CLIPTextModelWithProjection
        except ImportError as error:
            raise ModuleNotFoundError(
                f"HFCLIPTextEncoder needs `transformers`; install it with `{CLIP_INSTALL}`"
            ) from error
        options: dict[str, Any] = {"local_files_only": local_files_only, "revision": revision}
        try:
            config = AutoConfig.from_pretrained(source, **options)
            if getattr(config, "model_type", None) == "clip":
                # A full CLIPModel checkpoint keeps projection_dim at the top level.
                text_config = config.text_config
                text_config.projection_dim = config.projection_dim
                config = text_config
            tokenizer = AutoTokenizer.from_pretrained(source, **options)
            with _quiet_transformers():
                model, info = CLIPTextModelWithProjection.from_pretrained(
                    source, config=config, dtype=torch.float32, output_loading_info=True, **options
                )
        except (OSError, ValueError, KeyError, RuntimeError) as error:
            raise MTAConfigError(
                f"Expected `name_or_path` to be a local folder or cached hub id of a CLIP "
                f"model with a tokenizer, got {source!r}: {error}"
            ) from error
        missing = sorted(info.get("missing_keys", ()))
        if missing:
            raise MTAConfigError(
                f"Expected the checkpoint {source!r} to hold the CLIP text tower and its "
                f"projection, got {len(missing)} missing weights: {preview(missing)}"
            )
        model.eval()
        for parameter in model.parameters():
            parameter.requires_grad_(False)
        return tokenizer, model

    @property
    def identity(self) -> str:
        """``hf-clip:<name>:<sha256 of weights + vocab>[:16]:<l2|raw>:max<max_length>``."""
        return self._identity

    @property
    def dim(self) -> int:
        """Size of ``text_embeds`` (the config's ``projection_dim``)."""
        return self._dim

    @property
    def max_length(self) -> int:
        """Token limit, start and end tokens included."""
        return self._max_length

    def _check_lengths(self, captions: list[str]) -> None:
        lengths = [len(ids) for ids in self._tokenizer(captions, truncation=False)["input_ids"]]
        long = [caption for caption, n in zip(captions, lengths) if n > self._max_length]
        if not long:
            return
        message = (
            f"{len(long)} of {len(captions)} captions exceed `max_length`={self._max_length} "
            f"tokens for text encoder `{self._identity}`: {preview(long)}"
        )
        if not self._truncate:
            raise MTAError(f"Expected captions of at most {self._max_length} tokens, got {message}")
        warnings.warn(f"Truncating: {message}", MTAWarning, stacklevel=3)

    def encode(self, captions: Sequence[str]) -> torch.Tensor:
        """Embed ``captions``; returns a float32 CPU tensor ``[len(captions), dim]``."""
        captions = check_captions(captions)
        if not captions:
            return torch.zeros(0, self._dim)
        self._check_lengths(captions)
        rows = []
        with torch.no_grad():
            for start in range(0, len(captions), self._batch_size):
                batch = self._tokenizer(
                    captions[start : start + self._batch_size],
                    padding=True,
                    truncation=True,
                    max_length=self._max_length,
                    return_tensors="pt",
                ).to(self._device)
                embeds = self._model(
                    input_ids=batch["input_ids"], attention_mask=batch["attention_mask"]
                ).text_embeds.float()
                if self._normalize:
                    embeds = F.normalize(embeds, p=2.0, dim=1)
                rows.append(embeds.cpu())
        return check_embeddings(torch.cat(rows), len(captions), self._dim, self._identity)

    def __repr__(self) -> str:
        return f"HFCLIPTextEncoder(identity={self._identity!r}, device={str(self._device)!r})"
