"""Optimise a radiance field on a scene: losses, schedule, checkpoints, metrics."""
from vitrina.train.trainer import SEMANTIC_WEIGHTS, TrainConfig, Trainer, train

__all__ = ["SEMANTIC_WEIGHTS", "TrainConfig", "Trainer", "train"]
