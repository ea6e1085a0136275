"""The project's mutation check: break MTA on purpose, in a copy of the tree, and show that the suite notices.

Each :class:`Mutation` names a file, a piece of its source (which must occur there exactly once) and what to put
instead: a bug a reviewer would try (an object aligned with another object's target, a head or a tapped weight
changed at attach, a metric threshold changed, a random draw in the disabled path, ...), and the non-slow tests
that must catch it. For every mutation the script copies the working tree (tracked and untracked, not ignored
files) to a temporary folder, applies the mutation there, runs those tests against the copy (``-m "not slow"``)
and reports **killed** (a test failed) or **survived** (all passed). First it runs every named test on an
unmutated copy: they must pass there, or no verdict means anything.

A mutation whose source text is not found (exactly once) is an error, never skipped: the source was refactored
and the mutation must be rewritten to break the same thing again. ``tests/core/test_mutation_definitions.py``
checks that on every CI run, cheaply.

Usage::

    python tools/mutation_check.py              # every mutation; exits 1 if any survives or errors
    python tools/mutation_check.py --list       # the mutations and the tests that must catch them
    python tools/mutation_check.py --only bla-targets-shifted dca-captions-shifted
    python tools/mutation_check.py --first      # each mutation's tests stop at their first failure (faster)
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAIRING = "tests/core/test_pairing.py"


class MutationError(RuntimeError):
    """A mutation that cannot be applied (its source text is gone or ambiguous), or a check that cannot run."""


@dataclass(frozen=True)
class Mutation:
    """One deliberate bug: ``old`` (exactly once in ``path``) replaced by ``new``; ``tests`` must then fail.

    Attributes:
        name: a short id (``--only`` takes it).
        path: the file, relative to the repository root.
        old: the exact source text to replace; it must occur exactly once in the file.
        new: what replaces it.
        tests: pytest arguments (files or node ids relative to the root, ``-k`` expressions) that must catch it.
        why: what the mutation breaks, in a sentence.
    """

    name: str
    path: str
    old: str
    new: str
    tests: tuple[str, ...]
    why: str

    def apply(self, root: Path) -> None:
        """Write the mutated file under ``root``; raise :class:`MutationError` unless ``old`` occurs exactly once."""
        file = root / self.path
        text = _source(file, self)
        file.write_text(text.replace(self.old, self.new), encoding="utf-8")

    def problem(self, root: Path = ROOT) -> str | None:
        """Why this mutation cannot be applied to the tree at ``root`` (None when it can)."""
        try:
            _source(root / self.path, self)
        except MutationError as err:
            return str(err)
        missing = [t for t in self.test_files() if not (root / t).is_file()]
        if missing:
            return f"mutation `{self.name}`: its tests {missing} do not exist"
        return None

    def test_files(self) -> list[str]:
        """The test files named by :attr:`tests` (node ids without their ``::`` part)."""
        return [t.split("::")[0] for t in self.tests if not t.startswith("-")]


def _source(file: Path, mutation: Mutation) -> str:
    if not file.is_file():
        raise MutationError(f"mutation `{mutation.name}`: expected the file `{mutation.path}`, it does not exist")
    text = file.read_text(encoding="utf-8")
    count = text.count(mutation.old)
    if count != 1:
        raise MutationError(
            f"mutation `{mutation.name}`: expected its source text exactly once in `{mutation.path}`, found it "
            f"{count} times. The source changed: rewrite the mutation so that it breaks the same thing again "
            f"({mutation.why}). Text sought:\n{mutation.old}"
        )
    return text


MUTATIONS: tuple[Mutation, ...] = (
    Mutation(
        name="bla-targets-shifted",
        path="src/mta_plugin/objectives/bla.py",
        old="tokens, target = tokens[batch.keep], target[batch.keep]",
        new="tokens, target = tokens[batch.keep], target.roll(1, 0)[batch.keep]",
        tests=(PAIRING,),
        why="BLA aligns each object token with the text embedding of the previous row's caption",
    ),
    Mutation(
        name="dca-captions-shifted",
        path="src/mta_plugin/objectives/dca.py",
        old="out = self.head(cls_rows[keep], box_rows[keep], features[keep])",
        new="out = self.head(cls_rows[keep], box_rows[keep], features.roll(1, 0)[keep])",
        tests=(PAIRING,),
        why="DCA pairs each object's detection with the previous row's caption logits",
    ),
    Mutation(
        name="dca-detections-shifted",
        path="src/mta_plugin/objectives/dca.py",
        old="out.append(value[qi[:, 0], qi[:, 1]])",
        new="out.append(value[qi[:, 0], qi[:, 1]].roll(1, 0))",
        tests=(PAIRING,),
        why="DCA reads each object's class scores and box at another object's query",
    ),
    Mutation(
        name="excluded-captions-kept",
        path="src/mta_plugin/objectives/base.py",
        old="            keep = keep & ~flags",
        new="            keep = keep | False",
        tests=(PAIRING,),
        why="objects whose caption is excluded (TOD3Cap's 'The object is ignored') are counted but still aligned",
    ),
    Mutation(
        name="valid-ignored",
        path="src/mta_plugin/objectives/base.py",
        old="keep = torch.ones(rows, dtype=torch.bool, device=device) if valid is None else valid.to(device)",
        new="keep = torch.ones(rows, dtype=torch.bool, device=device)",
        tests=(PAIRING,),
        why="padded or repeated rows (valid=False) are aligned like real objects",
    ),
    Mutation(
        name="cls-activation-ignored",
        path="src/mta_plugin/heads/dca.py",
        old="            c = c.sigmoid()",
        new="            c = c",
        tests=(PAIRING + "::test_dca_cls_activation_is_applied_to_the_class_scores",),
        why="`mta.dca.cls_activation: sigmoid` feeds the raw class scores",
    ),
    Mutation(
        name="head-weight-perturbed-at-attach",
        path="src/mta_plugin/core.py",
        old="            self._place_heads()\n            self.taps.attach()\n",
        new=("            next(self.heads.parameters()).data.mul_(1.01)\n"
             "            self._place_heads()\n            self.taps.attach()\n"),
        tests=("tests/core/test_heads_at_attach.py",),
        why="the heads start from other weights than `mta.seed` gives (BLA's first layer scaled by 1 %)",
    ),
    Mutation(
        name="tapped-block-changed-at-attach",
        path="src/mta_plugin/core.py",
        old="        self.taps = TapSet(model, specs)  # resolves every path; raises before any hook exists\n",
        new=("        self.taps = TapSet(model, specs)  # resolves every path; raises before any hook exists\n"
             "        with torch.no_grad():\n"
             "            for p in model.get_submodule(next(iter(specs.values())).module).parameters():\n"
             "                p.add_(1e-3)\n"),
        tests=("tests/core/test_mta.py::test_detach_restores_the_bare_model_and_export_is_identical",),
        why="attach changes the weights of the tapped block (a captioner block outside the inference outputs): "
            "the exported model is not the user's",
    ),
    Mutation(
        name="export-compares-keys-only",
        path="src/mta_plugin/export.py",
        old=("    sd_diff = (_state_dict_difference(sd, bare_sd) or _state_dict_value_difference(sd, bare_sd)\n"
             "               or _program_tensor_difference(program, bare_program))\n"),
        new="    sd_diff = _state_dict_difference(sd, bare_sd)\n",
        tests=("tests/core/test_export_report.py",),
        why="the torch.export proof compares state_dict keys and shapes, not values",
    ),
    Mutation(
        name="detection-distance-threshold-changed",
        path="src/mta_plugin/metrics/functional/nuscenes_detection.py",
        old="dist_ths: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)",
        new="dist_ths: tuple[float, ...] = (0.5, 1.0, 2.0, 3.0)",
        tests=("tests/metrics/test_metrics_nuscenes_detection.py",),
        why="nuScenes mAP matches at 3 m instead of the devkit's 4 m",
    ),
    Mutation(
        name="disabled-path-draws-lightning",
        path="src/mta_plugin/lightning/mixin.py",
        old="            return torch.zeros((), device=device)\n",
        new="            return torch.zeros((), device=device) + 0.0 * torch.rand((), device=device)\n",
        tests=("tests/foreign/test_controlled_arms_foreign.py::"
               "test_disabled_mta_trains_a_batchnorm_dropout_stack_bitwise_as_the_bare_one",),
        why="`mta.enabled: false` draws from the global stream: the run is not the baseline any more",
    ),
    Mutation(
        name="disabled-path-draws-mmengine",
        path="src/mta_plugin/integrations/mmengine.py",
        old=("        if mode != \"loss\" or mta is None or not mta.attached:\n"
             "            return self.model(inputs, data_samples, mode=mode)\n"),
        new=("        if mode != \"loss\" or mta is None or not mta.attached:\n"
             "            if mta is None:\n"
             "                torch.rand(())\n"
             "            return self.model(inputs, data_samples, mode=mode)\n"),
        tests=("tests/integrations/test_mmengine_random_streams.py",),
        why="MTAModel with `enabled: false` draws from the global stream: the run is not the baseline any more",
    ),
    Mutation(
        name="resume-random-streams-not-restored",
        path="src/mta_plugin/cli/_common.py",
        old="        set_rng_state(state_dict)\n",
        new="        pass  # the random streams are not restored\n",
        tests=("tests/cli/test_resume_by_weights.py",),
        why="mta-train ckpt_path=... resumes with other random streams: other shuffles, other weights",
    ),
    Mutation(
        name="bootstrap-percentiles-moved",
        path="src/mta_plugin/cli/compare.py",
        old="low, high = np.percentile(means, [tail, 100.0 - tail])",
        new="low, high = np.percentile(means, [tail / 2, 100.0 - tail / 2])",
        tests=("tests/experiments/test_compare_bootstrap.py",),
        why="mta-compare's 95 % interval is a 97.5 % one",
    ),
)


def check_definitions(root: Path = ROOT, mutations: Sequence[Mutation] = MUTATIONS) -> list[str]:
    """Every reason a mutation cannot be applied to the tree at ``root`` (empty: all apply)."""
    names = [m.name for m in mutations]
    problems = [f"mutation name `{n}` is used twice" for n in sorted(set(names)) if names.count(n) > 1]
    return problems + [p for p in (m.problem(root) for m in mutations) if p is not None]


def _tree_files(root: Path) -> list[str]:
    """Tracked and untracked files of the working tree that git does not ignore (what a checkout would test)."""
    out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"], cwd=root,
                         capture_output=True, check=True)
    return [f for f in out.stdout.decode().split("\0") if f and (root / f).is_file()]


def copy_tree(root: Path, dest: Path) -> Path:
    """Copy the working tree of ``root`` to ``dest`` (created); returns ``dest``."""
    for rel in _tree_files(root):
        target = dest / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(root / rel, target)
    return dest


def _env(copy: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(PYTHONPATH=str(copy / "src"), OMP_NUM_THREADS=env.get("OMP_NUM_THREADS", "1"),
               PYTHONDONTWRITEBYTECODE="1")
    return env


def _check_imports_from(copy: Path) -> None:
    """Refuse to run when ``import mta_plugin`` in the copy would load another tree's package."""
    out = subprocess.run([sys.executable, "-c", "import mta_plugin; print(mta_plugin.__file__)"], cwd=copy,
                         env=_env(copy), capture_output=True, text=True)
    where = Path(out.stdout.strip() or "?").resolve()
    if out.returncode != 0 or copy.resolve() not in where.parents:
        raise MutationError(f"Expected `mta_plugin` to import from the copy {copy}, got {where} ({out.stderr[-500:]})")


