"""Success criteria of ``mta-compare --criteria <file.yaml>``: thresholds written down before a sweep's results.

The file is YAML, a mapping with ``rules`` (a list) and two optional keys::

    description: positive control, thresholds fixed before the sweep   # optional, free text
    baseline: mta=disabled          # optional: must be the arm mta-compare uses as baseline (a guard)
    rules:
      - name: BLA teaches the colour  # optional; default "<arm> / <metric>"
        arm: mta=bla_only             # the arm's label, or some of its overrides (k=v,k=v, or a mapping)
        metric: colour/accuracy       # a metric key of the runs' results.json
        min_diff: 0.10                # mean paired difference arm − baseline ≥ 0.10
        max_p: 0.05                   # exact sign-flip p ≤ 0.05 (and the mean on the rule's side)
        all_pairs: positive           # every paired difference > 0
        min_pairs: 6                  # at least 6 pairs (a partial sweep fails the rule)
      - arm: mta=bla_only
        metric: colour/nll
        direction: lower              # lower is better: min_diff is the improvement, diff ≤ −0.05
        min_diff: 0.05
      - name: permuted targets must not help
        arm: mta.bla.control=permuted_targets
        metric: colour/accuracy
        expect: fail                  # PASS when the checks below do NOT all hold
        min_diff: 0.10
        max_p: 0.05
      - arm: mta.bla.control=stop_gradient
        metric: colour/accuracy
        max_abs_diff: 0.01            # |mean paired difference| ≤ 0.01

A rule *holds* when every check it lists holds; ``expect: pass`` (default) makes it PASS when it holds,
``expect: fail`` when it does not (negative controls). A rule whose (arm, metric) has no paired value (the
metric is ``null`` / NaN in the runs, e.g. a probe whose scene fold is empty) is **NO DATA**, never a PASS, whatever
it expects; a metric no run names at all is an error (a typo), and so is an arm no run has, except in a sweep
read with ``--allow-missing`` (a sweep still running or resumed later), where its rules are NO DATA. The rule's
direction: ``direction: higher | lower``, or else the sign of ``min_diff`` (``min_diff: -0.05`` means diff ≤ −0.05),
or else none. Checks:

* ``min_diff: x``: with ``direction``, ``x ≥ 0`` is the improvement needed in that direction
  (``direction · diff ≥ x``); without it, ``diff ≥ x`` for ``x ≥ 0`` and ``diff ≤ x`` for ``x < 0``;
* ``max_p: a``: the exact sign-flip p ≤ ``a``, and, when the rule has a direction, the mean difference on
  that side of 0 (a significant harm never passes a rule asking for a gain);
* ``all_pairs: positive | negative | better``: every paired difference > 0, < 0, or on the rule's side;
* ``max_abs_diff: x``: ``|mean difference| ≤ x`` (no effect beyond x, e.g. a control that must change nothing);
* ``min_pairs: k``: at least ``k`` pairs.

Unknown keys, arms, metrics or values are errors that name them; nothing is guessed.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mta_plugin.errors import MTAConfigError

TOP_KEYS = ("description", "baseline", "rules")
RULE_KEYS = ("name", "arm", "metric", "direction", "expect", "min_diff", "max_p", "all_pairs", "max_abs_diff",
             "min_pairs")
CHECK_KEYS = ("min_diff", "max_p", "all_pairs", "max_abs_diff", "min_pairs")


@dataclass
class Rule:
    """One checked rule of a criteria file, resolved against the sweep's arms and metrics."""

    index: int
    name: str
    arm: str
    metric: str
    direction: int | None  # +1 higher is better, −1 lower is better, None: two-sided
    expect_pass: bool
    checks: dict[str, Any] = field(default_factory=dict)


@dataclass
class Criteria:
    """A parsed criteria file: its path, its sha256 (which committed file it was) and its rules."""

    path: Path
    sha256: str
    description: str | None
    baseline: str | None
    rules: list[Rule]


