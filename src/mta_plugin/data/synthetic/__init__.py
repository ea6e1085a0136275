"""Synthetic nuScenes + TOD3Cap scenes: tables, camera images, captions and splits.

Example:
    >>> import tempfile, pathlib
    >>> from mta_plugin.data.synthetic import generate_synthetic_dataset
    >>> info = generate_synthetic_dataset(pathlib.Path(tempfile.mkdtemp()) / "d", num_scenes=1,
    ...                                   samples_per_scene=1, image_size=(32, 18))
    >>> sorted(info.splits)
    ['train', 'val']
"""

from mta_plugin.data.synthetic.cli import main
from mta_plugin.data.synthetic.generator import (
    SyntheticAnnotation,
    SyntheticDatasetInfo,
    generate_synthetic_dataset,
)
from mta_plugin.data.synthetic.render import CLASS_COLOURS, render_camera

__all__ = [
    "CLASS_COLOURS",
    "SyntheticAnnotation",
    "SyntheticDatasetInfo",
    "generate_synthetic_dataset",
    "main",
    "render_camera",
]