@dataclass
class Outcome:
    """What the tests of one mutation did: ``killed``, ``survived`` or ``error`` (pytest could not run them)."""

    name: str
    verdict: str
    seconds: float
    failed: list[str]
    tail: str


def run_tests(copy: Path, tests: Sequence[str], name: str, stop_first: bool = True) -> Outcome:
    """Run ``tests`` (non-slow) against the tree at ``copy``; rc 1 is *killed*, rc 0 *survived*, else *error*."""
    command = [sys.executable, "-m", "pytest", "-q", "-m", "not slow", "-p", "no:cacheprovider", "-o",
               "addopts=", *(["-x"] if stop_first else []), *tests]
    start = time.perf_counter()
    out = subprocess.run(command, cwd=copy, env=_env(copy), capture_output=True, text=True)
    text = out.stdout + out.stderr
    failed = [line.split(" ", 1)[1].split(" - ")[0] for line in text.splitlines() if line.startswith("FAILED ")]
    verdict = {0: "survived", 1: "killed"}.get(out.returncode, "error")
    return Outcome(name, verdict, time.perf_counter() - start, failed, "\n".join(text.splitlines()[-15:]))


def _caught_by(outcome: Outcome) -> str:
    """`` by N test(s): f1, f2`` — the failing test functions (parameters folded), or nothing."""
    if not outcome.failed:
        return ""
    functions = list(dict.fromkeys(f.split("[")[0].replace("tests/", "", 1) for f in outcome.failed))
    return f" by {len(outcome.failed)} test(s): {', '.join(functions)}"