# ------------------------------------------------------------------------------------------ reading
def load_criteria(path: Path, arms: Mapping[str, Mapping[str, str]], baseline: str,
                  metrics: Sequence[str], allow_absent_arms: bool = False) -> Criteria:
    """Read and check ``path`` against the sweep: ``arms`` maps each arm label to its overrides.

    With ``allow_absent_arms`` (a partial sweep), a rule whose arm matches no arm of the sweep is kept, under its
    spec as the label, and is NO DATA; an arm matching several is still an error.

    Raises:
        MTAConfigError: the file is not YAML of the schema above, or names an arm, a metric or a key the sweep
            or the schema does not have.
    """
    import yaml

    try:
        raw_text = path.read_bytes()
        data = yaml.safe_load(raw_text)
    except (OSError, yaml.YAMLError) as err:
        raise MTAConfigError(f"Expected `--criteria` to be a readable YAML file, got {str(path)!r}: {err}") from None
    where = f"criteria file {path}"
    if not isinstance(data, Mapping) or "rules" not in data:
        raise MTAConfigError(f"Expected {where} to be a mapping with `rules` (a list), got {type(data).__name__}. "
                             "HINT: see `mta_plugin.cli._criteria` or docs/evaluating_mta.md for the schema")
    _known(data, TOP_KEYS, where)
    wanted_base = data.get("baseline")
    if wanted_base is not None and str(wanted_base) != baseline:
        raise MTAConfigError(f"Expected the baseline of {where} (`{wanted_base}`) to be the sweep's baseline, got "
                             f"`{baseline}`. HINT: pass --baseline {wanted_base}, or fix the file")
    rules_raw = data["rules"]
    if not isinstance(rules_raw, list) or not rules_raw:
        raise MTAConfigError(f"Expected `rules` of {where} to be a non-empty list, got {rules_raw!r}")
    rules = [_rule(i + 1, raw, arms, baseline, metrics, where, allow_absent_arms) for i, raw in enumerate(rules_raw)]
    description = data.get("description")
    return Criteria(path, hashlib.sha256(raw_text).hexdigest(), None if description is None else str(description),
                    None if wanted_base is None else str(wanted_base), rules)


def _known(mapping: Mapping[str, Any], known: Sequence[str], where: str) -> None:
    unknown = [str(k) for k in mapping if k not in known]
    if unknown:
        raise MTAConfigError(f"Expected the keys of {where} to be among {list(known)}, got unknown "
                             f"{unknown}")


def _rule(index: int, raw: Any, arms: Mapping[str, Mapping[str, str]], baseline: str, metrics: Sequence[str],
          where: str, allow_absent_arms: bool = False) -> Rule:
    here = f"rule {index} of {where}"
    if not isinstance(raw, Mapping):
        raise MTAConfigError(f"Expected {here} to be a mapping, got {raw!r}")
    _known(raw, RULE_KEYS, here)
    for key in ("arm", "metric"):
        if key not in raw:
            raise MTAConfigError(f"Expected {here} to name its `{key}`, got none")
    if not any(key in raw for key in CHECK_KEYS):
        raise MTAConfigError(f"Expected {here} to hold at least one check of {list(CHECK_KEYS)}, got none")
    arm = _resolve_arm(raw["arm"], arms, baseline, here, allow_absent_arms)
    metric = str(raw["metric"])
    if metric not in metrics:
        raise MTAConfigError(f"Expected `metric` of {here} to be a metric the runs report, got {metric!r}. "
                             f"HINT: the reported metrics are {sorted(metrics)}")
    direction = _direction(raw, here)
    expect = raw.get("expect", "pass")
    if expect not in ("pass", "fail"):
        raise MTAConfigError(f"Expected `expect` of {here} to be 'pass' or 'fail', got {expect!r}")
    checks: dict[str, Any] = {}
    if "min_diff" in raw:
        checks["min_diff"] = abs(_number(raw, "min_diff", here))
    if "max_p" in raw:
        value = _number(raw, "max_p", here)
        if not 0.0 < value <= 1.0:
            raise MTAConfigError(f"Expected `max_p` of {here} to be in (0, 1], got {value!r}")
        checks["max_p"] = value
    if "max_abs_diff" in raw:
        value = _number(raw, "max_abs_diff", here)
        if value < 0:
            raise MTAConfigError(f"Expected `max_abs_diff` of {here} to be ≥ 0, got {value!r}")
        checks["max_abs_diff"] = value
    if "all_pairs" in raw:
        side = raw["all_pairs"]
        if side not in ("positive", "negative", "better"):
            raise MTAConfigError(f"Expected `all_pairs` of {here} to be 'positive', 'negative' or 'better', "
                                 f"got {side!r}")
        if side == "better" and direction is None:
            raise MTAConfigError(f"Expected {here} to have a direction for `all_pairs: better`, got none. "
                                 "HINT: add `direction: higher` (or lower), or a signed `min_diff`")
        checks["all_pairs"] = {"positive": 1, "negative": -1, "better": direction}[side]
    if "min_pairs" in raw:
        value = raw["min_pairs"]
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise MTAConfigError(f"Expected `min_pairs` of {here} to be a positive int, got {value!r}")
        checks["min_pairs"] = value
    name = str(raw.get("name") or f"{arm} / {metric}")
    return Rule(index, name, arm, metric, direction, expect == "pass", checks)


