"""Command line for the synthetic generator: ``python -m mta_plugin.data.synthetic ROOT ...``."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from mta_plugin.data.synthetic.generator import generate_synthetic_dataset


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (kept separate so that the options can be tested)."""
    parser = argparse.ArgumentParser(
        prog="python -m mta_plugin.data.synthetic",
        description="Write a synthetic dataset in the nuScenes + TOD3Cap file formats.",
    )
    parser.add_argument("root", help="target folder (absent or empty unless --overwrite)")
    parser.add_argument("--num-scenes", type=int, default=40)
    parser.add_argument("--samples-per-scene", type=int, default=4)
    parser.add_argument(
        "--image-size", type=int, nargs=2, default=(160, 90), metavar=("WIDTH", "HEIGHT")
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--version", default="v1.0-trainval")
    parser.add_argument(
        "--objects-per-scene", type=int, nargs=2, default=(6, 14), metavar=("LOW", "HIGH")
    )
    parser.add_argument("--rain-fraction", type=float, default=0.25)
    parser.add_argument("--night-fraction", type=float, default=0.2)
    parser.add_argument("--val-fraction", type=float, default=0.2)
    parser.add_argument("--missing-caption-fraction", type=float, default=0.0)
    parser.add_argument("--image-format", choices=("jpg", "png"), default="jpg")
    parser.add_argument("--paint", action="store_true",
                        help="the painted variant: a paint colour per object, named in its captions")
    parser.add_argument("--overwrite", action="store_true")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Generate a dataset from command-line arguments and print a one-line summary.

    Example:
        >>> import tempfile, os
        >>> main([os.path.join(tempfile.mkdtemp(), "d"), "--num-scenes", "1",
        ...       "--samples-per-scene", "1", "--image-size", "32", "18"])  # doctest: +ELLIPSIS
        wrote 1 scenes, 1 samples, 6 images, ... annotations to ... in ...s
        0
    """
    args = build_parser().parse_args(argv)
    info = generate_synthetic_dataset(
        args.root,
        num_scenes=args.num_scenes,
        samples_per_scene=args.samples_per_scene,
        image_size=tuple(args.image_size),
        seed=args.seed,
        version=args.version,
        objects_per_scene=tuple(args.objects_per_scene),
        rain_fraction=args.rain_fraction,
        night_fraction=args.night_fraction,
        val_fraction=args.val_fraction,
        missing_caption_fraction=args.missing_caption_fraction,
        image_format=args.image_format,
        paint=args.paint,
        overwrite=args.overwrite,
    )
    print(
        f"wrote {len(info.scene_conditions)} scenes, {info.num_samples} samples, "
        f"{info.num_images} images, {len(info.annotations)} annotations to {info.root} "
        f"in {info.seconds:.1f}s"
    )
    return 0