def run(mutations: Sequence[Mutation], root: Path = ROOT, keep: bool = False,
        stop_first: bool = False) -> list[Outcome]:
    """Baseline (every named test passes unmutated), then each mutation in a fresh copy; the outcomes in order.

    ``stop_first`` stops each mutation's tests at the first failure (faster; the report then names one test).
    """
    problems = check_definitions(root, mutations)
    if problems:
        raise MutationError("mutations that no longer apply:\n" + "\n".join(problems))
    work = Path(tempfile.mkdtemp(prefix="mta_mutation_"))
    if keep:
        print(f"mutated copies kept in {work}", flush=True)
    try:
        base = copy_tree(root, work / "baseline")
        _check_imports_from(base)
        every = list(dict.fromkeys(t for m in mutations for t in m.tests))
        print(f"baseline: {len(every)} test selection(s) on the unmutated tree ...", flush=True)
        baseline = run_tests(base, every, "baseline", stop_first=False)
        print(f"baseline: {'passed' if baseline.verdict == 'survived' else baseline.verdict} "
              f"({baseline.seconds:.0f} s)", flush=True)
        if baseline.verdict != "survived":
            raise MutationError(f"the named tests do not pass on the unmutated tree:\n{baseline.tail}")
        outcomes = []
        for mutation in mutations:
            copy = copy_tree(root, work / mutation.name)
            mutation.apply(copy)
            outcome = run_tests(copy, mutation.tests, mutation.name, stop_first=stop_first)
            outcomes.append(outcome)
            print(f"{mutation.name:<38} {outcome.verdict.upper():<9}{_caught_by(outcome)} ({outcome.seconds:.0f} s)",
                  flush=True)
            if outcome.verdict == "error":
                print(outcome.tail, flush=True)
            if not keep:
                shutil.rmtree(copy, ignore_errors=True)
        return outcomes
    finally:
        if not keep:
            shutil.rmtree(work, ignore_errors=True)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", nargs="+", metavar="NAME", help="run these mutations only")
    parser.add_argument("--list", action="store_true", help="list the mutations and exit")
    parser.add_argument("--keep", action="store_true", help="keep the mutated copies (printed folder)")
    parser.add_argument("--first", action="store_true", help="stop each mutation's tests at the first failure")
    args = parser.parse_args(argv)
    chosen = list(MUTATIONS)
    if args.only:
        unknown = sorted(set(args.only) - {m.name for m in MUTATIONS})
        if unknown:
            parser.error(f"unknown mutation(s) {unknown}; --list shows them")
        chosen = [m for m in MUTATIONS if m.name in args.only]
    if args.list:
        for m in chosen:
            print(f"{m.name}: {m.why}\n    {m.path}\n    caught by: {' '.join(m.tests)}")
        return 0
    try:
        outcomes = run(chosen, keep=args.keep, stop_first=args.first)
    except MutationError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    survived = [o.name for o in outcomes if o.verdict != "killed"]
    print(f"\n{len(outcomes) - len(survived)} of {len(outcomes)} mutations killed"
          + (f"; not killed: {', '.join(survived)}" if survived else ""))
    return 1 if survived else 0


if __name__ == "__main__":
    sys.exit(main())
