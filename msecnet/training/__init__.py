"""Training MSECNet: device-side patch data, the loop (single GPU or DDP), exact-resume checkpoints."""
from .checkpoint import export_weights, load_checkpoint, save_checkpoint
from .dataset import EpochSampler, PackedClouds, ValidationSet
from .trainer import TrainConfig, Trainer, train, train_step

__all__ = ["TrainConfig", "Trainer", "train", "train_step", "EpochSampler", "PackedClouds", "ValidationSet",
           "save_checkpoint", "load_checkpoint", "export_weights"]
