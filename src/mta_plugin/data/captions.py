"""Read TOD3Cap object captions (``final_caption_bbox_token.json``) without ever crashing on gaps.

The file is a JSON object keyed by nuScenes ``sample_annotation`` token; each value is a record
with ``final_caption`` and the sub-captions of :data:`SUB_CAPTION_FIELDS`. The released file
has annotations without a record and records without ``final_caption`` (users hit
``KeyError: 'final_caption'`` in TOD3Cap's loader). Here both fall back to a configurable
caption, are counted per cause, and are reported with one :class:`~mta_plugin.errors.MTAWarning`
per dataset. A malformed *file* (bad JSON, wrong types) is an error, not a gap.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mta_plugin.data._io import load_json
from mta_plugin.errors import DataFormatError, MTAWarning

DEFAULT_CAPTIONS_FILE = "final_caption_bbox_token.json"
"""TOD3Cap's caption file name."""

DEFAULT_FALLBACK_CAPTION = "The object is ignored"
"""Caption used by TOD3Cap for objects without a caption."""

FINAL_CAPTION_FIELD = "final_caption"
SUB_CAPTION_FIELDS: tuple[str, ...] = (
    "attribute_caption",
    "depth_caption",
    "localization_caption",
    "motion_caption",
    "map_caption",
)
"""The five TOD3Cap sub-captions of a record, next to ``final_caption``."""


@dataclass
class CaptionStats:
    """Counts of caption look-ups.

    Attributes:
        total: Objects looked up.
        missing_record: Objects whose token has no record in the file.
        missing_final_caption: Objects whose record has no (or an empty/null) ``final_caption``.
    """

    total: int = 0
    missing_record: int = 0
    missing_final_caption: int = 0

    @property
    def num_fallbacks(self) -> int:
        """Objects that got the fallback caption."""
        return self.missing_record + self.missing_final_caption

    def summary(self, fallback: str, where: str) -> str:
        """A one-line human summary, e.g. for a warning."""
        return (
            f"Captions{where}: {self.num_fallbacks} of {self.total} objects use the fallback "
            f"caption {fallback!r} ({self.missing_record} without a record, "
            f"{self.missing_final_caption} with a record lacking `{FINAL_CAPTION_FIELD}`)"
        )


def _check_records(data: Any, path: Path | None) -> dict[str, dict[str, Any]]:
    where = f"`{path}`" if path is not None else "the captions mapping"
    if not isinstance(data, Mapping):
        raise DataFormatError(
            f"Expected {where} to be a JSON object keyed by sample_annotation token, "
            f"got {type(data).__name__}"
        )
    for token, record in data.items():
        if not isinstance(record, Mapping):
            raise DataFormatError(
                f"Expected record {token!r} in {where} to be a JSON object with "
                f"`{FINAL_CAPTION_FIELD}`, got {type(record).__name__}: {str(record)[:60]!r}"
            )
        for key in (FINAL_CAPTION_FIELD, *SUB_CAPTION_FIELDS):
            value = record.get(key)
            if value is not None and not isinstance(value, str):
                raise DataFormatError(
                    f"Expected `{key}` of record {token!r} in {where} to be a string, "
                    f"got {type(value).__name__}: {str(value)[:60]!r}"
                )
    return dict(data)


class CaptionTable:
    """Captions keyed by ``sample_annotation`` token, with a counted fallback.

    Args:
        records: Token -> record mapping (the decoded JSON).
        fallback: Caption for objects without a usable ``final_caption``.
        path: Where the records came from, for messages.

    Raises:
        DataFormatError: If ``records`` is not a mapping of records with string captions.

    Example:
        >>> table = CaptionTable({"a" * 32: {"final_caption": "A parked car."}, "b" * 32: {}})
        >>> captions, stats = table.final_captions(["a" * 32, "b" * 32, "c" * 32])
        >>> captions
        ['A parked car.', 'The object is ignored', 'The object is ignored']
        >>> stats.missing_record, stats.missing_final_caption
        (1, 1)
    """

    def __init__(
        self,
        records: Mapping[str, Any],
        fallback: str = DEFAULT_FALLBACK_CAPTION,
        path: Path | None = None,
    ) -> None:
        if not isinstance(fallback, str) or not fallback.strip():
            raise DataFormatError(f"Expected `fallback` to be a non-empty string, got {fallback!r}")
        self.path = path
        self.fallback = fallback
        self._records = _check_records(records, path)

    @classmethod
    def from_file(
        cls, path: str | os.PathLike[str], fallback: str = DEFAULT_FALLBACK_CAPTION
    ) -> CaptionTable:
        """Load ``final_caption_bbox_token.json`` (or a file of the same format)."""
        path = Path(path)
        return cls(load_json(path, what="TOD3Cap captions file"), fallback=fallback, path=path)

    def __len__(self) -> int:
        return len(self._records)

    def __contains__(self, token: object) -> bool:
        return token in self._records

    def record(self, token: str) -> dict[str, Any] | None:
        """The raw record of ``token`` (all sub-captions), or ``None``."""
        return self._records.get(token)

    def unknown_tokens(self, is_known: Callable[[str], bool]) -> list[str]:
        """Tokens of records that name no known ``sample_annotation`` (in file order).

        Args:
            is_known: Whether a token is a sample_annotation of the dataset, e.g.
                ``lambda t: tables.has("sample_annotation", t)``.
        """
        return [token for token in self._records if not is_known(token)]

    def final_caption(self, token: str, stats: CaptionStats | None = None) -> str:
        """``final_caption`` of ``token`` or the fallback; counts the cause in ``stats``."""
        if stats is not None:
            stats.total += 1
        record = self._records.get(token)
        if record is None:
            if stats is not None:
                stats.missing_record += 1
            return self.fallback
        caption = record.get(FINAL_CAPTION_FIELD)
        if not caption or not caption.strip():
            if stats is not None:
                stats.missing_final_caption += 1
            return self.fallback
        return caption

    def final_captions(
        self, tokens: Iterable[str], stats: CaptionStats | None = None
    ) -> tuple[list[str], CaptionStats]:
        """Captions of many tokens and the counts (added to ``stats`` when given)."""
        stats = stats if stats is not None else CaptionStats()
        return [self.final_caption(t, stats) for t in tokens], stats


def warn_fallbacks(stats: CaptionStats, fallback: str, where: str = "") -> None:
    """Emit one :class:`MTAWarning` summarising fallbacks; silent when there are none."""
    if stats.num_fallbacks:
        warnings.warn(stats.summary(fallback, where), MTAWarning, stacklevel=3)
