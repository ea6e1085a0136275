"""Build a text encoder from a config node."""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping
from typing import Any

from mta_plugin._fileio import to_plain
from mta_plugin.errors import MTAConfigError
from mta_plugin.text.hashing import HashingTextEncoder
from mta_plugin.text.hf_clip import HFCLIPTextEncoder
from mta_plugin.text.minilm import MiniLMTextEncoder
from mta_plugin.text.precomputed import PrecomputedTextEmbeddings
from mta_plugin.text.protocol import TextEncoder

ENCODER_KINDS: dict[str, Callable[..., TextEncoder]] = {
    "minilm": MiniLMTextEncoder,
    "hf_clip": HFCLIPTextEncoder,
    "precomputed": PrecomputedTextEmbeddings,
    "hashing": HashingTextEncoder,
}


def _check_options(kind: str, factory: Callable[..., Any], options: dict[str, Any]) -> None:
    accepted = [
        name
        for name, parameter in inspect.signature(factory).parameters.items()
        if parameter.kind in (parameter.POSITIONAL_OR_KEYWORD, parameter.KEYWORD_ONLY)
    ]
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise MTAConfigError(
            f"Expected text encoder options for kind {kind!r} to be among {accepted}, "
            f"got unknown {unknown}"
        )


def build_text_encoder(cfg: Any = None) -> TextEncoder:
    """Create the frozen text encoder a config describes.

    Accepted forms: ``None`` (the default MiniLM encoder); an object already
    following :class:`TextEncoder` (returned as is); a Hydra node with
    ``_target_`` (instantiated with ``hydra.utils.instantiate``); or a node
    ``{kind: minilm | hf_clip | precomputed | hashing, **options}`` whose
    options are the keyword arguments of :class:`MiniLMTextEncoder`,
    :class:`HFCLIPTextEncoder`, :class:`PrecomputedTextEmbeddings` or
    :class:`HashingTextEncoder`.

    Raises:
        MTAConfigError: Unknown kind or option, or a ``_target_`` that does not
            build a :class:`TextEncoder`.

    Example:
        >>> build_text_encoder({"kind": "hashing", "dim": 8}).dim
        8
    """
    if cfg is None:
        cfg = {"kind": "minilm"}
    if isinstance(cfg, TextEncoder) and not isinstance(cfg, Mapping):
        return cfg
    options = to_plain(cfg)
    if not isinstance(options, dict):
        raise MTAConfigError(
            "Expected the text encoder config to be a mapping such as {kind: minilm}, "
            f"got {type(cfg).__name__}"
        )
    if "_target_" in options:
        from hydra.utils import instantiate

        encoder = instantiate(options)
        if not isinstance(encoder, TextEncoder):
            raise MTAConfigError(
                f"Expected `_target_` {options['_target_']!r} to build a TextEncoder "
                f"(`identity`, `dim`, `encode`), got {type(encoder).__name__}"
            )
        return encoder
    kind = options.pop("kind", None)
    if kind not in ENCODER_KINDS:
        raise MTAConfigError(
            f"Expected text encoder `kind` to be one of {sorted(ENCODER_KINDS)}, got {kind!r}"
        )
    factory = ENCODER_KINDS[kind]
    _check_options(kind, factory, options)
    return factory(**options)