def _number(raw: Mapping[str, Any], key: str, here: str) -> float:
    value = raw[key]
    if not isinstance(value, int | float) or isinstance(value, bool) or math.isnan(value):
        raise MTAConfigError(f"Expected `{key}` of {here} to be a number, got {value!r}")
    return float(value)


def _direction(raw: Mapping[str, Any], here: str) -> int | None:
    given = raw.get("direction")
    if given is not None:
        if given not in ("higher", "lower"):
            raise MTAConfigError(f"Expected `direction` of {here} to be 'higher' or 'lower', got {given!r}")
        if "min_diff" in raw and _number(raw, "min_diff", here) < 0:
            raise MTAConfigError(f"Expected `min_diff` of {here} to be ≥ 0 with `direction: {given}` (it is the "
                                 f"improvement in that direction), got {raw['min_diff']!r}")
        return 1 if given == "higher" else -1
    if "min_diff" in raw:
        return -1 if _number(raw, "min_diff", here) < 0 else 1
    return None


def _resolve_arm(spec: Any, arms: Mapping[str, Mapping[str, str]], baseline: str, here: str,
                 allow_absent: bool = False) -> str:
    """The one arm whose label is ``spec``, or whose overrides include every ``k=v`` of ``spec`` (with
    ``allow_absent``, the spec itself when no arm matches: a rule on an arm the sweep has not run yet)."""
    if isinstance(spec, str) and spec in arms:
        label = spec
    else:
        wanted = _pairs(spec, here)
        found = [lab for lab, overrides in arms.items()
                 if all(str(overrides.get(k)) == v for k, v in wanted.items())]
        if not found and allow_absent:
            return ",".join(f"{k}={v}" for k, v in wanted.items())
        if len(found) != 1:
            what = "no arm" if not found else f"{len(found)} arms ({found})"
            hint = " (or pass --allow-missing for a sweep that has not run every arm yet)" if not found else ""
            raise MTAConfigError(f"Expected `arm` of {here} to name one arm of the sweep, got {spec!r} matching "
                                 f"{what}. HINT: the arms are {list(arms)}{hint}")
        label = found[0]
    if label == baseline:
        raise MTAConfigError(f"Expected `arm` of {here} to be an arm other than the baseline, got {spec!r}. "
                             "HINT: rules compare an arm with the baseline")
    return label


def _pairs(spec: Any, here: str) -> dict[str, str]:
    if isinstance(spec, Mapping) and spec:
        return {str(k): str(v).lower() if isinstance(v, bool) else str(v) for k, v in spec.items()}
    if isinstance(spec, str) and spec and all("=" in part for part in spec.split(",")):
        return dict(part.split("=", 1) for part in spec.split(","))
    raise MTAConfigError(f"Expected `arm` of {here} to be an arm label, `key=value[,key=value]` or a mapping of "
                         f"overrides, got {spec!r}")


