"""Optimise a radiance field on a scene: losses, schedule, checkpoints, metrics."""
from vitrina.train.trainer import TrainConfig, Trainer, train

__all__ = ["TrainConfig", "Trainer", "train"]
