"""``NuScenesCaptionDataModule``: nuScenes + TOD3Cap (real or synthetic) as a LightningDataModule.

Plain keyword arguments, so Hydra can instantiate it::

    _target_: mta_plugin.data.NuScenesCaptionDataModule
    data_root: ${oc.env:NUSCENES_ROOT,data/synthetic}
    version: v1.0-trainval
    image_size: [160, 90]
    batch_size: 2
    generate_if_missing: {num_scenes: 40, samples_per_scene: 4}

``data_root`` holds the nuScenes version folder and ``samples/``; ``captions_file`` and
``splits_file`` are relative to it (or absolute). For real nuScenes, write the official split
once with :func:`mta_plugin.data.splits.write_official_splits`.
"""

from __future__ import annotations

import logging
import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import lightning as L
from torch.utils.data import DataLoader

from mta_plugin._fileio import to_plain
from mta_plugin.data.captions import DEFAULT_CAPTIONS_FILE, DEFAULT_FALLBACK_CAPTION, CaptionTable
from mta_plugin.data.dataset import (
    DEFAULT_POINT_CLOUD_RANGE,
    NuScenesCaptionDataset,
    check_image_size,
    check_max_objects,
    check_point_cloud_range,
    collate_caption_batch,
)
from mta_plugin.data.nuscenes_reader import NuScenesReader
from mta_plugin.data.nuscenes_tables import NuScenesTables
from mta_plugin.data.splits import DEFAULT_SPLITS_FILE, read_splits
from mta_plugin.data.synthetic.generator import generate_synthetic_dataset
from mta_plugin.errors import DataFormatError, MTAConfigError, MTAWarning

log = logging.getLogger(__name__)