# ------------------------------------------------------------------------------------------ checking
def _sign(value: float) -> str:
    return f"{value:+.4g}"


def evaluate_rule(rule: Rule, row: Mapping[str, Any]) -> dict[str, Any]:
    """The rule's checks on its (arm, metric) row of :func:`mta_plugin.cli.compare.summarise`.

    Returns ``{"rule", "name", "arm", "metric", "expect", "holds", "passed", "checks": [(text, ok), ...]}``; a
    cell without pairs holds no check (its numbers are NaN).
    """
    diff, n = float(row.get("diff_mean", math.nan)), int(row.get("n_pairs", 0))
    p = float(row.get("p_signflip", math.nan))
    results: list[tuple[str, bool]] = []
    direction = rule.direction
    for key, value in rule.checks.items():
        if key == "min_diff":
            assert direction is not None
            ok = direction * diff >= value - 1e-12
            relation = f"≥ {_sign(value)}" if direction > 0 else f"≤ {_sign(-value)}"
            results.append((f"diff {_sign(diff)} {relation}", ok))
        elif key == "max_p":
            side = direction is None or direction * diff > 0
            ok = p <= value and side
            side_text = "" if direction is None else f", diff {'> 0' if direction > 0 else '< 0'}"
            text = f"p {p:.4g} ≤ {value:g}{side_text}"
            results.append((text, ok))
        elif key == "all_pairs":
            count = int(row.get("n_positive" if value > 0 else "n_negative", 0))
            ok = n > 0 and count == n
            results.append((f"{count}/{n} {'> 0' if value > 0 else '< 0'}", ok))
        elif key == "max_abs_diff":
            ok = abs(diff) <= value + 1e-12
            results.append((f"|diff| {abs(diff):.4g} ≤ {value:g}", ok))
        elif key == "min_pairs":
            results.append((f"{n} pairs ≥ {value}", n >= value))
    holds = all(ok for _, ok in results)  # NaN comparisons are False: a cell without pairs holds nothing
    evaluable = n > 0 and math.isfinite(diff)
    if not evaluable:  # no number to judge: neither a pass nor, for a negative control, a "did not hold"
        results.append((f"no paired value ({n} pairs)", False))
    return {"rule": rule.index, "name": rule.name, "arm": rule.arm, "metric": rule.metric,
            "expect": "pass" if rule.expect_pass else "fail", "holds": holds and evaluable,
            "passed": evaluable and (holds if rule.expect_pass else not holds),
            "result": ("PASS" if holds == rule.expect_pass else "FAIL") if evaluable else "NO DATA",
            "checks": results}


def evaluate(criteria: Criteria, rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """:func:`evaluate_rule` of every rule, in file order."""
    cells = {(row["arm"], row["metric"]): row for row in rows}
    return [evaluate_rule(rule, cells.get((rule.arm, rule.metric), {})) for rule in criteria.rules]


def markdown(criteria: Criteria, verdicts: Sequence[Mapping[str, Any]]) -> list[str]:
    """The ``## Success criteria`` section of ``summary.md``: one row per rule, PASS / FAIL with the numbers."""
    passed = sum(1 for v in verdicts if v["passed"])
    lines = ["", f"## Success criteria: {passed}/{len(verdicts)} PASS", "",
             f"From `{criteria.path}` (sha256 {criteria.sha256[:12]}). A rule holds when all its checks hold; "
             "`expect: fail` rules (negative controls) PASS when they do not hold. ✓/✗: each check.", ""]
    if criteria.description:
        lines += [criteria.description.strip(), ""]
    lines += ["| # | rule | arm | metric | expect | checks | result |", "|---|---|---|---|---|---|---|"]
    for v in verdicts:
        checks = "; ".join(f"{text} {'✓' if ok else '✗'}" for text, ok in v["checks"])
        lines.append(f"| {v['rule']} | {v['name']} | {v['arm']} | {v['metric']} | {v['expect']} | {checks} | "
                     f"**{v['result']}** |")
    return lines
