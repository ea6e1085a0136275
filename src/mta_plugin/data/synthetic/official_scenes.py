"""Official nuScenes scene names per split, so the synthetic database meets the devkit's splits.

nuscenes-devkit's evaluation (``load_gt``) selects the samples of a split by *scene name*, from
the lists in ``nuscenes.utils.splits.create_splits_scenes``. The generator names the scenes
of its own ``train``/``val`` split after the official ones (``train`` and ``val`` for
``v1.0-trainval`` and every other version name, ``mini_train`` and ``mini_val`` for a version
ending in ``mini``), so ``DetectionEval(nusc, config, results, "val", ...)`` scores exactly
the samples that ``mta-eval`` scores. The lists are stored here as inclusive ranges of scene
numbers, so the generator does not need the devkit; a test checks them against it.
"""

from __future__ import annotations

from mta_plugin.errors import MTAConfigError

OFFICIAL_SCENE_RANGES: dict[str, tuple[tuple[int, int], ...]] = {
    "train": (
        (1, 2), (4, 11), (19, 34), (41, 76), (120, 135), (138, 139), (149, 152), (154, 155),
        (157, 168), (170, 185), (187, 188), (190, 196), (199, 200), (202, 204), (206, 214),
        (218, 220), (222, 222), (224, 264), (283, 306), (315, 318), (321, 321), (323, 324),
        (328, 328), (347, 386), (388, 403), (405, 408), (410, 459), (461, 465), (467, 469),
        (471, 472), (474, 480), (499, 502), (504, 515), (517, 518), (525, 539), (541, 546),
        (566, 566), (568, 568), (570, 578), (580, 580), (582, 600), (639, 679), (681, 681),
        (683, 689), (695, 698), (700, 701), (703, 719), (726, 728), (730, 731), (733, 741),
        (744, 744), (746, 747), (749, 752), (757, 765), (767, 769), (786, 787), (789, 792),
        (803, 806), (808, 813), (815, 817), (819, 822), (847, 856), (858, 858), (860, 866),
        (868, 873), (875, 878), (880, 880), (882, 903), (945, 945), (947, 947), (949, 949),
        (952, 953), (955, 961), (975, 984), (988, 992), (994, 1025), (1044, 1058), (1074,
        1102), (1104, 1110),
    ),
    "val": (
        (3, 3), (12, 18), (35, 36), (38, 39), (92, 110), (221, 221), (268, 278), (329, 332),
        (344, 346), (519, 524), (552, 565), (625, 627), (629, 630), (632, 638), (770, 771),
        (775, 775), (777, 778), (780, 784), (794, 800), (802, 802), (904, 917), (919, 931),
        (962, 963), (966, 969), (971, 972), (1059, 1073),
    ),
    "mini_train": (
        (61, 61), (553, 553), (655, 655), (757, 757), (796, 796), (1077, 1077), (1094,
        1094), (1100, 1100),
    ),
    "mini_val": (
        (103, 103), (916, 916),
    ),
}
"""Inclusive ranges of scene numbers (``scene-NNNN``) of the devkit's splits (nuscenes-devkit 1.2.0)."""


def official_scene_names(split: str) -> list[str]:
    """Sorted official scene names of one devkit split.

    Args:
        split: ``"train"``, ``"val"``, ``"mini_train"`` or ``"mini_val"``.

    Raises:
        MTAConfigError: For another split name.

    Example:
        >>> official_scene_names("mini_val")
        ['scene-0103', 'scene-0916']
        >>> len(official_scene_names("train")), len(official_scene_names("val"))
        (700, 150)
    """
    if split not in OFFICIAL_SCENE_RANGES:
        raise MTAConfigError(
            f"Expected `split` to be one of {sorted(OFFICIAL_SCENE_RANGES)}, got {split!r}"
        )
    return [f"scene-{n:04d}" for low, high in OFFICIAL_SCENE_RANGES[split] for n in range(low, high + 1)]


def devkit_splits_of(version: str) -> tuple[str, str]:
    """The devkit split names (train, val) whose scene names a synthetic ``version`` uses.

    Example:
        >>> devkit_splits_of("v1.0-mini"), devkit_splits_of("v1.0-trainval")
        (('mini_train', 'mini_val'), ('train', 'val'))
    """
    return ("mini_train", "mini_val") if version.endswith("mini") else ("train", "val")
