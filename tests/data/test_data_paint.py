"""The painted variant (positive control data): a colour independent of everything the box code holds, rendered on
the faces, named in the captions; the look-alike classes differ only by their trim."""

from __future__ import annotations

import collections
import math

import numpy as np
import pytest

import mta_plugin.data.synthetic.generator as generator
from mta_plugin.data.cameras import CAMERA_RIG
from mta_plugin.data.synthetic import generate_synthetic_dataset
from mta_plugin.data.synthetic.captions import direction_phrase
from mta_plugin.data.synthetic.paint import (
    LOOKALIKE_CLASSES,
    LOOKALIKE_SIZE,
    PAINT_NAMES,
    PAINTS,
    TRIMS,
    caption_colour,
    colour_index,
    painted_kinds,
    strip_colour,
)
from mta_plugin.data.synthetic.render import face_colour, render_camera
from mta_plugin.data.synthetic.scenes import KINDS
from mta_plugin.errors import MTAConfigError

SMALL = {"num_scenes": 40, "samples_per_scene": 1, "image_size": (32, 18), "image_format": "png"}


@pytest.fixture(scope="module")
def painted(tmp_path_factory):
    return generate_synthetic_dataset(tmp_path_factory.mktemp("painted") / "d", paint=True, seed=3, **SMALL)


def _chi2_independence(pairs: list[tuple[str, str]]) -> tuple[float, int]:
    """Pearson's chi-square statistic of a contingency table and its degrees of freedom (by hand)."""
    rows = sorted({a for a, _ in pairs})
    cols = sorted({b for _, b in pairs})
    count = collections.Counter(pairs)
    n = len(pairs)
    row_sum = {r: sum(count[(r, c)] for c in cols) for r in rows}
    col_sum = {c: sum(count[(r, c)] for r in rows) for c in cols}
    stat = sum((count[(r, c)] - row_sum[r] * col_sum[c] / n) ** 2 / (row_sum[r] * col_sum[c] / n)
               for r in rows for c in cols)
    return stat, (len(rows) - 1) * (len(cols) - 1)


def test_every_object_has_a_paint_named_in_its_captions(painted):
    anns = list(painted.annotations.values())
    assert anns and all(a.paint in PAINT_NAMES for a in anns)
    for a in anns:
        assert caption_colour(a.captions["final_caption"]) == a.paint
        assert caption_colour(a.captions["attribute_caption"]) == a.paint
        assert caption_colour(a.captions["depth_caption"]) is None  # only the object's naming carries it
    assert set(collections.Counter(a.paint for a in anns)) == set(PAINT_NAMES)


def test_paint_is_independent_of_class_place_and_motion(painted):
    from scipy.stats import chi2

    anns = [a for a in painted.annotations.values() if a.detection is not None]
    facts = {
        "class": [a.detection for a in anns],
        "sector": [direction_phrase(a.box[0], a.box[1]) for a in anns],
        "moving": [str(math.hypot(a.box[7], a.box[8]) > 0.3) for a in anns],
    }
    for name, values in facts.items():
        stat, dof = _chi2_independence(list(zip(values, [a.paint for a in anns])))
        assert chi2.sf(stat, dof) > 0.01, (name, stat, dof)


def test_paint_draws_leave_the_scene_draws_alone(tmp_path, monkeypatch):
    first = generate_synthetic_dataset(tmp_path / "a", paint=True, **SMALL)
    # another paint stream: every box, class and caption but the colour word stays
    monkeypatch.setattr(generator, "draw_paints", lambda seed, scene, n: [PAINT_NAMES[(scene + i) % 4]
                                                                          for i in range(n)])
    second = generate_synthetic_dataset(tmp_path / "b", paint=True, **SMALL)
    assert first.annotations.keys() == second.annotations.keys()
    changed = 0
    for token, a in first.annotations.items():
        b = second.annotations[token]
        assert a.detection == b.detection and np.array_equal(a.box, b.box)
        assert strip_colour(a.captions["final_caption"]) == strip_colour(b.captions["final_caption"])
        changed += a.paint != b.paint
    assert changed > 0


def test_lookalike_classes_share_size_and_motion_and_nothing_else_changes():
    kinds = painted_kinds()
    pair = [k for k in kinds.values() if k.detection in LOOKALIKE_CLASSES]
    assert {k.detection for k in pair} == set(LOOKALIKE_CLASSES)
    assert len({(k.size, k.moving_prob, k.speed) for k in pair}) == 1 and pair[0].size == LOOKALIKE_SIZE
    others = [c for c, k in KINDS.items() if k.detection not in LOOKALIKE_CLASSES]
    assert all(kinds[c] == KINDS[c] for c in others)


def test_faces_show_the_paint_and_the_lookalikes_a_trim_at_the_bottom():
    camera = CAMERA_RIG[0]  # CAM_FRONT, looking along +x
    box = np.array([[12.0, 0.0, 1.5, *LOOKALIKE_SIZE, math.pi]])  # the front face looks at the camera
    size = (64, 36)
    plain = render_camera(box, [PAINTS["blue"]], camera, size)
    trimmed = render_camera(box, [PAINTS["blue"]], camera, size, trims=[TRIMS["truck"]], trim_height=0.35)
    body = face_colour(PAINTS["blue"], 1.0, 1.0, "sunny", "day")
    trim = face_colour(TRIMS["truck"], 1.0, 1.0, "sunny", "day")
    column = size[0] // 2
    painted_rows = [r for r in range(size[1]) if tuple(plain[r, column]) == body]
    assert painted_rows  # the face is the paint colour
    rows = painted_rows[0], painted_rows[-1]
    assert tuple(trimmed[rows[0], column]) == body and tuple(trimmed[rows[1], column]) == trim


def test_caption_colour_and_strip_colour():
    assert caption_colour("A Yellow bus.") == "yellow" and caption_colour("A redwood car.") is None
    assert strip_colour("A green bicycle with a rider about 5 meters away, riding away.") == (
        "A bicycle with a rider about 5 meters away, riding away.")
    assert colour_index(["A blue car.", "A car.", ""]) == [1 + PAINT_NAMES.index("blue"), 0, 0]


def test_paint_must_be_a_bool(tmp_path):
    with pytest.raises(MTAConfigError, match="paint"):
        generate_synthetic_dataset(tmp_path / "x", paint="yes", **SMALL)


def test_unpainted_data_is_unchanged_by_the_option(tmp_path):
    default = generate_synthetic_dataset(tmp_path / "a", **SMALL)
    off = generate_synthetic_dataset(tmp_path / "b", paint=False, **SMALL)
    for token, a in default.annotations.items():
        assert a.paint is None and a.captions == off.annotations[token].captions
    image = next((tmp_path / "a" / "samples" / "CAM_FRONT").iterdir()).name
    assert (tmp_path / "a" / "samples" / "CAM_FRONT" / image).read_bytes() == (
        tmp_path / "b" / "samples" / "CAM_FRONT" / image).read_bytes()
