"""The docstring examples of the text package run and print what they claim."""

from __future__ import annotations

import doctest
import importlib

import pytest

# minilm's examples load the real model; they are covered by test_text_minilm instead.
MODULES = ["_io", "cache", "factory", "hashing", "hf_clip", "precomputed", "protocol"]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(f"mta_plugin.text.{name}")
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
    assert result.failed == 0
    assert result.attempted > 0 or name == "factory"
