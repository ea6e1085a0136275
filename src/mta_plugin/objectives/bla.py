"""BLA as an objective: the Q-Former object token at block ℓ against the frozen text embedding of its caption.

Negative controls (``mta.bla.control``), for telling a working mechanism from plumbing that merely trains; run each
beside the same run without it (same seed):

* ``permuted_targets``: every step, the kept objects' targets are permuted across rows by a random cyclic shift of
  a random order (a derangement: no object keeps its own target), drawn from ``(mta.seed, step)`` alone, so the
  data order and dropout are untouched and a resumed run draws the same permutations. The head and its gradient
  into the model stay, the pairing of each object with its own caption goes. If this "helps" as much as the real
  targets, what helps is the extra loss, not the alignment.
* ``stop_gradient``: the tapped token is detached before Φ^Q: the head trains, the model receives no BLA gradient.
  The model trains bitwise as without BLA (the stack's own gradient clipping is apart from the heads'), which rules
  out any path from BLA into the model other than the tap.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from mta_plugin._isolation import preserved_rng
from mta_plugin.config import BLAConfig
from mta_plugin.errors import MTAError
from mta_plugin.heads import BLAHead
from mta_plugin.objectives.base import Objective, ObjectiveTerm, StepBatch, expect_rows, last_dim
from mta_plugin.objectives.registry import register_objective
from mta_plugin.taps import TapSpec
from mta_plugin.text.factory import build_text_encoder
from mta_plugin.text.targets import TextTargets


@register_objective
class BLAObjective(Objective):
    """``L_BLA = mean_m ||Φ^Q(q_ℓ,m) − T(o_m)||²`` (``mta.bla``): the tap ``bla``, text targets, :class:`BLAHead`."""

    name = "bla"
    config_class = BLAConfig
    dimensions = {"bla_in": "in_dim"}
    attach_arguments = ("text_encoder",)
    config: BLAConfig

    def __init__(self, config: BLAConfig, mta: Any) -> None:
        super().__init__(config, mta)
        self.text: TextTargets | None = None

    def tap_specs(self) -> dict[str, TapSpec]:
        return self.config.tap_specs()

    def setup(self, text_encoder: Any = None) -> None:
        """Build the text targets: ``text_encoder`` (an encoder object or spec, ``MTA.attach(..., text_encoder=)``)
        or ``mta.text_encoder``, cached in ``mta.text_cache_dir``."""
        cfg = self.mta.config
        with preserved_rng():  # a text encoder may initialise modules before loading weights
            encoder = build_text_encoder(text_encoder if text_encoder is not None else cfg.text_encoder)
        self.text = TextTargets(encoder, cfg.text_cache_dir)

    def differing_arguments(self, first: Mapping[str, Any], again: Mapping[str, Any]) -> list[str]:
        given = again.get("text_encoder")
        return [] if given is None or same_encoder(given, first.get("text_encoder")) else ["text_encoder"]

    def probe_dimensions(self) -> dict[str, int]:
        return {"bla_in": last_dim(self.mta.taps["bla"].get(), "bla", 2)}

    def build_head(self, dims: Mapping[str, int]) -> BLAHead:
        assert self.text is not None
        return BLAHead.from_config(self.config, in_dim=dims["bla_in"], text_dim=self.text.dim)

    def rows(self) -> dict[str, int]:
        return self.tap_rows("bla")

    def compute(self, batch: StepBatch) -> ObjectiveTerm:
        tokens = self.tapped("bla")
        hint = " HINT: select the object token, e.g. `[:, 0]`." if getattr(tokens, "dim", lambda: 0)() == 3 else ""
        expect_rows(tokens, batch.rows, "bla", self.mta.taps["bla"].spec, hint=hint)
        text_embeddings = batch.text_embeddings
        if text_embeddings is None:
            if batch.captions is None:
                raise MTAError("Expected `captions` or `text_embeddings` for BLA, got neither")
            assert self.text is not None
            text_embeddings = self.text(list(batch.captions))
        target: torch.Tensor = text_embeddings.to(tokens.device)
        tokens, target = tokens[batch.keep], target[batch.keep]
        if self.config.control == "stop_gradient":
            tokens = tokens.detach()
        elif self.config.control == "permuted_targets":
            target = target[derangement(target.shape[0], self.mta.config.seed, self.mta.stats.steps).to(target.device)]
        out = self.head(tokens, target)
        return ObjectiveTerm(out.loss, {"bla_cosine": out.cosine})


def same_encoder(a: Any, b: Any) -> bool:
    """Two text-encoder arguments that give the same targets: the same object, equal specs, or equal identities."""
    if a is b or (isinstance(a, Mapping) and a == b):
        return True
    ident_a, ident_b = getattr(a, "identity", None), getattr(b, "identity", None)
    return ident_a is not None and ident_a == ident_b and getattr(a, "dim", None) == getattr(b, "dim", None)


def derangement(rows: int, seed: int, step: int) -> torch.Tensor:
    """A permutation of ``rows`` rows with no fixed point (identity below 2 rows), drawn from ``(seed, step)`` alone:
    a random order cycled by one, ``perm[order[i]] = order[i + 1]``.

    Example:
        >>> p = derangement(5, seed=0, step=3)
        >>> sorted(p.tolist()), bool((p == torch.arange(5)).any()), torch.equal(p, derangement(5, 0, 3))
        ([0, 1, 2, 3, 4], False, True)
    """
    if rows < 2:
        return torch.arange(rows)
    generator = torch.Generator().manual_seed((int(seed) * 1_000_003 + int(step)) % (2**63 - 1))
    order = torch.randperm(rows, generator=generator)
    perm = torch.empty(rows, dtype=torch.long)
    perm[order] = order.roll(-1)
    return perm
