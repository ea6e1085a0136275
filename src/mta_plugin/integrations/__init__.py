"""Integrations with training frameworks other than Lightning.

Each lives in its own module and imports its framework only when imported itself,
so ``import mta_plugin.integrations`` stays free of optional dependencies:

* :mod:`mta_plugin.integrations.mmengine` — ``MTAModel`` (a ``BaseModel`` wrapper registered
  in mmengine's ``MODELS``), ``MTACheckpointHook`` (bare checkpoints) and ``MTAOptimWrapperConstructor``
  (``clip_grad`` with the heads clipped apart), for mmengine /
  mmdet3d >= 1.1 stacks; ``pip install "mta-plugin[mmengine]"``.
"""
