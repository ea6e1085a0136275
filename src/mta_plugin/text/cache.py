"""On-disk cache of caption embeddings, shared by steps, epochs, runs and DDP ranks.

Layout under ``root``::

    root/
      <label>-<sha256(identity)[:16]>/       one namespace per encoder identity
        namespace.json                        {"identity": ..., "dim": ..., "format": ...}
        shards/
          <time_ns>-<pid>-<rand>.safetensors  float32 tensor "embeddings" [rows, dim]
          <time_ns>-<pid>-<rand>.json         index: keys, captions, rows, bytes, sha256

Each caption's key is ``caption_key(identity, caption)``, the SHA-256 of the
encoder identity and the exact caption text (no normalisation: ``"a car"`` and
``"a car "`` are two entries).

Filling. Misses are encoded in sorted order and flushed to disk every
``chunk_size`` captions (one shard per chunk), so a process killed while
warming loses at most the chunk it was encoding, and a rerun encodes only
what is still missing. Each caption is encoded *on its own* (a batch of one)
unless the encoder declares ``batch_invariant = True``: a transformer's last
bits depend on the other captions of its batch (padding length, kernel
blocking), so encoding alone is the only way the embedding of a caption is
the same whichever way the cache is filled (``mta-cache-text`` over
train+val, ``mta-train``'s warm-up over train, ``MTACallback(warm_captions=...)``,
or a training step meeting an uncached caption). Cold and warm caches
therefore give bitwise-equal BLA targets. ``exact=False`` batches misses
instead (faster on a GPU, equal only to about 1e-7).

Concurrency. Files are immutable once written, and every file is written
atomically (temporary file + ``os.replace``). A shard's ``.json`` index is
written *after* its ``.safetensors`` file and is the commit point: readers
only look at committed shards, so they never see a half-written file. Writers
never modify or append to a shared file, so any number of processes can read
and write one cache directory without locks. Two ranks that miss the same
caption at the same moment both encode it; the duplicate is harmless (the
shard whose name sorts first wins, in every process). Before encoding a miss,
a cache re-lists the shard folder, so captions another rank has written since
are read, not re-encoded.

Corruption. The index stores the shard's byte size and SHA-256, checked when
the shard is first read, so a truncated or altered shard is always detected.
With ``on_corrupt="raise"`` (default) the cache raises :class:`DataFormatError`
naming the file. With ``on_corrupt="reencode"`` it warns
(:class:`MTAWarning`), renames the shard pair to ``*.corrupt`` (out of every
process's way), counts it in ``stats.corrupt_shards`` and encodes its captions
again when they are requested.

Encoder identity. Each identity has its own namespace folder, so one ``root``
can serve several encoders and an embedding is never returned for an encoder
other than the one that computed it. ``namespace.json`` and every shard index
record the full identity and dimension; a mismatch (files copied between
namespaces, or ``root`` pointed at a namespace folder) raises
:class:`DataFormatError` and is never silently mixed.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import secrets
import threading
import time
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch

from mta_plugin._fileio import TEMP_PREFIX, atomic_write_bytes, atomic_write_json
from mta_plugin.errors import DataFormatError, MTAConfigError, MTAWarning
from mta_plugin.text._io import check_captions
from mta_plugin.text.protocol import TextEncoder, check_embeddings, is_batch_invariant

CACHE_FORMAT = "mta_plugin.caption_embedding_cache"
CACHE_VERSION = 1
NAMESPACE_FILE = "namespace.json"
SHARD_FOLDER = "shards"
_TENSOR_KEY = "embeddings"
_STALE_SECONDS = 3600.0
DEFAULT_CHUNK_SIZE = 256
"""Captions encoded between two flushes to disk: at most this many are lost to a kill."""


_META_JSON: dict[str, Any] = {"strict": True, "indent": 1, "sort_keys": True, "ensure_ascii": False}
"""How cache metadata (``namespace.json``, shard indices) is written: UTF-8, sorted keys, finite numbers only."""


def caption_key(identity: str, caption: str) -> str:
    """Hex SHA-256 key of one caption under one encoder identity.

    Example:
        >>> len(caption_key("minilm-l6-v2:abc", "a red car"))
        64
        >>> caption_key("a", "bc") == caption_key("ab", "c")
        False
    """
    ident = identity.encode("utf-8", "surrogatepass")
    text = caption.encode("utf-8", "surrogatepass")
    return hashlib.sha256(len(ident).to_bytes(8, "little") + ident + text).hexdigest()


def namespace_name(identity: str) -> str:
    """Folder name of an identity's namespace: a readable label plus a hash of the identity."""
    label = re.sub(r"[^A-Za-z0-9._-]+", "-", identity.split(":", 1)[0]).strip("-.")[:32]
    digest = hashlib.sha256(identity.encode("utf-8", "surrogatepass")).hexdigest()[:16]
    return f"{label or 'encoder'}-{digest}"


