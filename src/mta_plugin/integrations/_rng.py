"""The random streams of one process as plain data: saved with a checkpoint, restored when a run resumes.

Neither mmengine 0.10 nor mmcv 1.x saves them. A resumed run then draws other dropout masks, other
positive subsets (TOD3Cap's ``torch.randperm`` in ``caption_head``), other augmentations, and it no
longer follows the run that was not interrupted, with MTA or without. The integrations' hooks store
:func:`rng_state` in the checkpoint and give it back to :func:`set_rng_state` on resume.

The state holds only tensors, ints, floats, lists and dicts, so a checkpoint that holds it still
loads with ``torch.load(..., weights_only=True)``.
"""

from __future__ import annotations

import random
import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from mta_plugin.errors import MTAError, MTAWarning

_KEYS = ("torch", "cuda", "numpy", "python")


def rng_state() -> dict[str, Any]:
    """This process's torch (CPU and initialised CUDA), NumPy and Python ``random`` states.

    Example:
        >>> state = rng_state()
        >>> a = torch.rand(2)
        >>> set_rng_state(state)
        >>> torch.equal(torch.rand(2), a)
        True
    """
    _, keys, pos, has_gauss, cached_gaussian = np.random.get_state(legacy=True)
    version, internal, gauss_next = random.getstate()
    cuda = torch.cuda.is_available() and torch.cuda.is_initialized()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if cuda else [],
        "numpy": {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos), "has_gauss": int(has_gauss),
                  "cached_gaussian": float(cached_gaussian)},
        "python": {"version": int(version), "internal": list(internal), "gauss_next": gauss_next},
    }


def set_rng_state(state: Mapping[str, Any]) -> None:
    """Put back the streams saved by :func:`rng_state`.

    CUDA generators are restored when this process has as many CUDA devices as the saved state;
    otherwise an :class:`~mta_plugin.errors.MTAWarning` says that they were not.

    Raises:
        MTAError: ``state`` is not what :func:`rng_state` returns.
    """
    if not isinstance(state, Mapping) or set(state) != set(_KEYS):
        got = sorted(state) if isinstance(state, Mapping) else type(state).__name__
        raise MTAError(f"Expected a saved random state with keys {list(_KEYS)}, got {got}")
    torch.set_rng_state(state["torch"])
    cuda = list(state["cuda"])
    if cuda and torch.cuda.is_available() and torch.cuda.device_count() == len(cuda):
        torch.cuda.set_rng_state_all(cuda)
    elif cuda:
        have = torch.cuda.device_count() if torch.cuda.is_available() else 0
        warnings.warn(f"The saved random state has {len(cuda)} CUDA generators, this process has {have}: the CUDA "
                      "streams were not restored (dropout on the GPU draws other masks than the run that saved it)",
                      MTAWarning, stacklevel=2)
    np_state = state["numpy"]
    np.random.set_state(("MT19937", np_state["keys"].numpy().astype(np.uint32), np_state["pos"],
                         np_state["has_gauss"], np_state["cached_gaussian"]))
    py_state = state["python"]
    random.setstate((py_state["version"], tuple(py_state["internal"]), py_state["gauss_next"]))
