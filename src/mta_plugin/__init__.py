"""mta_plugin: Multimodal Task Alignment (BLA + DCA, ICCV 2025) for BEV detection + captioning stacks.

The public API, imported lazily so that ``import mta_plugin`` stays cheap:

* :class:`MTA` — attach taps and heads to any ``nn.Module`` (no Lightning needed).
* :class:`MTAConfig` — the typed ``mta`` config.
* :class:`Objective`, :func:`register_objective` — add an alignment objective beside BLA and DCA.
* :class:`MTACallback`, :class:`MTAMixin` — the Lightning integration.
* :class:`GradientMonitor` — per-group task / BLA / DCA gradient norms and cosine (``mta.monitor``).
* :func:`detached`, :func:`inference_state_dict`, :func:`export_program`,
  :func:`export_onnx`, :func:`compare_to_bare` — bare-model export.
* :func:`caption_mask_from_labels` — the DCA caption mask from Hugging Face ``labels``.

The spine, in the order an attach → step → export call passes through it (``docs/architecture.md``)::

    selectors → taps → config → core (the controller) → objectives/ → heads/ → losses → export → lightning/

Around it: ``text/`` (BLA's frozen text targets and their cache), ``monitor``, ``integrations/``; and the
reference app: ``reference/`` (a TOD3Cap-shaped stack, its evaluation), ``data/``, ``metrics/``, ``cli/`` +
``conf/`` (the ``mta-*`` commands).
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0.dev0"

_EXPORTS = {
    "MTA": "mta_plugin.core",
    "get_mta": "mta_plugin.core",
    "AlignmentOutput": "mta_plugin.core",
    "MTAConfig": "mta_plugin.config",
    "Objective": "mta_plugin.objectives",
    "register_objective": "mta_plugin.objectives",
    "TapSpec": "mta_plugin.taps",
    "TapSet": "mta_plugin.taps",
    "BLAHead": "mta_plugin.heads",
    "DCAHead": "mta_plugin.heads",
    "GradientMonitor": "mta_plugin.monitor",
    "MTACallback": "mta_plugin.lightning",
    "MTAMixin": "mta_plugin.lightning",
    "detached": "mta_plugin.export",
    "inference_state_dict": "mta_plugin.export",
    "export_program": "mta_plugin.export",
    "export_onnx": "mta_plugin.export",
    "compare_to_bare": "mta_plugin.export",
    "caption_mask_from_labels": "mta_plugin.step_inputs",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'mta_plugin' has no attribute {name!r}")
