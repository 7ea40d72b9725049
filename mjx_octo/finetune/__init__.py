"""Finetuning Octo on the demo dataset (``python -m train.octo_ft``); see docs/FINETUNE.md.

One concept per module: ``config`` (FinetuneConfig), ``data`` (on-device window sampling,
host-prefetch fallback), ``augment`` (in-step image augmentation), ``optim`` (AdamW recipes,
frozen params), ``state`` (TrainState), ``step`` (the jitted train step), ``validation`` (the
held-out loss on demos the run never trains on), ``parallel`` (the
'data' mesh), ``checkpointing`` (orbax, resume, signals, export) and ``policy`` (Octo as a
closed-loop Policy, registered as ``octo`` / ``octo-zero-shot`` for ``train.eval``).
Submodules are imported on use, so ``import mjx_octo.finetune`` stays cheap.
"""

from mjx_octo.finetune.config import AugmentConfig, FinetuneConfig, OptimConfig

__all__ = ["AugmentConfig", "FinetuneConfig", "OptimConfig"]
