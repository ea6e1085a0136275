"""Lightning's ``MLFlowLogger`` with metric names MLflow can store, and its local file store usable on MLflow 3.

Two things break ``mta-train logger=mlflow`` with Lightning's class as it is:

* MLflow's file store keeps each metric in a file named by the metric, ``/`` making folders, so ``val/mAP`` and
  ``val/mAP/rare`` (both written by the after-fit evaluation) cannot coexist: the second raises
  ``NotADirectoryError``. Here a key under a path that is already a metric of the run has that ``/`` replaced by
  ``_`` (``val/mAP/rare`` -> ``val/mAP_rare``), parents first within one call; a metric logged later under a
  name that is already a folder goes to ``<name>/value``. Other stores (a server, a database) keep the ``/``.
* Lightning drops every character MLflow refuses, so ``val/BLEU-4@0.5`` arrives as ``val/BLEU-40.5``. Here
  ``@`` becomes ``_at_`` (``val/BLEU-4_at_0.5``) and any other refused character ``_``.

And MLflow >= 3 refuses a file store (``file:`` URI, "in maintenance mode") unless ``MLFLOW_ALLOW_FILE_STORE``
is true; it is the only local store ``mlflow-skinny`` can write (a database store needs SQLAlchemy), so a
``file:`` tracking URI sets it when the environment does not say otherwise.
"""

from __future__ import annotations

import functools
import inspect
import os
import re
from collections.abc import Mapping
from typing import Any

from lightning.pytorch.loggers import MLFlowLogger as _LightningMLFlowLogger
from lightning.pytorch.utilities import rank_zero_only
from typing_extensions import override

_REFUSED = re.compile(r"[^a-zA-Z0-9_/. -]")


def mlflow_metric_name(key: str) -> str:
    """``key`` with the characters MLflow refuses replaced readably: ``@`` -> ``_at_``, any other -> ``_``.

    Example:
        >>> mlflow_metric_name("val/CIDEr@0.5"), mlflow_metric_name("val/GT-CIDEr")
        ('val/CIDEr_at_0.5', 'val/GT-CIDEr')
    """
    return _REFUSED.sub("_", key.replace("@", "_at_"))


class MTAMLFlowLogger(_LightningMLFlowLogger):
    """Lightning's ``MLFlowLogger`` (same arguments) whose metric names survive MLflow, its file store included.

    Takes exactly the arguments of Lightning's class (its signature is this one's, so ``mta-train`` checks a
    config's keys against it).
    """

    @functools.wraps(_LightningMLFlowLogger.__init__)
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        bound = inspect.signature(_LightningMLFlowLogger.__init__).bind(self, *args, **kwargs)
        bound.apply_defaults()
        uri = bound.arguments["tracking_uri"]  # Lightning falls back to `file:<save_dir>` when it is empty
        self._file_store = not uri or str(uri).startswith("file:")
        if self._file_store:
            os.environ.setdefault("MLFLOW_ALLOW_FILE_STORE", "true")
        super().__init__(*args, **kwargs)
        self._leaves: set[str] = set()  # metric names stored so far (file store: files)
        self._folders: set[str] = set()  # their parent paths (file store: folders)

    @override
    @rank_zero_only
    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        renamed: dict[str, float] = {}
        for key in sorted(metrics, key=lambda k: k.count("/")):  # parents before their children
            renamed[self._storable(mlflow_metric_name(key))] = metrics[key]
        super().log_metrics(renamed, step=step)

    def _storable(self, name: str) -> str:
        """``name``, or the name the file store can hold next to the metrics already stored (and remember it)."""
        if self._file_store:
            parts = name.split("/")
            for i in range(1, len(parts)):
                if "/".join(parts[:i]) in self._leaves:  # a metric already is a file there: join with `_`
                    parts[i - 1: i + 1] = [f"{parts[i - 1]}_{parts[i]}"]
                    return self._storable("/".join(parts))
            if name in self._folders:
                name = f"{name}/value"
        self._leaves.add(name)
        parts = name.split("/")
        self._folders.update("/".join(parts[:i]) for i in range(1, len(parts)))
        return name
