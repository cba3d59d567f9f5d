"""EquiGQNet: SO(3)-equivariant encode-once, score-many grasp quality evaluation.

``model.pose`` is numpy-only; the torch parts load lazily so that light users (the SDK, the
simulator) can import the pose helpers without paying for torch.
"""
from __future__ import annotations

__all__ = ["GraspEvaluator", "EncodedCrops", "ScoreResult", "ModelConfig", "get_config", "CONFIGS"]


def __getattr__(name: str):
    if name in ("GraspEvaluator", "EncodedCrops", "ScoreResult"):
        from model import evaluator

        return getattr(evaluator, name)
    if name in ("ModelConfig", "get_config", "CONFIGS"):
        from model import config

        return getattr(config, name)
    raise AttributeError(f"module 'model' has no attribute {name!r}")
