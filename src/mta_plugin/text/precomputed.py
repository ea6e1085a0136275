"""User-supplied caption embeddings, looked up instead of computed."""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mta_plugin.errors import DataFormatError, MTAConfigError
from mta_plugin.text._io import check_captions, preview
from mta_plugin.text.protocol import check_embeddings

EMBEDDINGS_KEY = "embeddings"


class MissingEmbeddingError(DataFormatError):
    """Captions were requested that the precomputed embeddings do not contain."""


def _load_matrix(path: Path) -> torch.Tensor:
    """Read the [n, dim] matrix of a .safetensors or .npy file (never unpickles)."""
    if not path.is_file():
        raise DataFormatError(f"Expected `path` to be an existing file, got {str(path)!r}")
    suffix = path.suffix.lower()
    try:
        if suffix == ".safetensors":
            from safetensors.torch import load_file

            tensors = load_file(str(path))
            if EMBEDDINGS_KEY in tensors:
                matrix = tensors[EMBEDDINGS_KEY]
            elif len(tensors) == 1:
                matrix = next(iter(tensors.values()))
            else:
                raise DataFormatError(
                    f"Expected {str(path)!r} to hold one tensor or a tensor named "
                    f"{EMBEDDINGS_KEY!r}, got {sorted(tensors)}"
                )
        elif suffix == ".npy":
            array = np.load(path, allow_pickle=False)
            if not np.issubdtype(array.dtype, np.number):
                raise DataFormatError(
                    f"Expected {str(path)!r} to hold a numeric array, got dtype {array.dtype}"
                )
            matrix = torch.from_numpy(np.ascontiguousarray(array, dtype=np.float32))
        else:
            raise DataFormatError(
                f"Expected `path` to end in .safetensors or .npy, got {str(path)!r}"
            )
    except DataFormatError:
        raise
    except Exception as error:  # safetensors / numpy raise their own types for bad files
        raise DataFormatError(
            f"Expected {str(path)!r} to be a readable embeddings file, got {error}"
        ) from error
    if matrix.ndim != 2 or matrix.shape[0] == 0 or matrix.shape[1] == 0:
        raise DataFormatError(
            f"Expected {str(path)!r} to hold a non-empty 2-D matrix [n, dim], "
            f"got shape {list(matrix.shape)}"
        )
    if not matrix.is_floating_point():
        matrix = matrix.to(torch.float32)
    return matrix


def _load_captions(path: Path, rows: int) -> list[str]:
    try:
        captions = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as error:
        raise DataFormatError(
            f"Expected `captions_path` {str(path)!r} to be a readable JSON file, got {error}"
        ) from error
    if not isinstance(captions, list) or not all(isinstance(c, str) for c in captions):
        raise DataFormatError(
            f"Expected {str(path)!r} to hold a JSON list of caption strings, "
            f"got {type(captions).__name__}"
        )
    if len(captions) != rows:
        raise DataFormatError(
            f"Expected {str(path)!r} to list one caption per embedding row ({rows}), "
            f"got {len(captions)} captions"
        )
    return captions


def _from_mapping(embeddings: Mapping[str, Any]) -> tuple[list[str], torch.Tensor]:
    if not isinstance(embeddings, Mapping) or not embeddings:
        what = "an empty mapping" if isinstance(embeddings, Mapping) else type(embeddings).__name__
        raise MTAConfigError(
            f"Expected `embeddings` to be a non-empty mapping caption -> vector, got {what}"
        )
    captions = check_captions(list(embeddings.keys()), "embeddings keys")
    rows = [torch.as_tensor(np.asarray(v, dtype=np.float32)) for v in embeddings.values()]
    width = rows[0].shape
    for caption, row in zip(captions, rows):
        if row.ndim != 1 or row.shape != width or row.numel() == 0:
            raise DataFormatError(
                f"Expected every vector in `embeddings` to be 1-D of shape {list(width)}, "
                f"got {list(row.shape)} for caption {caption[:60]!r}"
            )
    return captions, torch.stack(rows)


