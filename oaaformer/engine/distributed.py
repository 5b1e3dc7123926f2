"""Process-group helpers: one code path for single-process, torchrun/gloo (CPU) and torchrun/NCCL."""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str = "none"
    gpu: int = 0  # CUDA device index of this rank (ranks may share one GPU, see choose_backend)

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def choose_backend(device: str, local_rank: int, local_world_size: int, gpu_count: int):
    """``(backend, gpu)`` of one rank: gloo on CPU; on CUDA, NCCL when every rank of the host has a
    GPU of its own, else gloo with the ranks spread round-robin over the GPUs.

    Several ranks per GPU pay off when training is bound by the host (Python dispatching many small
    kernels leaves the GPU mostly idle): each rank dispatches its own pairs. NCCL refuses two ranks
    on one device, gloo reduces CUDA tensors through host memory.
    """
    if not device.startswith("cuda"):
        return "gloo", 0
    if gpu_count < 1:
        raise ValueError(f"init_distributed: device {device!r} was requested but no CUDA device is visible")
    if local_world_size <= gpu_count:
        return "nccl", local_rank
    return "gloo", local_rank % gpu_count


def init_distributed(device: str) -> DistInfo:
    """Join the process group that ``torchrun`` describes through RANK/WORLD_SIZE/LOCAL_RANK
    (and LOCAL_WORLD_SIZE); backend and GPU per :func:`choose_backend`.

    Without those variables (a plain ``python -m oaaformer.train``) nothing is initialised.
    """
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size <= 1:
        return DistInfo()
    rank = int(os.environ["RANK"])
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    # without LOCAL_WORLD_SIZE (launchers other than torchrun) assume one rank per GPU; every host
    # of a multi-host job must have the same layout (one backend for the whole group)
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", "1"))
    cuda = device.startswith("cuda")
    backend, gpu = choose_backend(device, local_rank, local_world, torch.cuda.device_count() if cuda else 0)
    if cuda:
        torch.cuda.set_device(gpu)
    if not dist.is_initialized():
        dist.init_process_group(backend=backend)
    return DistInfo(rank=rank, world_size=world_size, local_rank=local_rank, backend=backend, gpu=gpu)


def barrier(info: DistInfo) -> None:
    if info.enabled:
        dist.barrier()


def all_reduce_mean(value: float, info: DistInfo, device: torch.device) -> float:
    if not info.enabled:
        return float(value)
    t = torch.tensor([float(value)], dtype=torch.float64, device=device)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return float(t.item()) / info.world_size


def cleanup(info: DistInfo) -> None:
    if info.enabled and dist.is_initialized():
        dist.destroy_process_group()
