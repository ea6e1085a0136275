# MTA on the reference stack with the paper's settings: BLA (λ1 = 1, ℓ = 4, mse) + DCA (λ2 = 1e-2, clip).
# Tap paths are relative to the LightningModule (`stack.` is the wrapped TOD3CapLite). For your own stack,
# copy this file to conf/mta/<yours>.yaml and change the `module` paths (run `mta-inspect` to list them).
enabled: true
attribute: mta            # heads live at pl_module.mta (checkpoint keys `mta.*`)
on_nonfinite: raise       # raise | skip (skipped steps are counted and logged)
lr: null                  # own learning rate for the heads (null: the model's)
weight_decay: null
log_prefix: train/mta
# the heads initialise from their own CPU stream seeded with this, never from the global torch stream, so
# attaching MTA leaves the data order, the stack's initialisation and dropout as they were (mta-train sets it to
# the run's `seed`)
seed: 0
# GT captions that describe nothing (TOD3Cap's fallback for objects without a caption): such objects are left
# out of BLA and DCA, counted and logged as train/mta/excluded_captions; [] aligns every object
exclude_captions: ["The object is ignored"]
# Gradient monitor ("is BLA starving my LM?"): on every n-th optimizer step, the norm of the task gradient
# (your det + LM loss), of λ1·L_BLA's and λ2·L_DCA's gradients and their cosine, per parameter group, Adam's
# mean sqrt(v) there, and the pre-clip total gradient norm, logged as train/mta/monitor/<group>/<stat>.
# Costs one extra partial backward per MTA term on a monitored step; training is bitwise unchanged.
monitor:
  every_n_steps: 0        # 0: off; 1: every step (e.g. `mta.monitor.every_n_steps=1` for the first steps)
  groups: null            # null: the tapped modules + the prefixes at `depth` an MTA gradient reaches; or paths
  depth: 2                # e.g. stack.caption_head, stack.pts_bbox_head, stack.img_backbone
  max_history: 10000      # monitored steps kept in memory (MTACallback.monitor.history)
text_cache_dir: ${oc.env:MTA_TEXT_CACHE,.cache/mta_text}
text_encoder:
  kind: minilm            # the embedded all-MiniLM-L6-v2 (offline); hf_clip | precomputed also available
bla:
  enabled: true
  weight: 1.0             # λ1
  layer: 4                # ℓ, 1-based Q-Former block (paper: 4 of 8)
  objective: mse          # mse | cosine | clip
  tap:
    module: stack.caption_head.visual_blocks.{layer_index}
    select: "[:, 0]"      # the object token
  in_dim: null            # inferred from the stack (probe) when null
  hidden_dim: null
  num_layers: 2
  temperature_init: 0.07
  # Not in the paper, chosen by the mechanism (README "Balanced by construction"): q_ℓ layer-normed (no
  # parameters) before Φ^Q, so a metre-scale box token cannot blow BLA up; Φ^Q's last layer zero-initialised
  # for mse, so the first L_BLA is ||T||² = 1 and BLA's gradient into the stack grows from zero
  input_norm: layernorm   # layernorm | none
  init: auto              # auto (zero_last for mse) | zero_last | default
  # negative controls (docs/evaluating_mta.md): permuted_targets (each object aligned with another object's
  # caption, a derangement per step) | stop_gradient (the head trains, the model gets no BLA gradient: the model
  # trains bitwise as without BLA) | none
  control: none
dca:
  enabled: true
  weight: 0.01            # λ2
  objective: clip         # clip | mse | cosine
  num_prompts: 16         # N (not given in the paper)
  dim: 256                # D (not given in the paper)
  hidden_dim: null        # hidden width of Φ^cls / Φ^box (null: max(in, out))
  # Φ^cap: auto | output_embedding | low_rank. auto projects the token-mean logits through the LM's frozen output
  # embedding W_out [V, H] (found from caption_tap.module by get_output_embeddings(), or output_embedding below),
  # then H → D; without one it falls back to low_rank with a warning (low_rank stays at chance at V >= 32,000)
  caption_projection: auto
  output_embedding: null  # dotted parameter path of W_out [V, H], e.g. stack.caption_head.llm.lm_head.weight
  caption_rank: 64        # low_rank: Φ^cap's first layer V → 64 (8.2 M params at V = 128,256); null: V → hidden
  caption_hidden_dim: null  # hidden width of Φ^cap (null: hidden_dim, else D); never V-wide
  check_caption_mask: true  # warn once if caption_mask covers the last logits position of every row (off by one)
  caption_norm: layernorm # normalise the token-mean logits over V before Φ^cap (none: raw logits)
  num_layers: 2
  temperature_init: 0.07
  max_logit_scale: 100.0
  gather_distributed: false
  cls_activation: none
  cls_tap: {module: stack.pts_bbox_head, select: "['all_cls_scores'][-1]"}
  box_tap: {module: stack.pts_bbox_head, select: "['all_bbox_preds'][-1]"}
  caption_tap: {module: stack.caption_head.llm, select: ".logits"}
  num_classes: null
  box_dim: null
  caption_dim: null
