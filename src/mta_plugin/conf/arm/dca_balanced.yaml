# @package _global_
# DCA alone at a balanced λ2, fixed before any MTA arm ran: λ2 · L_DCA(start) ≈ L_LM(start), i.e.
# 0.15 × ln 16 ≈ 0.42 against the baseline's first logged LM loss of 0.41 (stage-0 LM, positive_control regime).
# The paper's λ2 = 1e-2 gives DCA 0.03 there, an order of magnitude under the LM loss.
defaults:
  - override /mta: dca_only
mta:
  dca:
    weight: 0.15
