"""Integrations with training frameworks other than Lightning.

Each lives in its own module and imports its framework only when imported itself,
so ``import mta_plugin.integrations`` stays free of optional dependencies:

* :mod:`mta_plugin.integrations.mmengine` — ``MTAModel`` (a ``BaseModel`` wrapper registered
  in mmengine's ``MODELS``), ``MTACheckpointHook`` (bare checkpoints), ``MTARandomStateHook`` (a bitwise
  resume with dropout) and ``MTAOptimWrapperConstructor`` (``clip_grad`` with the heads clipped apart), for
  mmengine / mmdet3d >= 1.1 stacks; ``pip install "mta-plugin[mmengine]"``; guide: ``docs/guide_mmengine.md``.
* :mod:`mta_plugin.integrations.mmcv` — for mmcv 1.x stacks (TOD3Cap, BEVFormer, ...): ``attach_mta``,
  ``mta_step_inputs``, ``mta_loss_dict`` (these need no mmcv) and, with mmcv 1.x, the runner hooks
  ``MTAOptimizerHook`` / ``MTAFp16OptimizerHook`` / ``MTACheckpointHook``; recipe:
  ``docs/recipes/tod3cap_mmcv.md``.
"""
