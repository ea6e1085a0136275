"""TOD3Cap captions: join by token, counted fallbacks, malformed files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mta_plugin.data import CaptionTable, NuScenesCaptionDataModule
from mta_plugin.data.captions import CaptionStats
from mta_plugin.errors import DataFormatError, MTAWarning


def test_table_counts_missing_records_and_missing_final_caption() -> None:
    table = CaptionTable(
        {
            "a": {"final_caption": "A parked car.", "depth_caption": "It is about 3 meters away."},
            "b": {"attribute_caption": "A car."},  # no final_caption (as in the released file)
            "c": {"final_caption": None},
            "d": {"final_caption": "   "},
        }
    )
    captions, stats = table.final_captions(["a", "b", "c", "d", "e", "e"])
    assert captions == ["A parked car."] + ["The object is ignored"] * 5
    assert (stats.total, stats.missing_record, stats.missing_final_caption) == (6, 2, 3)
    assert stats.num_fallbacks == 5
    assert table.record("a")["depth_caption"] == "It is about 3 meters away."


def test_configurable_fallback() -> None:
    table = CaptionTable({}, fallback="No caption.")
    assert table.final_caption("x") == "No caption."
    with pytest.raises(DataFormatError, match="fallback"):
        CaptionTable({}, fallback="")


def test_dataset_joins_captions_by_token_and_warns_with_counts(tiny_dataset) -> None:
    truth = tiny_dataset.annotations
    dm = NuScenesCaptionDataModule(tiny_dataset.root, image_size=(64, 36))
    with pytest.warns(MTAWarning) as record:
        ds = dm.dataset("train")
    expected = CaptionStats()
    for index in range(len(ds)):
        for token, caption in zip(ds.ann_tokens_of(index), ds.captions_of(index), strict=True):
            expected.total += 1
            written = truth[token].captions
            if written is None:
                expected.missing_record += 1
                assert caption == "The object is ignored"
            elif "final_caption" not in written:
                expected.missing_final_caption += 1
                assert caption == "The object is ignored"
            else:
                assert caption == written["final_caption"]
    assert ds.caption_stats == expected
    assert expected.missing_record > 0 and expected.missing_final_caption > 0
    messages = [str(w.message) for w in record if issubclass(w.category, MTAWarning)]
    assert len(messages) == 1
    assert (
        f"{expected.num_fallbacks} of {expected.total} objects" in messages[0]
        and f"{expected.missing_record} without a record" in messages[0]
        and f"{expected.missing_final_caption} with a record lacking" in messages[0]
    )
    assert "final_caption_bbox_token.json" in messages[0]


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ('{"abc": {"final_caption": "A car', "valid JSON"),  # truncated
        ('[{"final_caption": "A car."}]', "JSON object keyed by sample_annotation token, got list"),
        ('{"abc": "A car."}', "record 'abc'.*got str"),
        ('{"abc": ["A car."]}', "record 'abc'.*got list"),
        ('{"abc": {"final_caption": 12}}', "`final_caption` of record 'abc'.*got int"),
        ('{"abc": {"final_caption": "ok", "motion_caption": {}}}', "`motion_caption` of record"),
    ],
)
def test_malformed_caption_files_name_the_file_and_record(
    tmp_path: Path, content: str, match: str
) -> None:
    path = tmp_path / "final_caption_bbox_token.json"
    path.write_text(content)
    with pytest.raises(DataFormatError, match=match) as info:
        CaptionTable.from_file(path)
    assert str(path) in str(info.value)


def test_missing_caption_file(tmp_path: Path) -> None:
    with pytest.raises(DataFormatError, match="no such file"):
        CaptionTable.from_file(tmp_path / "nope.json")


def test_generated_records_have_all_sub_captions(tiny_dataset) -> None:
    data = json.loads((tiny_dataset.root / "final_caption_bbox_token.json").read_text())
    full = [r for r in data.values() if "final_caption" in r]
    assert full
    for record in full:
        assert set(record) == {
            "final_caption",
            "attribute_caption",
            "depth_caption",
            "localization_caption",
            "motion_caption",
            "map_caption",
        }
        assert all(isinstance(v, str) and v for v in record.values())
