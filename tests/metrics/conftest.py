"""Fixtures of the metrics tests: session-wide METEOR processes (a JVM start costs ~10 s)."""

from __future__ import annotations

import shutil

import pytest

JAVA = shutil.which("java")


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
