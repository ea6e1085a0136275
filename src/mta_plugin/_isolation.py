"""Attaching MTA must change nothing about the user's run but the loss.

Three things an attach does could leak into the stack's training:

* the **probe forward** (run to infer head widths) draws random numbers — dropout, random
  inputs — and updates module buffers — BatchNorm running statistics, ``num_batches_tracked``;
* the **heads' initialisation** draws from the global torch stream, which also seeds the
  ``RandomSampler`` of the first epoch, the caption subsampling, dropout, ...;
* building the **text encoder** may initialise modules before loading their weights.

:func:`preserved_rng` restores every random stream the stack may read (torch's CPU generator, the
CUDA generators, Python's ``random`` and NumPy's global state); :func:`preserved_buffers` restores
every buffer of a module and the ``training`` flag of each submodule; :func:`seeded_cpu_rng` gives
the heads their own stream (``mta.seed``) without consuming the user's.
"""

from __future__ import annotations

import random
from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import nn


def _cuda_devices_in_use() -> list[int]:
    """CUDA devices whose generator already exists (forking an uninitialised CUDA would initialise it)."""
    if not torch.cuda.is_available() or not torch.cuda.is_initialized():
        return []
    return list(range(torch.cuda.device_count()))


@contextmanager
def preserved_rng() -> Iterator[None]:
    """Run the block, then put torch (CPU and initialised CUDA), ``random`` and NumPy streams back as they were."""
    py_state = random.getstate()
    try:
        import numpy as np

        np_state = np.random.get_state()
    except ImportError:  # pragma: no cover - numpy is a core dependency
        np, np_state = None, None
    try:
        with torch.random.fork_rng(devices=_cuda_devices_in_use()):
            yield
    finally:
        random.setstate(py_state)
        if np is not None:
            np.random.set_state(np_state)


@contextmanager
def preserved_buffers(model: nn.Module) -> Iterator[None]:
    """Run the block, then restore every buffer of ``model`` (values in place) and every ``training`` flag.

    BatchNorm's running mean / variance and ``num_batches_tracked`` move in a training-mode forward;
    a probe that only needs shapes must leave them as they were. Buffers are restored in place, so
    references held elsewhere stay valid; a buffer the block replaced or resized is put back by name.
    """
    saved = {name: buf.detach().clone() for name, buf in model.named_buffers() if buf is not None}
    modes = {name: module.training for name, module in model.named_modules()}
    try:
        yield
    finally:
        with torch.no_grad():
            for name, value in saved.items():
                owner_path, _, attr = name.rpartition(".")
                owner = model.get_submodule(owner_path)
                current = owner._buffers.get(attr)
                if current is not None and current.shape == value.shape and current.dtype == value.dtype:
                    current.copy_(value)
                else:
                    owner._buffers[attr] = value
        for name, module in model.named_modules():
            if name in modes:
                module.training = modes[name]


@contextmanager
def seeded_cpu_rng(seed: int) -> Iterator[None]:
    """Draw from a CPU stream seeded with ``seed`` inside the block; the user's streams are untouched after it.

    Only the CPU generator is seeded (``torch.manual_seed`` would also queue a CUDA seed for later), so
    build modules on the CPU inside the block and move them afterwards.
    """
    with preserved_rng():
        torch.random.default_generator.manual_seed(int(seed))
        yield