@dataclass
class CacheStats:
    """Counters of one :class:`CaptionEmbeddingCache` object (not of the directory).

    Attributes:
        lookups: Captions requested through ``get`` (every occurrence).
        hits: Lookups served without encoding: found in memory or on disk, or a
            repeat of a caption already encoded within the same call.
        misses: ``lookups - hits``: distinct captions ``get`` had to encode.
        encoded: Captions passed to the encoder (``get`` and ``warm``).
        shards_written: Shard files this object committed.
        shards_loaded: Shard files this object read and verified.
        corrupt_shards: Shards found corrupt and set aside (``on_corrupt="reencode"``).
    """

    lookups: int = 0
    hits: int = 0
    misses: int = 0
    encoded: int = 0
    shards_written: int = 0
    shards_loaded: int = 0
    corrupt_shards: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counters as a plain dict (for loggers)."""
        return asdict(self)


@dataclass
class _Shard:
    stem: str
    keys: list[str]
    captions: list[str]
    sha256: str
    size: int
    on_disk: bool = True
    tensor: torch.Tensor | None = field(default=None, repr=False)


class _NullBar:
    def update(self, count: int) -> None:
        del count

    def close(self) -> None:
        pass


def _progress_bar(total: int, enabled: bool) -> Any:
    if not enabled or total == 0:
        return _NullBar()
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm is optional: no bar, no complaint
        return _NullBar()
    return tqdm(total=total, desc="Encoding captions", unit="caption")


def _check_positive(name: str, value: Any) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise MTAConfigError(f"Expected `{name}` to be a positive int, got {value!r}")


class CaptionEmbeddingCache:
    """Caption -> embedding cache on disk, in front of a frozen :class:`TextEncoder`.

    Each distinct caption is encoded once, ever, per encoder identity: across
    steps and epochs (in-memory index), across runs (shards on disk) and
    across DDP ranks sharing the directory. The cache itself follows the
    :class:`TextEncoder` protocol (``identity``, ``dim``, ``encode``), so it can
    stand wherever an encoder is expected. It is a plain object, not an
    ``nn.Module``: nothing of it enters a model's ``state_dict``.

    Args:
        root: Cache root folder (created if missing); one namespace folder per
            encoder identity lives inside it.
        encoder: The frozen encoder computing the misses.
        batch_size: Captions per ``encoder.encode`` call for a batch-invariant
            encoder, or with ``exact=False``.
        max_shard_rows: Rows per shard file at most (``compact`` merges up to it).
        chunk_size: Captions encoded between two flushes to disk (one shard per
            chunk, at most ``max_shard_rows``): a killed fill loses at most one chunk.
        exact: Encode each caption alone unless the encoder is batch-invariant, so
            its embedding never depends on the captions it was filled with.
        on_corrupt: ``"raise"`` a :class:`DataFormatError` naming a corrupt
            shard, or ``"reencode"`` its captions after setting it aside.

    Raises:
        MTAConfigError: ``encoder`` does not follow the protocol, or an argument
            is out of range.
        DataFormatError: The namespace on disk belongs to another identity or
            dimension, or ``root`` is itself a namespace folder.

    Example:
        >>> import tempfile
        >>> from mta_plugin.text import HashingTextEncoder
        >>> cache = CaptionEmbeddingCache(tempfile.mkdtemp(), HashingTextEncoder(dim=8))
        >>> cache.get(["a car", "a bus", "a car"]).shape
        torch.Size([3, 8])
        >>> cache.stats.encoded, cache.stats.hits
        (2, 1)
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        encoder: TextEncoder,
        *,
        batch_size: int = 256,
        max_shard_rows: int = 8192,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        exact: bool = True,
        on_corrupt: Literal["raise", "reencode"] = "raise",
    ) -> None:
        self._check_arguments(encoder, batch_size, max_shard_rows, on_corrupt)
        _check_positive("chunk_size", chunk_size)
        if not isinstance(exact, bool):
            raise MTAConfigError(f"Expected `exact` to be a bool, got {exact!r}")
        self._root = Path(root)
        self._encoder = encoder
        self._identity = str(encoder.identity)
        self._dim = int(encoder.dim)
        self._batch_size = batch_size
        self._max_shard_rows = max_shard_rows
        self._chunk_size = min(chunk_size, max_shard_rows)
        self._exact = exact
        self._on_corrupt = on_corrupt
        self._directory = self._root / namespace_name(self._identity)
        self._shard_dir = self._directory / SHARD_FOLDER
        self._shards: dict[str, _Shard] = {}
        self._index: dict[str, tuple[str, int]] = {}
        self._set_aside: set[str] = set()
        self._write_failed = False
        self._lock = threading.RLock()
        self.stats = CacheStats()
        self._open_namespace()
        self._refresh()

    @staticmethod
    def _check_arguments(
        encoder: Any, batch_size: Any, max_shard_rows: Any, on_corrupt: Any
    ) -> None:
        if not isinstance(encoder, TextEncoder):
            raise MTAConfigError(
                "Expected `encoder` to follow the TextEncoder protocol (`identity`, `dim`, "
                f"`encode`), got {type(encoder).__name__}"
            )
        if not isinstance(encoder.identity, str) or not encoder.identity:
            raise MTAConfigError(
                f"Expected `encoder.identity` to be a non-empty str, got {encoder.identity!r}"
            )
        if not isinstance(encoder.dim, int) or encoder.dim < 1:
            raise MTAConfigError(
                f"Expected `encoder.dim` to be a positive int, got {encoder.dim!r}"
            )
        _check_positive("batch_size", batch_size)
        _check_positive("max_shard_rows", max_shard_rows)
        if on_corrupt not in ("raise", "reencode"):
            raise MTAConfigError(
                f"Expected `on_corrupt` to be one of 'raise', 'reencode', got {on_corrupt!r}"
            )

    # -- public API ---------------------------------------------------------------------------

    @property
    def identity(self) -> str:
        """The encoder's identity (the cache's namespace)."""
        return self._identity

    @property
    def dim(self) -> int:
        """Embedding size."""
        return self._dim

    @property
    def batch_invariant(self) -> bool:
        """Whether an embedding is independent of the captions it is requested with."""
        return self._exact or is_batch_invariant(self._encoder)

    @property
    def encoder(self) -> TextEncoder:
        """The wrapped encoder."""
        return self._encoder

    @property
    def directory(self) -> Path:
        """This identity's namespace folder under ``root``."""
        return self._directory

    def __len__(self) -> int:
        """Distinct captions this object knows to be cached (after its last directory scan)."""
        return len(self._index)

    def __contains__(self, caption: object) -> bool:
        return isinstance(caption, str) and caption_key(self._identity, caption) in self._index

    def get(self, captions: Sequence[str]) -> torch.Tensor:
        """Embeddings of ``captions``, one row each, in order: float32 CPU ``[n, dim]``.

        Cached captions are read; the distinct misses are encoded in sorted order
        (see the module docstring), written as new shards and remembered.
        """
        captions = check_captions(captions)
        if not captions:
            return torch.zeros(0, self._dim)
        with self._lock:
            keys = [caption_key(self._identity, caption) for caption in captions]
            missing = self._resolve(keys)
            self.stats.lookups += len(keys)
            self.stats.misses += len(missing)
            self.stats.hits += len(keys) - len(missing)
            if missing:
                self._encode_and_store(self._sorted_misses(missing, keys, captions), None)
            return self._gather(keys)

    def encode(self, captions: Sequence[str]) -> torch.Tensor:
        """Same as :meth:`get`: the cache is itself a :class:`TextEncoder`."""
        return self.get(captions)

    def warm(
        self, captions: Sequence[str], batch_size: int | None = None, progress: bool = True
    ) -> int:
        """Make sure every caption of a dataset is cached; returns how many were encoded.

        Shards already on disk are read and verified; the missing distinct captions
        are encoded in sorted order and flushed every ``chunk_size`` captions, with a
        tqdm progress bar when ``progress`` is true and tqdm is installed. A rerun
        after a kill encodes only what no flushed chunk holds. ``batch_size``
        (default the cache's) applies where batching is allowed (see ``exact``).
        """
        captions = check_captions(captions)
        if batch_size is not None and (
            not isinstance(batch_size, int) or isinstance(batch_size, bool) or batch_size < 1
        ):
            raise MTAConfigError(f"Expected `batch_size` to be a positive int, got {batch_size!r}")
        with self._lock:
            distinct = list(dict.fromkeys(captions))
            keys = [caption_key(self._identity, caption) for caption in distinct]
            missing = self._resolve(keys)
            bar = _progress_bar(len(missing), progress)
            try:
                pairs = self._sorted_misses(missing, keys, distinct)
                self._encode_and_store(pairs, bar, batch_size)
            finally:
                bar.close()
            return len(missing)

    def compact(self) -> int:
        """Merge all shards into as few as ``max_shard_rows`` allows; returns shards removed.

        Safe while other processes read or write (a reader re-lists when a shard
        it indexed disappears, and merged shards hold the same values), but meant
        to be run by one process, e.g. rank 0 between runs. Also deletes
        temporary and uncommitted files older than an hour (left by crashed writers).
        """
        with self._lock:
            self._refresh()
            self._resolve(list(self._index))
            old = sorted(stem for stem, shard in self._shards.items() if shard.on_disk)
            removed = 0
            if len(old) > 1:
                self._merge(old)
                removed = len(old)
            self._remove_stale_files()
            return removed

    def _merge(self, old: list[str]) -> None:
        entries = [(key, where) for key, where in self._index.items() if where[0] in old]
        keys = [key for key, _ in entries]
        captions = [self._shards[stem].captions[row] for _, (stem, row) in entries]
        rows = [self._shards[stem].tensor[row] for _, (stem, row) in entries]  # type: ignore[index]
        committed = True
        for start in range(0, len(keys), self._max_shard_rows):
            stop = start + self._max_shard_rows
            matrix = torch.stack(rows[start:stop])
            committed &= self._write_shard(keys[start:stop], captions[start:stop], matrix)
        if not committed:
            return
        # Delete only after the merged copies are committed: a reader always finds every key.
        for stem in old:
            self._delete_shard(stem)
        self._rebuild_index()

    # -- namespace and directory scanning -------------------------------------------------------

    def _open_namespace(self) -> None:
        stray = self._root / NAMESPACE_FILE
        if stray.is_file():
            raise DataFormatError(
                f"Expected `root` to be a cache root folder, got {str(self._root)!r}, which is "
                f"itself a namespace folder (it holds {NAMESPACE_FILE}); pass its parent folder"
            )
        self._shard_dir.mkdir(parents=True, exist_ok=True)
        meta_path = self._directory / NAMESPACE_FILE
        expected = {
            "format": CACHE_FORMAT,
            "version": CACHE_VERSION,
            "identity": self._identity,
            "dim": self._dim,
            "dtype": "float32",
        }
        if not meta_path.exists():
            # Concurrent creators write identical bytes, so the last replace is harmless.
            atomic_write_json(meta_path, expected, **_META_JSON)
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as error:
            raise DataFormatError(
                f"Expected {str(meta_path)!r} to be a readable cache namespace file, got {error}"
            ) from error
        for name in ("format", "version", "identity", "dim"):
            got = meta.get(name) if isinstance(meta, dict) else None
            if got != expected[name]:
                raise DataFormatError(
                    f"Expected {str(meta_path)!r} to record {name} {expected[name]!r} (encoder "
                    f"`{self._identity}`), got {got!r}; the folder belongs to another encoder"
                )

    def _refresh(self) -> None:
        """Index committed shards that appeared since the last scan (name order: first wins)."""
        try:
            names = sorted(
                entry.name
                for entry in os.scandir(self._shard_dir)
                if entry.name.endswith(".json") and not entry.name.startswith(".")
            )
        except FileNotFoundError:
            return
        for name in names:
            stem = name[: -len(".json")]
            if stem in self._shards or stem in self._set_aside:
                continue
            shard = self._read_index(stem)
            if shard is not None:
                self._register(shard)

    def _read_index(self, stem: str) -> _Shard | None:
        path = self._shard_dir / f"{stem}.json"
        try:
            meta = json.loads(path.read_bytes().decode("utf-8"))
        except FileNotFoundError:
            return None  # removed by a compaction in another process
        except (OSError, ValueError) as error:
            self._corrupt(stem, f"an unreadable index ({error})", ".json")
            return None
        problem = self._index_problem(meta)
        if problem is not None:
            self._corrupt(stem, problem, ".json")
            return None
        if meta["identity"] != self._identity or meta["dim"] != self._dim:
            raise DataFormatError(
                f"Expected cache shard {str(path)!r} to hold embeddings of encoder "
                f"`{self._identity}` (dim {self._dim}), got `{meta['identity']}` (dim "
                f"{meta['dim']}); it was copied from another namespace"
            )
        return _Shard(stem, meta["keys"], meta["captions"], meta["sha256"], meta["bytes"])

    @staticmethod
    def _index_problem(meta: Any) -> str | None:
        if not isinstance(meta, dict) or meta.get("format") != CACHE_FORMAT:
            return "an index without the cache format marker"
        rows = meta.get("rows")
        keys, captions = meta.get("keys"), meta.get("captions")
        if not (isinstance(rows, int) and isinstance(keys, list) and isinstance(captions, list)):
            return "an index without integer `rows` and lists `keys`, `captions`"
        if len(keys) != rows or len(captions) != rows:
            return f"an index listing {len(keys)} keys and {len(captions)} captions for {rows} rows"
        if not isinstance(meta.get("sha256"), str) or not isinstance(meta.get("bytes"), int):
            return "an index without `sha256` and `bytes`"
        return None

    def _register(self, shard: _Shard) -> None:
        self._shards[shard.stem] = shard
        for row, key in enumerate(shard.keys):
            self._index.setdefault(key, (shard.stem, row))

    def _rebuild_index(self) -> None:
        self._index = {}
        for stem in sorted(self._shards):
            for row, key in enumerate(self._shards[stem].keys):
                self._index.setdefault(key, (stem, row))

    def _forget(self, stem: str) -> None:
        self._shards.pop(stem, None)
        self._rebuild_index()

    # -- reading shards -------------------------------------------------------------------------

    def _resolve(self, keys: list[str]) -> list[str]:
        """Load what ``keys`` need; return the distinct keys still missing, in first-seen order."""
        self._ensure_loaded(keys)
        missing = [key for key in dict.fromkeys(keys) if key not in self._index]
        if missing:
            self._refresh()  # other ranks or runs may have written them meanwhile
            self._ensure_loaded(missing)
            missing = [key for key in missing if key not in self._index]
        return missing

    def _ensure_loaded(self, keys: list[str]) -> None:
        while True:
            pending = {
                self._index[key][0]
                for key in keys
                if key in self._index and self._shards[self._index[key][0]].tensor is None
            }
            if not pending:
                return
            # Each load either fills a shard or drops it from the index, so this ends.
            for stem in sorted(pending):
                self._load_shard(stem)

    def _load_shard(self, stem: str) -> None:
        shard = self._shards[stem]
        path = self._shard_dir / f"{stem}.safetensors"
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            if (self._shard_dir / f"{stem}.json").exists():
                # Writers commit the index last and deleters remove it first, so an index
                # without its shard file means outside damage.
                self._corrupt(stem, "an index whose .safetensors file is missing")
                return
            self._forget(stem)  # compacted away by another process: its rows live elsewhere
            self._refresh()
            return
        if len(data) != shard.size:
            self._corrupt(stem, f"{len(data)} bytes where its index records {shard.size}")
            return
        if hashlib.sha256(data).hexdigest() != shard.sha256:
            self._corrupt(stem, "content whose SHA-256 differs from its index")
            return
        try:
            from safetensors.torch import load as load_safetensors

            tensor = load_safetensors(data)[_TENSOR_KEY]
        except Exception as error:  # safetensors raises its own error types
            self._corrupt(stem, f"an unreadable safetensors file ({error})")
            return
        expected = (len(shard.keys), self._dim)
        if tensor.dtype != torch.float32 or tuple(tensor.shape) != expected:
            got = f"a {tensor.dtype} tensor {list(tensor.shape)}"
            self._corrupt(stem, f"{got}, not float32 {list(expected)}")
            return
        if not bool(torch.isfinite(tensor).all()):
            self._corrupt(stem, "NaN or infinite values")
            return
        shard.tensor = tensor
        self.stats.shards_loaded += 1

    def _corrupt(self, stem: str, problem: str, suffix: str = ".safetensors") -> None:
        path = self._shard_dir / f"{stem}{suffix}"
        if self._on_corrupt == "raise":
            raise DataFormatError(
                f"Expected cache shard file {str(path)!r} to be intact, got {problem}. HINT: "
                f"delete {stem}.json and {stem}.safetensors (their captions are re-encoded on "
                "demand), or "
                "build the cache with on_corrupt='reencode'"
            )
        warnings.warn(
            f"Cache shard {str(path)!r} is corrupt ({problem}); set aside as *.corrupt, "
            "its captions will be encoded again",
            MTAWarning,
            stacklevel=4,
        )
        for name in (f"{stem}.json", f"{stem}.safetensors"):
            try:
                os.replace(self._shard_dir / name, self._shard_dir / f"{name}.corrupt")
            except FileNotFoundError:
                pass  # another process set it aside first
        self._set_aside.add(stem)
        self.stats.corrupt_shards += 1
        self._forget(stem)

    def _gather(self, keys: list[str]) -> torch.Tensor:
        out = torch.empty(len(keys), self._dim, dtype=torch.float32)
        groups: dict[str, tuple[list[int], list[int]]] = {}
        for position, key in enumerate(keys):
            stem, row = self._index[key]
            positions, rows = groups.setdefault(stem, ([], []))
            positions.append(position)
            rows.append(row)
        for stem, (positions, rows) in groups.items():
            tensor = self._shards[stem].tensor
            assert tensor is not None  # guaranteed by _resolve
            out[torch.tensor(positions)] = tensor[torch.tensor(rows)]
        return out

    # -- writing shards -------------------------------------------------------------------------

    @staticmethod
    def _sorted_misses(
        missing: list[str], keys: list[str], captions: list[str]
    ) -> list[tuple[str, str]]:
        """(caption, key) of each miss, in caption order: the cache's one fill order."""
        wanted = set(missing)
        return sorted({(c, k) for k, c in zip(keys, captions) if k in wanted})

    def _encode_and_store(
        self, pairs: list[tuple[str, str]], bar: Any, batch_size: int | None = None
    ) -> None:
        """Encode ``(caption, key)`` pairs and commit one shard per ``chunk_size`` of them."""
        step = self._batch_size if batch_size is None else batch_size
        if self._exact and not is_batch_invariant(self._encoder):
            step = 1
        for start in range(0, len(pairs), self._chunk_size):
            chunk = pairs[start : start + self._chunk_size]
            captions = [caption for caption, _ in chunk]
            parts = []
            for offset in range(0, len(captions), step):
                batch = captions[offset : offset + step]
                out = self._encoder.encode(batch)
                parts.append(check_embeddings(out, len(batch), self._dim, self._identity))
                self.stats.encoded += len(batch)
                if bar is not None:
                    bar.update(len(batch))
            self._write_shard([key for _, key in chunk], captions, torch.cat(parts))

    def _write_shard(self, keys: list[str], captions: list[str], matrix: torch.Tensor) -> bool:
        """Commit a new shard; keep it in memory either way. Returns whether it reached disk."""
        from safetensors.torch import save as save_safetensors

        matrix = matrix.contiguous()
        stem = f"{time.time_ns():020d}-{os.getpid()}-{secrets.token_hex(4)}"
        data = save_safetensors(
            {_TENSOR_KEY: matrix}, metadata={"format": CACHE_FORMAT, "identity": self._identity}
        )
        digest = hashlib.sha256(data).hexdigest()
        index = {
            "format": CACHE_FORMAT,
            "version": CACHE_VERSION,
            "identity": self._identity,
            "dim": self._dim,
            "rows": len(keys),
            "bytes": len(data),
            "sha256": digest,
            "keys": keys,
            "captions": captions,
        }
        on_disk = True
        try:
            atomic_write_bytes(self._shard_dir / f"{stem}.safetensors", data)
            atomic_write_json(self._shard_dir / f"{stem}.json", index, **_META_JSON)  # the commit point
            self.stats.shards_written += 1
        except OSError as error:
            on_disk = False
            self._warn_write_failed(error)
        self._register(_Shard(stem, keys, captions, digest, len(data), on_disk, matrix))
        return on_disk

    def _warn_write_failed(self, error: OSError) -> None:
        if not self._write_failed:
            warnings.warn(
                f"Cannot write to caption cache {str(self._shard_dir)!r} ({error}); new "
                "embeddings are kept in memory only for this process",
                MTAWarning,
                stacklevel=5,
            )
        self._write_failed = True

    def _delete_shard(self, stem: str) -> None:
        # The index goes first, so no reader commits to a shard that is about to vanish.
        for name in (f"{stem}.json", f"{stem}.safetensors"):
            try:
                os.unlink(self._shard_dir / name)
            except FileNotFoundError:
                pass
        self._shards.pop(stem, None)

    def _remove_stale_files(self) -> None:
        cutoff = time.time() - _STALE_SECONDS
        names = os.listdir(self._shard_dir)
        committed = {name[: -len(".json")] for name in names if name.endswith(".json")}
        for entry in os.scandir(self._shard_dir):
            stale_temp = entry.name.startswith(TEMP_PREFIX)
            orphan = (
                entry.name.endswith(".safetensors")
                and entry.name[: -len(".safetensors")] not in committed
            )
            if (stale_temp or orphan) and entry.stat().st_mtime < cutoff:
                try:
                    os.unlink(entry.path)
                except FileNotFoundError:
                    pass

    # -- pickling and repr ----------------------------------------------------------------------

    def __getstate__(self) -> dict[str, Any]:
        # A copy in another process re-reads the directory instead of receiving tensors.
        return {
            "root": self._root,
            "encoder": self._encoder,
            "batch_size": self._batch_size,
            "max_shard_rows": self._max_shard_rows,
            "chunk_size": self._chunk_size,
            "exact": self._exact,
            "on_corrupt": self._on_corrupt,
        }

    def __setstate__(self, state: dict[str, Any]) -> None:
        root, encoder = state.pop("root"), state.pop("encoder")
        self.__init__(root, encoder, **state)  # type: ignore[misc]

    def __repr__(self) -> str:
        return (
            f"CaptionEmbeddingCache(directory={str(self._directory)!r}, "
            f"identity={self._identity!r}, entries={len(self)})"
        )
