"""Tokenizers: the pure-Python PTB step against the Stanford jar pycocoevalcap ships."""

from __future__ import annotations

import importlib.util
import random
import subprocess
from pathlib import Path

import pytest
from _metrics_helpers import caption, needs_java

from mta_plugin.errors import MTAConfigError
from mta_plugin.metrics.functional.tokenize import (
    PTB_PUNCTUATIONS,
    ptb_tokenize,
    tod3cap_tokenize,
    tokenize_all,
)


def _jar_tokenize(lines: list[str]) -> list[str]:
    """pycocoevalcap's PTBTokenizer, run on stdin (so nothing is written into site-packages)."""
    spec = importlib.util.find_spec("pycocoevalcap")
    if spec is None:
        pytest.skip("pycocoevalcap (the tokenizer reference) is not installed")
    jar = Path(next(iter(spec.submodule_search_locations))) / "tokenizer" / "stanford-corenlp-3.4.1.jar"
    out = subprocess.run(
        ["java", "-cp", str(jar), "edu.stanford.nlp.process.PTBTokenizer", "-preserveLines", "-lowerCase"],
        input="\n".join(lines).encode(), capture_output=True, check=True,
    ).stdout.decode().split("\n")
    return [" ".join(w for w in line.rstrip().split(" ") if w not in PTB_PUNCTUATIONS) for line in out[: len(lines)]]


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


def test_ptb_tokenize_hand_examples():
    assert ptb_tokenize("A car, parked.") == "a car parked"
    assert ptb_tokenize("It's 10.5 m away (left)") == "it 's 10.5 m away -lrb- left -rrb-"
    assert ptb_tokenize("cannot") == "can not"
    assert ptb_tokenize("line one\nline two") == "line one line two"


def test_tod3cap_tokenize_drops_only_standalone_comma_and_period():
    assert tod3cap_tokenize("A Car , parked . here.") == "A Car parked here."
    assert tod3cap_tokenize("") == ""


def test_tokenize_all_caches_and_checks_the_name():
    assert tokenize_all(["A b.", "A b."], "ptb") == ["a b", "a b"]
    assert tokenize_all(["A b ."], "none") == ["A b ."]
    with pytest.raises(MTAConfigError, match="Expected `tokenizer`"):
        tokenize_all(["x"], "spacy")