class PrecomputedTextEmbeddings:
    """Caption embeddings the user computed elsewhere, served through the encoder protocol.

    Sources (exactly one):

    * ``path``: a ``.safetensors`` file (one tensor, or a tensor named
      ``"embeddings"``) or a ``.npy`` file (loaded with ``allow_pickle=False``)
      holding a ``[n, dim]`` matrix, plus ``captions_path``: a JSON list of the
      ``n`` captions, row ``i`` embedding caption ``i``. ``captions_path``
      defaults to ``captions.json`` next to ``path``.
    * ``embeddings``: an in-memory mapping caption -> vector.

    A caption listed twice must have identical vectors. Lookup is by exact
    text. ``identity`` is ``precomputed:<sha256[:16]>`` over the sorted
    (caption, float32 vector) pairs, so the same table from a file or a dict
    gets the same identity.

    Args:
        path: Embeddings file (.safetensors or .npy).
        captions_path: JSON list of captions matching the rows of ``path``.
        embeddings: In-memory mapping caption -> vector instead of files.

    Raises:
        MTAConfigError: Neither or both sources are given.
        DataFormatError: A file is missing or malformed, shapes disagree, a
            vector is not finite, or a duplicate caption has two vectors.

    Example:
        >>> table = PrecomputedTextEmbeddings(embeddings={"a car": [1.0, 0.0], "a bus": [0.0, 1.0]})
        >>> table.encode(["a bus", "a car"]).tolist()
        [[0.0, 1.0], [1.0, 0.0]]
    """

    def __init__(
        self,
        path: str | os.PathLike[str] | None = None,
        captions_path: str | os.PathLike[str] | None = None,
        *,
        embeddings: Mapping[str, Any] | None = None,
    ) -> None:
        if (path is None) == (embeddings is None):
            raise MTAConfigError(
                "Expected exactly one of `path` (with `captions_path`) or `embeddings`, got "
                + ("both" if path is not None else "neither")
            )
        if embeddings is not None:
            if captions_path is not None:
                raise MTAConfigError("Expected `captions_path` only together with `path`")
            captions, matrix = _from_mapping(embeddings)
            self._source = "in-memory mapping"
        else:
            path = Path(path)  # type: ignore[arg-type]
            captions_file = (
                path.parent / "captions.json" if captions_path is None else Path(captions_path)
            )
            matrix = _load_matrix(path)
            captions = _load_captions(captions_file, matrix.shape[0])
            self._source = str(path)
        matrix = check_embeddings(matrix, matrix.shape[0], matrix.shape[1], self._source)
        self._rows = self._index(captions, matrix)
        self._matrix = matrix
        self._dim = int(matrix.shape[1])
        self._identity = f"precomputed:{self._digest()[:16]}"

    def _index(self, captions: list[str], matrix: torch.Tensor) -> dict[str, int]:
        rows: dict[str, int] = {}
        for index, caption in enumerate(captions):
            first = rows.setdefault(caption, index)
            if first != index and not torch.equal(matrix[first], matrix[index]):
                raise DataFormatError(
                    f"Expected each caption of {self._source} to have one vector, got rows "
                    f"{first} and {index} differing for caption {caption[:60]!r}"
                )
        return rows

    def _digest(self) -> str:
        hasher = hashlib.sha256()
        for caption in sorted(self._rows):
            encoded = caption.encode("utf-8", "surrogatepass")
            hasher.update(len(encoded).to_bytes(8, "little") + encoded)
            hasher.update(self._matrix[self._rows[caption]].numpy().tobytes())
        return hasher.hexdigest()

    @property
    def identity(self) -> str:
        """``precomputed:<sha256 of the (caption, vector) table>[:16]``."""
        return self._identity

    @property
    def batch_invariant(self) -> bool:
        """A row is a table lookup, the same whatever else is looked up with it.

        A subclass that overrides ``encode`` loses the claim unless it restates it.
        """
        return type(self).encode is PrecomputedTextEmbeddings.encode

    @property
    def dim(self) -> int:
        """Length of one vector."""
        return self._dim

    @property
    def captions(self) -> list[str]:
        """The distinct captions available, in first-seen order."""
        return list(self._rows)

    def __len__(self) -> int:
        return len(self._rows)

    def __contains__(self, caption: object) -> bool:
        return caption in self._rows

    def encode(self, captions: Sequence[str]) -> torch.Tensor:
        """Look up ``captions``; returns a float32 CPU tensor ``[len(captions), dim]``.

        Raises:
            MissingEmbeddingError: Some captions are not in the table (the message
                gives their count and the first few).
        """
        captions = check_captions(captions)
        missing = list(dict.fromkeys(c for c in captions if c not in self._rows))
        if missing:
            raise MissingEmbeddingError(
                f"Expected every caption to have a precomputed embedding in {self._source}, "
                f"got {len(missing)} missing: {preview(missing)}"
            )
        index = torch.tensor([self._rows[c] for c in captions], dtype=torch.long)
        return self._matrix.index_select(0, index)

    def __repr__(self) -> str:
        return (
            f"PrecomputedTextEmbeddings(identity={self._identity!r}, captions={len(self)}, "
            f"dim={self._dim}, source={self._source!r})"
        )
