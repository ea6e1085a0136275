"""tests/mmcv1 need their own environment: mmcv 1.7.2 (without ops), torch 2.14.1, torchvision 0.29.1.

``bash tests/mmcv1/run.sh`` builds it (``.mmcv1-venv/``, reused while complete) and runs these tests in it.
In the main environment, which has no mmcv, every module here is skipped with a reason that says so
(``pytest.importorskip`` at its top; ``-rs`` shows it). ``run.sh`` sets ``MTA_MMCV1_REQUIRED=1``: then a
missing or other mmcv is an error here, never a skip.
"""

from __future__ import annotations

import importlib.util
import os
import time
import types

import pytest
import torch

EXPECTED_MMCV = "1.7.2"

if os.environ.get("MTA_MMCV1_REQUIRED") == "1":
    import mmcv
    import mmcv.runner  # noqa: F401  (raises here, loudly, if the runner does not import)

    if mmcv.__version__ != EXPECTED_MMCV:
        raise RuntimeError(f"Expected mmcv {EXPECTED_MMCV} for tests/mmcv1, got {mmcv.__version__} ({mmcv.__file__})")

if importlib.util.find_spec("mmcv") is not None:  # only where these tests run: the main suite keeps its threads
    torch.set_num_threads(1)  # tiny models: threads only contend on a 2-core machine (run.sh: OMP_NUM_THREADS=1)


@pytest.fixture(autouse=True, scope="session")
def _no_epoch_pause():
    """mmcv's runners sleep 2 s at each epoch start and loader restart (a guard against worker deadlocks);
    the tests' loaders have no workers, so the pause only costs time."""
    if importlib.util.find_spec("mmcv") is None:
        yield
        return
    from mmcv.runner import epoch_based_runner, iter_based_runner

    shim = types.SimpleNamespace(**{name: getattr(time, name) for name in dir(time) if not name.startswith("_")})
    shim.sleep = lambda seconds: None
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(epoch_based_runner, "time", shim)
        patch.setattr(iter_based_runner, "time", shim)
        yield