class NuScenesCaptionDataModule(L.LightningDataModule):
    """Train/val/test loaders over nuScenes-format data with TOD3Cap captions.

    Args:
        data_root: Dataset root (version folder, ``samples/``, captions and splits files).
        version: nuScenes version folder name.
        captions_file: TOD3Cap captions JSON, relative to ``data_root`` or absolute.
        splits_file: Split JSON ``{"train": [...], "val": [...]}``, relative or absolute.
        image_size: ``(width, height)`` the images are resized to.
        batch_size: Samples per batch.
        num_workers: DataLoader worker processes.
        max_objects: At most this many objects per sample (nearest kept), ``None`` for all.
        point_cloud_range: ``(x_min, y_min, z_min, x_max, y_max, z_max)``; boxes whose centre
            is outside the x/y range are dropped.
        generate_if_missing: If ``data_root`` holds no dataset, call
            :func:`~mta_plugin.data.synthetic.generate_synthetic_dataset` with these keyword
            arguments (``version`` and the file names are taken from this module; the image size
            defaults to ``image_size``). ``None`` (default) raises instead.
        fallback_caption: Caption for objects without one.
        train_split: Split name used for training.
        val_split: Split name used for validation.
        test_split: Split name used for testing.
        shuffle: Shuffle the training loader.

    Example:
        >>> import tempfile
        >>> dm = NuScenesCaptionDataModule(tempfile.mkdtemp() + "/demo", image_size=(64, 36),
        ...     batch_size=2, generate_if_missing={"num_scenes": 2, "samples_per_scene": 2})
        >>> dm.setup("fit")
        >>> batch = next(iter(dm.train_dataloader()))
        >>> tuple(batch["images"].shape)
        (2, 6, 3, 36, 64)
    """

    def __init__(
        self,
        data_root: str | os.PathLike[str],
        version: str = "v1.0-trainval",
        captions_file: str = DEFAULT_CAPTIONS_FILE,
        splits_file: str = DEFAULT_SPLITS_FILE,
        image_size: Sequence[int] = (160, 90),
        batch_size: int = 2,
        num_workers: int = 0,
        max_objects: int | None = None,
        point_cloud_range: Sequence[float] = DEFAULT_POINT_CLOUD_RANGE,
        generate_if_missing: Mapping[str, Any] | None = None,
        fallback_caption: str = DEFAULT_FALLBACK_CAPTION,
        train_split: str = "train",
        val_split: str = "val",
        test_split: str = "val",
        shuffle: bool = True,
    ) -> None:
        super().__init__()
        self.save_hyperparameters()
        self.data_root = Path(data_root)
        self.version = version
        self.captions_file = str(captions_file)
        self.splits_file = str(splits_file)
        self.captions_path = self.data_root / captions_file
        self.splits_path = self.data_root / splits_file
        self.image_size = check_image_size(to_plain(image_size))
        self.point_cloud_range = check_point_cloud_range(to_plain(point_cloud_range))
        for name, value, low in (("batch_size", batch_size, 1), ("num_workers", num_workers, 0)):
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise MTAConfigError(f"Expected `{name}` to be an integer >= {low}, got {value!r}")
        self.batch_size = batch_size
        self.num_workers = num_workers
        self.max_objects = check_max_objects(max_objects)
        if not isinstance(fallback_caption, str) or not fallback_caption.strip():
            raise MTAConfigError(
                f"Expected `fallback_caption` to be a non-empty string, got {fallback_caption!r}"
            )
        generate_if_missing = to_plain(generate_if_missing)
        if generate_if_missing is not None and not isinstance(generate_if_missing, Mapping):
            raise MTAConfigError(
                "Expected `generate_if_missing` to be a mapping of generator arguments or None, "
                f"got {type(generate_if_missing).__name__}"
            )
        self.generate_if_missing = (
            None if generate_if_missing is None else dict(generate_if_missing)
        )
        if self.generate_if_missing is not None:
            self._check_generator_args(self.generate_if_missing)
        self.fallback_caption = fallback_caption
        self.train_split, self.val_split, self.test_split = train_split, val_split, test_split
        self.shuffle = shuffle
        self._reader: NuScenesReader | None = None
        self._captions: CaptionTable | None = None
        self._splits: dict[str, list[str]] | None = None
        self._datasets: dict[str, NuScenesCaptionDataset] = {}
        self.caption_report: dict[str, int] = {}
        """``records`` in the captions file and ``unknown_tokens`` among them (set when loaded)."""

    def _check_generator_args(self, kwargs: dict[str, Any]) -> None:
        for key in ("root", "version", "captions_file", "splits_file"):
            if key in kwargs:
                raise MTAConfigError(
                    f"Expected `generate_if_missing` not to set `{key}` (the datamodule's "
                    f"`data_root`, `version`, `captions_file` and `splits_file` are used), "
                    f"got {key}={kwargs[key]!r}"
                )
        for key, path in (("captions_file", self.captions_file), ("splits_file", self.splits_file)):
            if Path(path).is_absolute():
                raise MTAConfigError(
                    f"Expected `{key}` to be relative to `data_root` when `generate_if_missing` "
                    f"is set (the generator writes it there), got {path!r}"
                )

    # -- data on disk ----------------------------------------------------------------------
    def has_dataset(self) -> bool:
        """Whether ``data_root`` holds the version folder (``<version>/sample.json``)."""
        return (self.data_root / self.version / "sample.json").is_file()

    def prepare_data(self) -> None:
        """Generate the synthetic dataset if asked to and absent (rank 0 only under Lightning)."""
        if self.has_dataset():
            return
        if self.generate_if_missing is None:
            raise DataFormatError(
                f"Expected a nuScenes dataset at `{self.data_root}` (with "
                f"`{self.version}/sample.json`), got none; download nuScenes + TOD3Cap there, "
                f"or pass generate_if_missing={{...}} to write a synthetic one"
            )
        kwargs = {"image_size": self.image_size, **self.generate_if_missing}
        generate_synthetic_dataset(
            self.data_root,
            version=self.version,
            captions_file=self.captions_file,
            splits_file=self.splits_file,
            **kwargs,
        )

    def _load(self) -> tuple[NuScenesReader, CaptionTable, dict[str, list[str]]]:
        """Reader, captions and splits, loaded once (generating the dataset first if asked)."""
        if self._reader is None or self._captions is None or self._splits is None:
            self.prepare_data()
            self._splits = read_splits(self.splits_path)
            self._captions = CaptionTable.from_file(self.captions_path, self.fallback_caption)
            self._reader = NuScenesReader(NuScenesTables(self.data_root, self.version))
            self._report_unknown_caption_tokens(self._reader, self._captions)
        return self._reader, self._captions, self._splits

    def _report_unknown_caption_tokens(self, reader: NuScenesReader, captions: CaptionTable) -> None:
        """Count caption records keyed by a token that is no sample_annotation here; warn once."""
        unknown = captions.unknown_tokens(lambda token: reader.tables.has("sample_annotation", token))
        self.caption_report = {"records": len(captions), "unknown_tokens": len(unknown)}
        if unknown:
            message = (
                f"{len(unknown)} of {len(captions)} caption records in `{self.captions_path}` name "
                f"sample_annotation tokens that are not in "
                f"`{reader.tables.path_of('sample_annotation')}` (e.g. {unknown[:3]}); they are "
                "ignored. HINT: a captions file of another nuScenes version (trainval vs mini)?"
            )
            log.warning(message)
            warnings.warn(message, MTAWarning, stacklevel=3)

    # -- datasets --------------------------------------------------------------------------
    def dataset(self, split: str) -> NuScenesCaptionDataset:
        """The dataset of a split of the split file (built once, then cached)."""
        if split not in self._datasets:
            reader, captions, splits = self._load()
            if split not in splits:
                raise DataFormatError(
                    f"Expected split {split!r} in `{self.splits_path}`, got splits {sorted(splits)}"
                )
            names = splits[split]
            known = set(reader.scene_names())
            unknown = [n for n in names if n not in known]
            if unknown:
                warnings.warn(
                    f"{len(unknown)} of {len(names)} scenes of split {split!r} in "
                    f"`{self.splits_path}` are not in `{self.data_root / self.version}` "
                    f"(e.g. {unknown[:3]}); they are skipped",
                    MTAWarning,
                    stacklevel=2,
                )
            samples, _ = reader.read(names)
            self._datasets[split] = NuScenesCaptionDataset(
                samples,
                captions,
                image_size=self.image_size,
                point_cloud_range=self.point_cloud_range,
                max_objects=self.max_objects,
                name=split,
            )
        return self._datasets[split]

    def setup(self, stage: str | None = None) -> None:
        """Build the datasets the stage needs (``fit`` builds train and val)."""
        if stage in (None, "fit"):
            self.dataset(self.train_split)
            self.dataset(self.val_split)
        elif stage == "validate":
            self.dataset(self.val_split)
        elif stage in ("test", "predict"):
            self.dataset(self.test_split)

    def _loader(self, split: str, shuffle: bool) -> DataLoader:
        return DataLoader(
            self.dataset(split),
            batch_size=self.batch_size,
            shuffle=shuffle,
            num_workers=self.num_workers,
            collate_fn=collate_caption_batch,
            persistent_workers=self.num_workers > 0,
        )

    def train_dataloader(self) -> DataLoader:
        """Shuffled loader over the training split."""
        return self._loader(self.train_split, self.shuffle)

    def val_dataloader(self) -> DataLoader:
        """Loader over the validation split."""
        return self._loader(self.val_split, False)

    def test_dataloader(self) -> DataLoader:
        """Loader over the test split."""
        return self._loader(self.test_split, False)

    def predict_dataloader(self) -> DataLoader:
        """Loader over the test split (for ``trainer.predict``)."""
        return self._loader(self.test_split, False)

    # -- statistics for the text cache and the metrics -------------------------------------
    def all_captions(self, split: str = "train") -> list[str]:
        """Every distinct caption of a split (first-seen order), for the text-embedding cache."""
        return self.dataset(split).all_captions()

    def class_frequencies(self, split: str | None = None) -> dict[str, int]:
        """Objects per detection class in the training split (or ``split``), after filtering."""
        return self.dataset(split or self.train_split).class_counts()
