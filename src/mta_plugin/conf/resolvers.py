"""OmegaConf resolvers used by the packaged configs.

``${mta_text_path:VAR}`` reads the text encoder's model folder from the environment
variable ``VAR``. When ``VAR`` is unset it resolves to ``null`` if MTA is off
(``mta.enabled: false``: a baseline run needs no text encoder), and otherwise raises
an :class:`~mta_plugin.errors.MTAConfigError` that names both ways of giving the
path: the override key of the node and the variable. An override of the key
(``mta.text_encoder.name_or_path=/models/clip``) replaces the interpolation, so the
variable is not read at all.
"""

from __future__ import annotations

import os
from typing import Any

from omegaconf import OmegaConf

from mta_plugin.errors import MTAConfigError

TEXT_PATH_RESOLVER = "mta_text_path"


def text_path_from_env(variable: str, _node_: Any = None, _root_: Any = None) -> str | None:
    """The value of ``variable``; ``None`` when unset and MTA is off; an error naming key and variable otherwise."""
    value = os.environ.get(variable)
    if value:
        return value
    mta = _root_.get("mta") if _root_ is not None else None
    if mta is not None and not bool(mta.get("enabled", True)):
        return None
    key = _node_._get_full_key(None) if _node_ is not None else "mta.text_encoder.name_or_path"
    raise MTAConfigError(
        f"Expected the text encoder's model folder in `{key}` or in the environment variable `{variable}`, "
        f"got neither. HINT: add the override `{key}=/path/to/clip` or `export {variable}=/path/to/clip` "
        "(a local folder of a CLIP model, e.g. openai/clip-vit-base-patch32 saved with save_pretrained)."
    )


def register_resolvers() -> None:
    """Register the resolvers once (importing :mod:`mta_plugin.conf` calls this)."""
    if not OmegaConf.has_resolver(TEXT_PATH_RESOLVER):
        OmegaConf.register_new_resolver(TEXT_PATH_RESOLVER, text_path_from_env)
