"""The word-level caption tokenizer."""

from __future__ import annotations

import pytest

from mta_plugin.errors import DataFormatError, MTAConfigError
from mta_plugin.reference import build_word_tokenizer, load_tokenizer

CAPTIONS = [
    "A black car is parked 10.5 meters ahead, on the left.",
    "The pedestrian's walking towards the bus.",
]


def test_special_tokens_and_round_trip():
    tok = build_word_tokenizer(CAPTIONS)
    assert (tok.pad_token_id, tok.unk_token_id, tok.bos_token_id, tok.eos_token_id) == (0, 1, 2, 3)
    ids = tok(CAPTIONS[0], add_special_tokens=False).input_ids
    assert tok.convert_ids_to_tokens(ids)[:7] == ["a", "black", "car", "is", "parked", "10.5", "meters"]
    assert tok.decode(ids) == CAPTIONS[0].lower()
    assert tok.decode(tok(CAPTIONS[1], add_special_tokens=False).input_ids) == CAPTIONS[1].lower()
    # one vocabulary entry per distinct word / mark, plus the four special tokens
    words = {"a", "black", "car", "is", "parked", "10.5", "meters", "ahead", ",", "on", "the",
             "left", ".", "pedestrian", "'s", "walking", "towards", "bus"}
    assert len(tok) == len(words) + 4
    assert tok("zebra", add_special_tokens=False).input_ids == [tok.unk_token_id]


def test_save_and_load(tmp_path):
    tok = build_word_tokenizer(CAPTIONS, save_dir=tmp_path / "tok")
    assert (tmp_path / "tok" / "tokenizer.json").is_file()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tokenizer-")]
    again = load_tokenizer(tmp_path / "tok")
    text = "the black bus is parked on the left."
    assert again(text, add_special_tokens=False).input_ids == tok(text, add_special_tokens=False).input_ids
    assert again.eos_token_id == tok.eos_token_id and again.pad_token_id == tok.pad_token_id


def test_bad_corpus_and_path(tmp_path):
    with pytest.raises(DataFormatError, match="at least one caption"):
        build_word_tokenizer([])
    with pytest.raises(DataFormatError, match="single string"):
        build_word_tokenizer("a car")
    with pytest.raises(DataFormatError, match=r"captions\[1\]"):
        build_word_tokenizer(["a car", 3])
    with pytest.raises(MTAConfigError, match="tokenizer folder"):
        load_tokenizer(tmp_path / "missing")
