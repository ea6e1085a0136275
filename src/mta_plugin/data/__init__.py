"""Data: nuScenes / TOD3Cap readers, a synthetic scene generator, the datamodule, BEV pictures.

Public entry points:

* :class:`NuScenesCaptionDataModule` -- the LightningDataModule (Hydra-instantiable).
* :func:`generate_synthetic_dataset` -- write a dataset in the real file formats
  (``python -m mta_plugin.data.synthetic ROOT`` on the command line).
* :class:`NuScenesTables`, :class:`NuScenesReader`, :class:`CaptionTable`,
  :func:`read_splits` / :func:`write_official_splits` -- the readers;
  :func:`read_info_file` -- mmdet3d ``.pkl`` info files, only with ``allow_pickle=True``.
* :class:`NuScenesCaptionDataset`, :func:`collate_caption_batch` -- dataset and batch contract.
* :func:`draw_bev` -- BEV picture of GT and predicted boxes.
"""

from mta_plugin.data.cameras import CAMERA_NAMES
from mta_plugin.data.captions import (
    DEFAULT_CAPTIONS_FILE,
    DEFAULT_FALLBACK_CAPTION,
    SUB_CAPTION_FIELDS,
    CaptionStats,
    CaptionTable,
)
from mta_plugin.data.datamodule import NuScenesCaptionDataModule
from mta_plugin.data.dataset import (
    BATCH_KEYS,
    DEFAULT_POINT_CLOUD_RANGE,
    FilterStats,
    NuScenesCaptionDataset,
    collate_caption_batch,
)
from mta_plugin.data.info_files import InfoFile, read_info_file
from mta_plugin.data.nuscenes_reader import (
    CameraRecord,
    NuScenesReader,
    ReadReport,
    SampleRecord,
    time_of_day_of,
    weather_of,
)
from mta_plugin.data.nuscenes_tables import TABLE_NAMES, NuScenesTables
from mta_plugin.data.splits import (
    DEFAULT_SPLITS_FILE,
    official_splits,
    read_splits,
    write_official_splits,
    write_splits,
)
from mta_plugin.data.synthetic import SyntheticDatasetInfo, generate_synthetic_dataset
from mta_plugin.data.visualize import draw_bev

__all__ = [
    "BATCH_KEYS",
    "CAMERA_NAMES",
    "DEFAULT_CAPTIONS_FILE",
    "DEFAULT_FALLBACK_CAPTION",
    "DEFAULT_POINT_CLOUD_RANGE",
    "DEFAULT_SPLITS_FILE",
    "SUB_CAPTION_FIELDS",
    "TABLE_NAMES",
    "CameraRecord",
    "CaptionStats",
    "CaptionTable",
    "FilterStats",
    "InfoFile",
    "NuScenesCaptionDataModule",
    "NuScenesCaptionDataset",
    "NuScenesReader",
    "NuScenesTables",
    "ReadReport",
    "SampleRecord",
    "SyntheticDatasetInfo",
    "collate_caption_batch",
    "draw_bev",
    "generate_synthetic_dataset",
    "official_splits",
    "read_info_file",
    "read_splits",
    "time_of_day_of",
    "weather_of",
    "write_official_splits",
    "write_splits",
]
