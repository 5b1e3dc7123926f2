"""Training engine: seeded, resumable, device-agnostic loops (single process or torchrun DDP)."""

from .trainer import Trainer, build_scheduler, move_to_device, seed_everything

__all__ = ["Trainer", "build_scheduler", "move_to_device", "seed_everything"]
