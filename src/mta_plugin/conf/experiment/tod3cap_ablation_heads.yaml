# @package _global_
# Paper ablation at paper scale on real data: TOD3Cap / +BLA / +DCA / MTA (paper C@0.5: 108.7 / 111.9 / 113.6 / 118.7).
#   NUSCENES_ROOT=/data/nuscenes mta-train -m experiment=tod3cap_ablation_heads model.stack.llm_path=/models/Llama-3.2-1B
defaults:
  - tod3cap
task_name: tod3cap_ablation_heads
hydra:
  sweeper:
    params:
      mta: disabled,bla_only,dca_only,default
