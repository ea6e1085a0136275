"""Shared fixtures and helpers of the metrics tests."""

from __future__ import annotations

import random
import shutil
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

JAVA = shutil.which("java")
needs_java = pytest.mark.skipif(JAVA is None, reason="no Java runtime: the PTB and METEOR jars cannot run")

@pytest.fixture(scope="session")
def coco_meteor():
    """One pycocoevalcap METEOR process for the whole session (a JVM start costs ~10 s)."""
    if JAVA is None:
        pytest.skip("no Java runtime: the METEOR jar cannot run")
    from pycocoevalcap.meteor.meteor import Meteor

    meteor = Meteor()
    yield meteor
    del meteor


@pytest.fixture(scope="session")
def meteor_scorer(coco_meteor):
    """This package's shared METEOR process (the one DenseCaptioning uses)."""
    if JAVA is None:
        pytest.skip("no Java runtime: the METEOR jar cannot run")
    from mta_plugin.metrics.functional.meteor import shared_meteor_scorer

    scorer = shared_meteor_scorer()
    scorer.start()  # loads while the reference's JVM loads too
    yield scorer
    scorer.close()


def coco_meteor_scores(meteor, hyps, refs):
    """pycocoevalcap's METEOR (corpus, per-sample) on tokenized captions."""
    gts = {i: list(r) for i, r in enumerate(refs)}
    res = {i: [h] for i, h in enumerate(hyps)}
    corpus, per_sample = meteor.compute_score(gts, res)
    return corpus, per_sample


_COLOURS = ["white", "black", "grey", "silver", "red", "dark-blue", "yellow"]
_OBJECTS = ["sedan", "SUV", "pickup truck", "bus", "trailer", "pedestrian", "cyclist", "traffic cone",
            "barrier", "motorcycle", "construction vehicle"]
_PLACES = ["in front of the ego car", "to the left-front", "behind the ego car", "on the right side",
           "at the intersection", "near the sidewalk", "in the opposite lane", "next to a parked car"]
_STATES = ["is parked", "is moving forward", "is stopped", "is walking", "is standing", "is turning left",
           "isn't moving", "can't be seen clearly", "is waiting (at a red light)"]


def caption(rng: random.Random) -> str:
    """A TOD3Cap-style caption with the punctuation such captions contain."""
    dist = rng.choice([f"{rng.randint(1, 60)}", f"{rng.uniform(1, 60):.1f}", f"{rng.uniform(1, 60):.2f}"])
    parts = [
        f"A {rng.choice(_COLOURS)} {rng.choice(_OBJECTS)} {rng.choice(_STATES)}",
        rng.choice([f"about {dist} meters away", f"{dist} m away", f"roughly {dist}m away", ""]),
        rng.choice(_PLACES),
    ]
    text = " ".join(p for p in parts if p)
    if rng.random() < 0.5:
        text += rng.choice([", and it's", "; it is", " - it is", ": the object is"]) + " " + rng.choice(
            ["moving at 2.5 m/s", "stationary", "\"slow\"", "going to turn", "30% occluded", "the 2nd one"])
    text += rng.choice([".", ".", "!", "", " ."])
    if rng.random() < 0.3:
        text += " " + rng.choice(["It's the ego car's neighbour.", "Then it stops.", "(Partly hidden.)"])
    return text


def short_sentence(rng: random.Random, vocab: list[str], max_len: int = 12, min_len: int = 0) -> str:
    return " ".join(rng.choice(vocab) for _ in range(rng.randint(min_len, max_len)))
