"""Tokenizers: the pure-Python PTB step against the Stanford jar pycocoevalcap ships."""

from __future__ import annotations

import importlib.util
import random
import subprocess
from pathlib import Path

import pytest

from mta_plugin.errors import MTAConfigError
from mta_plugin.metrics.functional.tokenize import (
    _KEEP_PERIOD,
    _KEEP_PERIOD_BEFORE_DIGIT,
    _SENTENCE_STARTS,
    PTB_PUNCTUATIONS,
    ptb_tokenize,
    tod3cap_tokenize,
    tokenize_all,
)
from tests.metrics._metrics_helpers import caption, needs_java


def _jar_tokenize(lines: list[str]) -> list[str]:
    """pycocoevalcap's PTBTokenizer, run on stdin (so nothing is written into site-packages).

    The jar reads its input as one text, so a caption ending in ``b.`` or ``no.`` is
    tokenized according to the start of the *next* line. A neutral line ``x`` after each
    caption makes every caption its own text, which is what ``ptb_tokenize`` models.
    """
    spec = importlib.util.find_spec("pycocoevalcap")
    if spec is None:
        pytest.skip("pycocoevalcap (the tokenizer reference) is not installed")
    jar = Path(next(iter(spec.submodule_search_locations))) / "tokenizer" / "stanford-corenlp-3.4.1.jar"
    out = subprocess.run(
        ["java", "-cp", str(jar), "edu.stanford.nlp.process.PTBTokenizer", "-preserveLines", "-lowerCase"],
        input="".join(f"{line}\nx\n" for line in lines).encode(), capture_output=True, check=True,
    ).stdout.decode().split("\n")
    assert out[1:2 * len(lines):2] == ["x"] * len(lines)
    return [" ".join(w for w in line.rstrip().split(" ") if w not in PTB_PUNCTUATIONS)
            for line in out[: 2 * len(lines): 2]]


@needs_java
def test_ptb_tokenize_equals_the_stanford_jar_on_driving_captions():
    rng = random.Random(7)
    lines = [caption(rng) for _ in range(400)] + [
        "The pedestrian (an adult) is walking; it's moving \"slowly\" to the left-front.",
        "Don't stop: the truck can't turn! They're gonna cannot wanna go? I'm 3rd, 1,000 cars and 10% of $5.",
        "A grey bus -- with a red/blue sign & lights... e.g. U.S. roads [left] {x}",
        "Car's trailer isn't there'll we've you'd 'quoted' a-b 10m 2.5m/s 45 x*y",
        "The car is 12.34 m away. It moves at 3 m/s.Next to it",
        "o'clock O'Brien ma'am .25 +12 ---- .... #tag",
        "A   double  space\ttab",
        "",
        "car",
    ]
    assert [ptb_tokenize(line) for line in lines] == _jar_tokenize(lines)


_NOT_ABBREVIATIONS = ["approx", "may", "sat", "mass", "pa", "wash", "la", "me", "mm", "eg", "ie", "vol", "km",
                      "min", "max", "hwy", "avg", "car", "road", "lane", "it", "is", "ok", "in"]
_FOLLOWERS = ["the", "a", "cars", "5", "12.5", "Smith", "And", "I", "By", "Road", "(x)", ",", ";", ":", ")", "'s"]


def _case(rng: random.Random, word: str) -> str:
    return rng.choice([word, word.capitalize(), word.upper()])


def _abbreviation_caption(rng: random.Random) -> str:
    """A caption dense in abbreviations, initials, ``no.``-like words and sentence starts."""
    words = [*sorted(_KEEP_PERIOD), *sorted(_KEEP_PERIOD_BEFORE_DIGIT), *_NOT_ABBREVIATIONS, *"abcjmpxyz",
             "u.s", "e.g", "i.e", "a.m", "p.m", "ph.d", "n.y"]  # sorted: a set's order changes with the hash seed
    followers = [*_FOLLOWERS, *_SENTENCE_STARTS, *(w.upper() for w in _SENTENCE_STARTS[:12])]
    parts = [rng.choice(["The car is", "A truck", "It is", "Pedestrian", "", "Bus route"])]
    for _ in range(rng.randint(1, 4)):
        word = _case(rng, rng.choice(words))
        glue = rng.choice([" ", " ", " ", "", "  ", ", "])
        tail = rng.choice(followers) if rng.random() < 0.85 else ""
        if glue == "" and not tail[:1].isalpha():
            glue = " "  # "no.12.5"-like run-ons are not abbreviation rules (a known difference)
        parts.append(f"{word}.{glue}{tail}" if tail else f"{word}.")
        if rng.random() < 0.5:
            parts.append(rng.choice(["about 10 m away", "to the left", "is parked", "No. 4", "approx. 3 m"]))
    return " ".join(p for p in parts if p).strip()


@needs_java
def test_ptb_abbreviation_rules_equal_the_stanford_jar():
    """Issue 11: ``approx.``, ``no.`` before a capital, initials, and every listed abbreviation."""
    rng = random.Random(11)
    lines = [_abbreviation_caption(rng) for _ in range(1500)] + [
        "it is approx. 10 m away", "The sign says No. 5", "no. The car stops", "say no. then go", "say no.",
        "J. Smith walks", "route a. The bus", "type a.", "e.g. the van", "i.e. The van", "etc. The car",
        "no.5 and fig.3", "no. 5", "no.  5", "approx., about", "car., x", "W. The", "w. Then, x",
    ]
    ours = [ptb_tokenize(line) for line in lines]
    assert ours == _jar_tokenize(lines)
    assert tokenize_all(lines, "ptb") == ours  # the per-chunk fast path gives the same tokens
    assert ours[-18:-14] == ["it is approx 10 m away", "the sign says no. 5", "no the car stops", "say no then go"]


def test_ptb_tokenize_hand_examples():
    assert ptb_tokenize("A car, parked.") == "a car parked"
    assert ptb_tokenize("It's 10.5 m away (left)") == "it 's 10.5 m away -lrb- left -rrb-"
    assert ptb_tokenize("cannot") == "can not"
    assert ptb_tokenize("line one\nline two") == "line one line two"


def test_tod3cap_tokenize_drops_only_standalone_comma_and_period():
    assert tod3cap_tokenize("A Car , parked . here.") == "A Car parked here."
    assert tod3cap_tokenize("") == ""


def test_fast_path_equals_the_full_tokenizer_on_driving_captions():
    rng = random.Random(3)
    lines = [caption(rng) for _ in range(300)] + ["  , . a", "x ,", "-- b", "a\x00b", "no. 5 a. The", "A. b. C.", ""]
    assert tokenize_all(lines + lines[:50], "ptb") == [ptb_tokenize(line) for line in lines + lines[:50]]


def test_tokenize_all_caches_and_checks_the_name():
    assert tokenize_all(["A car.", "A car.", "A b."], "ptb") == ["a car", "a car", "a b."]  # the jar keeps "b."
    assert tokenize_all(["A b ."], "none") == ["A b ."]
    with pytest.raises(MTAConfigError, match="Expected `tokenizer`"):
        tokenize_all(["x"], "spacy")
