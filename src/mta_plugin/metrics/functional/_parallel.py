"""Both cores for the scorers: forked processes for Python-level work, threads for numpy passes.

PTB tokenization is pure Python: half of it runs in a forked child (:class:`Deferred`),
which sees the captions without pickling them and sends back its tokens. The n-gram and
ROUGE-L passes are chunked numpy work that releases the GIL: :func:`thread_map` spreads
their chunks over threads. Where fork is unavailable (Windows, macOS default) or inside
a daemonic process (a DataLoader worker) the tokenization runs inline; for a small
corpus everything does. The values are the same either way.
"""

from __future__ import annotations

import gc
import multiprocessing as mp
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import Any

from mta_plugin.errors import MTAConfigError

PARALLEL_MIN_ITEMS = 20_000
"""Below this many items a fork costs more than it saves (``workers=None`` stays inline)."""


@contextmanager
def paused_gc() -> Iterator[None]:
    """Suspend the cyclic garbage collector while millions of short strings and lists are built.

    Those phases create no reference cycles, but every allocation burst triggers a
    generation scan over all live objects: on a TOD3Cap-val corpus that is most of the
    time spent validating the inputs. The previous state is restored afterwards.
    """
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def available_cores() -> int:
    """CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def _can_fork() -> bool:
    return "fork" in mp.get_all_start_methods() and not mp.current_process().daemon


def _a_core_is_free() -> bool:
    """Whether the 1-minute load average leaves a core idle (a busy core makes a fork cost, not pay)."""
    try:
        return os.getloadavg()[0] <= available_cores() - 1
    except OSError:  # pragma: no cover - no load average on this platform
        return True


def resolve_workers(workers: int | None, num_items: int, processes: bool = True) -> int:
    """How many processes (or threads) to use: ``workers``, or for ``None`` 2 on a large corpus with a free core.

    ``processes=False`` asks for threads, which need no ``fork``.

    Raises:
        MTAConfigError: if ``workers`` is not ``None`` or a positive int.
    """
    if workers is not None and (not isinstance(workers, int) or isinstance(workers, bool) or workers < 1):
        raise MTAConfigError(f"Expected `workers` to be None or a positive int, got {workers!r}")
    if workers is None:
        big = num_items >= PARALLEL_MIN_ITEMS
        workers = 2 if big and available_cores() >= 2 and _a_core_is_free() else 1
    return workers if workers == 1 or not processes or _can_fork() else 1


def thread_map(fn: Callable[[Any], Any], items: Sequence[Any], threads: int) -> Iterator[Any]:
    """``fn`` of every item, yielded in order; on ``threads`` threads when more than one.

    The chunked numpy passes of the scorers spend their time in numpy loops (sorts,
    searches, gathers, arithmetic), which release the GIL, so threads use both cores
    without copying the corpus. Every chunk is computed exactly as inline: same values.
    """
    if threads <= 1 or len(items) <= 1:
        yield from map(fn, items)
        return
    with ThreadPoolExecutor(max_workers=threads) as pool:
        yield from pool.map(fn, items)


def thread_run(fn: Callable[[Any], None], items: Sequence[Any], threads: int) -> None:
    """``fn`` of every item for its side effects (writes into disjoint slices), as :func:`thread_map`."""
    for _ in thread_map(fn, items, threads):
        pass


def _child(send: Any, fn: Callable[..., Any], args: tuple) -> None:
    try:
        send.send((True, fn(*args)))
    except BaseException as exc:  # noqa: BLE001 - handed to the parent, which raises it
        send.send((False, exc))
    finally:
        send.close()


class Deferred:
    """``fn(*args)`` computed in a forked child (``parallel=True``) or inline, read by :meth:`result`."""

    def __init__(self, fn: Callable[..., Any], *args: Any, parallel: bool) -> None:
        self._value: Any = None
        self._process = None
        if not parallel:
            self._value = fn(*args)
            return
        ctx = mp.get_context("fork")
        self._recv, send = ctx.Pipe(duplex=False)
        self._process = ctx.Process(target=_child, args=(send, fn, args), daemon=True)
        self._process.start()
        send.close()

    def result(self) -> Any:
        """The value (waits for the child); re-raises the child's exception."""
        if self._process is None:
            return self._value
        try:
            ok, value = self._recv.recv()
        except EOFError as exc:
            raise RuntimeError(f"the scorer process exited with code {self._process.exitcode}") from exc
        finally:
            self._recv.close()
            self._process.join()
            self._process = None
        if not ok:
            raise value
        self._value = value
        return value
