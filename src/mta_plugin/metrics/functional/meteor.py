"""METEOR 1.5 through the jar that pycocoevalcap ships, in one persistent Java process.

The jar takes about 8 s to start (it loads a paraphrase table), so one process is kept
per :class:`MeteorScorer` and reused across calls. The protocol is pycocoevalcap's
(``SCORE ||| refs ||| hyp`` gives a statistics line, ``EVAL ||| stats ...`` gives one
score per segment and the corpus score), so the values are the same; unlike
pycocoevalcap the SCORE lines are written by a background thread while the answers are
read (no round trip per caption), stderr goes to a file instead of a pipe nobody reads
(a full pipe froze the jar), and a process that died or closed its pipe is restarted
once before an error is raised.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from mta_plugin.errors import MTAError
from mta_plugin.metrics.functional._inputs import caption_inputs


class MeteorUnavailableError(MTAError):
    """METEOR cannot run here: no Java runtime, or no METEOR jar."""


class MeteorProcessError(MTAError):
    """The METEOR process failed twice in a row, or answered something that is not a score."""


def find_java(java: str | None = None) -> str:
    """Locate a ``java`` executable.

    Args:
        java: an explicit path or command name; default: ``$JAVA_HOME/bin/java``, then ``java``
            on ``PATH``.

    Returns:
        The path of the executable.

    Raises:
        MeteorUnavailableError: if none is found.
    """
    candidates = [java] if java else []
    if not java and os.environ.get("JAVA_HOME"):
        candidates.append(str(Path(os.environ["JAVA_HOME"]) / "bin" / "java"))
    candidates.append("java")
    for candidate in candidates:
        found = shutil.which(candidate)
        if found:
            return found
    raise MeteorUnavailableError(
        f"Expected a Java runtime for METEOR, got none (looked for {candidates}). Install one "
        "(e.g. `apt-get install default-jre-headless`), set JAVA_HOME, or leave 'meteor' out of "
        "`scorers`."
    )


def find_meteor_jar(jar: str | os.PathLike | None = None) -> Path:
    """Locate ``meteor-1.5.jar``: the given path, else the copy inside pycocoevalcap.

    Args:
        jar: an explicit path to the jar.

    Returns:
        The jar path (its folder must also hold ``data/paraphrase-en.gz``).

    Raises:
        MeteorUnavailableError: if the jar cannot be found.
    """
    if jar is not None:
        path = Path(jar)
        if not path.is_file():
            raise MeteorUnavailableError(f"Expected `jar` to be the METEOR 1.5 jar, got missing file {path}")
        return path
    spec = importlib.util.find_spec("pycocoevalcap")
    if spec is None or not spec.submodule_search_locations:
        raise MeteorUnavailableError(
            "Expected pycocoevalcap (which ships meteor-1.5.jar) to be installed, got no such "
            "package: `pip install pycocoevalcap`, or pass `jar=`."
        )
    path = Path(next(iter(spec.submodule_search_locations))) / "meteor" / "meteor-1.5.jar"
    if not path.is_file():
        raise MeteorUnavailableError(f"Expected the METEOR jar at {path}, got no file there")
    return path


class MeteorScorer:
    """A persistent METEOR 1.5 process (English, ``-norm``), as pycocoevalcap runs it.

    Args:
        jar: path of ``meteor-1.5.jar``; default: the one inside pycocoevalcap.
        java: the Java executable; default: ``$JAVA_HOME/bin/java`` or ``java`` on ``PATH``.
        max_heap: the JVM ``-Xmx`` value (pycocoevalcap uses ``"2G"``).

    Raises:
        MeteorUnavailableError: at construction, if Java or the jar is missing.

    Example:
        >>> with MeteorScorer() as meteor:  # doctest: +SKIP
        ...     corpus, per_sample = meteor.score(["a red car"], [["a red car is parked"]])
    """

    def __init__(self, jar: str | os.PathLike | None = None, java: str | None = None,
                 max_heap: str = "2G") -> None:
        self.java = find_java(java)
        self.jar = find_meteor_jar(jar)
        self.max_heap = max_heap
        self._proc: subprocess.Popen | None = None
        self._stderr = None
        self._lock = threading.Lock()

    def _start(self) -> subprocess.Popen:
        self._stop()
        self._stderr = tempfile.TemporaryFile()
        cmd = [self.java, "-jar", f"-Xmx{self.max_heap}", self.jar.name,
               "-", "-", "-stdio", "-l", "en", "-norm"]
        self._proc = subprocess.Popen(cmd, cwd=self.jar.parent, stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, stderr=self._stderr)
        return self._proc

    def _stop(self) -> None:
        proc, self._proc = self._proc, None
        if proc is not None:
            for stream in (proc.stdin, proc.stdout):
                try:
                    stream.close()
                except OSError:
                    pass
            proc.kill()
            proc.wait()
        if self._stderr is not None:
            self._stderr.close()
            self._stderr = None

    def _stderr_tail(self) -> str:
        if self._stderr is None:
            return ""
        self._stderr.seek(0)
        return self._stderr.read().decode(errors="replace")[-2000:]

    @staticmethod
    def _score_line(hyp: str, refs: list[str]) -> str:
        # pycocoevalcap's _stat cleaning, plus newlines, which would break the protocol
        hyp = hyp.replace("|||", "").replace("  ", " ").replace("\n", " ")
        refs = [r.replace("\n", " ") for r in refs]
        return " ||| ".join(("SCORE", " ||| ".join(refs), hyp))

    def _exchange(self, hyps: list[str], refs: list[list[str]]) -> tuple[float, np.ndarray]:
        proc = self._proc if self._proc is not None and self._proc.poll() is None else self._start()
        lines = [self._score_line(h, r) for h, r in zip(hyps, refs)]
        errors: list[BaseException] = []

        def write() -> None:
            try:
                for start in range(0, len(lines), 1000):
                    proc.stdin.write(("\n".join(lines[start:start + 1000]) + "\n").encode())
                proc.stdin.flush()
            except (BrokenPipeError, OSError) as exc:
                errors.append(exc)

        writer = threading.Thread(target=write, daemon=True)
        writer.start()
        stats = [proc.stdout.readline().decode().strip() for _ in lines]
        writer.join()
        if errors or any(not s for s in stats):
            raise BrokenPipeError("METEOR closed its output while scoring")
        proc.stdin.write(("EVAL ||| " + " ||| ".join(stats) + "\n").encode())
        proc.stdin.flush()
        answers = [proc.stdout.readline().decode().strip() for _ in range(len(lines) + 1)]
        try:
            values = np.array([float(a) for a in answers], dtype=np.float64)
        except ValueError as exc:
            raise BrokenPipeError(f"METEOR answered {answers[:3]!r}") from exc
        return float(values[-1]), values[:-1]

    def score(self, hyps: list[str], refs: list[list[str]]) -> tuple[float, np.ndarray]:
        """Score tokenized hypotheses against their references.

        Args:
            hyps: one hypothesis per sample.
            refs: the references of each sample.

        Returns:
            ``(corpus score, per-sample scores [N])``; ``(0.0, [])`` for no samples.

        Raises:
            MeteorProcessError: if the process fails again after one restart.
        """
        if not hyps:
            return 0.0, np.zeros(0)
        with self._lock:
            for attempt in range(2):
                try:
                    return self._exchange(hyps, refs)
                except (BrokenPipeError, OSError, ValueError) as exc:
                    tail = self._stderr_tail()
                    self._stop()
                    if attempt == 1:
                        raise MeteorProcessError(
                            f"Expected METEOR ({self.jar}) to score {len(hyps)} captions, got "
                            f"{exc!r}; its stderr ends with:\n{tail}"
                        ) from exc
        raise AssertionError("unreachable")

    def start(self) -> None:
        """Start the Java process now (it loads for ~8 s in the background) if it is not running."""
        with self._lock:
            if self._proc is None or self._proc.poll() is not None:
                self._start()

    def close(self) -> None:
        """Stop the Java process (a later :meth:`score` starts a new one)."""
        with self._lock:
            self._stop()

    def __enter__(self) -> MeteorScorer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self._stop()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass


_SHARED: dict[tuple, MeteorScorer] = {}


def shared_meteor_scorer(jar: str | os.PathLike | None = None, java: str | None = None,
                         max_heap: str = "2G") -> MeteorScorer:
    """One :class:`MeteorScorer` per configuration for the whole process (started lazily)."""
    key = (str(jar) if jar else None, java, max_heap)
    scorer = _SHARED.get(key)
    if scorer is None:
        scorer = _SHARED[key] = MeteorScorer(jar=jar, java=java, max_heap=max_heap)
    return scorer


def meteor_score(
    preds: Sequence[str],
    target: Sequence[str] | Sequence[Sequence[str]],
    tokenizer: str = "ptb",
    scorer: MeteorScorer | None = None,
) -> torch.Tensor:
    """Corpus METEOR 1.5 (the jar's aggregate, as pycocoevalcap reports it).

    Args:
        preds: one hypothesis per sample.
        target: the references of each sample.
        tokenizer: ``"ptb"``, ``"tod3cap"`` or ``"none"``.
        scorer: the process to use; default: a shared one for this Python process.

    Returns:
        A float64 scalar tensor.

    Raises:
        MeteorUnavailableError: if Java or the jar is missing.
    """
    hyps, refs = caption_inputs(preds, target, tokenizer)
    corpus, _ = (scorer or shared_meteor_scorer()).score(hyps, refs)
    return torch.tensor(corpus, dtype=torch.float64)


def sentence_meteor(
    preds: Sequence[str],
    target: Sequence[str] | Sequence[Sequence[str]],
    tokenizer: str = "ptb",
    scorer: MeteorScorer | None = None,
) -> torch.Tensor:
    """Per-sample METEOR 1.5 scores, ``[N]`` float64.

    Args:
        preds: one hypothesis per sample.
        target: the references of each sample.
        tokenizer: ``"ptb"``, ``"tod3cap"`` or ``"none"``.
        scorer: the process to use; default: a shared one for this Python process.

    Returns:
        A float64 tensor ``[N]``.
    """
    hyps, refs = caption_inputs(preds, target, tokenizer)
    _, per_sample = (scorer or shared_meteor_scorer()).score(hyps, refs)
    return torch.from_numpy(per_sample)
