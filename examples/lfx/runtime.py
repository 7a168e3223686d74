"""Where a training process runs: its device, rank and world size, the AMP settings, and the samplers and
training loader that shard the data across processes (``torchrun``: gloo on CPU, NCCL on GPU), seed its
workers per rank and epoch, and resume part-way into an epoch."""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler

__all__ = ["ResumableSampler", "Runtime", "ShardSampler", "broadcast_buffers", "setup_runtime", "start_epoch",
           "train_loader"]


@dataclass
class Runtime:
    """Where this process runs: its device, rank and world size, and the AMP settings."""

    device: torch.device
    rank: int = 0
    world_size: int = 1
    amp_dtype: torch.dtype | None = None

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    def autocast(self) -> torch.autocast:
        return torch.autocast(self.device.type, dtype=self.amp_dtype or torch.float32, enabled=self.amp_dtype is not None)

    def barrier(self) -> None:
        if self.distributed:
            dist.barrier()


def setup_runtime(device: str = "auto", amp: str = "off") -> Runtime:
    """Pick the device and, under ``torchrun`` (``WORLD_SIZE`` > 1), join the process group.

    Args:
        device: ``"auto"`` (CUDA when available), ``"cpu"``, ``"cuda"`` or ``"cuda:N"``; under torchrun
            a CUDA process takes the GPU of its ``LOCAL_RANK``.
        amp: ``"off"``, ``"auto"``, ``"bf16"`` or ``"fp16"`` (fp16 only on CUDA).

    Returns:
        A :class:`Runtime`.

    Raises:
        ValueError: an unknown device or AMP mode, CUDA asked for but missing, or fp16 on CPU.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local_rank = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    name = ("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise ValueError(f"--device must be auto, cpu, cuda or cuda:N, got {device!r}") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"--device {device} asks for CUDA, but torch.cuda.is_available() is False; use --device cpu")
        dev = torch.device("cuda", local_rank if world > 1 else (dev.index or 0))
        torch.cuda.set_device(dev)
    elif dev.type != "cpu":
        raise ValueError(f"--device must be auto, cpu, cuda or cuda:N, got {device!r}")
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    dtype = {"off": None, "bf16": torch.bfloat16, "fp16": torch.float16}.get(amp, "auto")
    if amp not in ("off", "auto", "bf16", "fp16"):
        raise ValueError(f"--amp must be off, auto, bf16 or fp16, got {amp!r}")
    if dtype == "auto":
        dtype = torch.float16 if dev.type == "cuda" and not torch.cuda.is_bf16_supported() else torch.bfloat16
    if dtype == torch.float16 and dev.type == "cpu":
        raise ValueError("--amp fp16 needs a GPU; on CPU use --amp bf16 (or bare --amp)")
    return Runtime(dev, rank, world, dtype)


class ResumableSampler(Sampler[int]):
    """A :class:`DistributedSampler` (shuffled by ``seed + epoch``) that can start part-way into an epoch.

    Setting ``skip`` drops the first ``skip`` indices of this epoch's order, so a resumed run sees the
    same batches as an uninterrupted one.
    """

    def __init__(self, dataset: Dataset, runtime: Runtime, seed: int) -> None:
        self.base = DistributedSampler(dataset, num_replicas=runtime.world_size, rank=runtime.rank,
                                       shuffle=True, seed=seed, drop_last=False)
        self.skip = 0

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        self.base.set_epoch(epoch)
        self.skip = skip

    def __iter__(self) -> Iterator[int]:
        return iter(list(self.base)[self.skip:])

    def __len__(self) -> int:
        return len(self.base) - self.skip


class ShardSampler(Sampler[int]):
    """Every ``world_size``-th index from ``rank``: each evaluation sample on exactly one process, none twice."""

    def __init__(self, length: int, runtime: Runtime) -> None:
        self.indices = list(range(runtime.rank, length, runtime.world_size))

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


def train_loader(train_set: Dataset, runtime: Runtime, seed: int, batch_size: int, workers: int) -> DataLoader:
    """The training split's loader: this rank's shard, shuffled by ``seed + epoch`` (a :class:`ResumableSampler`,
    ``loader.sampler``), whole batches only; call :func:`start_epoch` before each epoch."""
    return DataLoader(train_set, batch_size=batch_size, sampler=ResumableSampler(train_set, runtime, seed),
                      num_workers=workers, drop_last=True, generator=torch.Generator(),
                      pin_memory=runtime.device.type == "cuda", persistent_workers=False)


def start_epoch(loader: DataLoader, runtime: Runtime, seed: int, epoch: int, skip: int = 0) -> None:
    """Set a :func:`train_loader` to ``epoch``: its order, the first ``skip`` samples passed over (a resumed
    epoch), and the seeds of its workers.

    DataLoader seeds worker ``k`` with ``base + k``, ``base`` drawn from the loader's generator, and the workers
    draw the augmentation from torch's global RNG. The generator is seeded by ``seed``, ``epoch`` and the rank:
    every run with the same ``--seed`` sees the same augmentation, each epoch other draws, and each rank its
    own (as each rank's global RNG, which draws it with ``--workers 0``, is seeded apart). Seeded by run and
    epoch alone, worker ``k`` of every rank would draw the same scales, crops and flips in lockstep.
    """
    loader.sampler.set_epoch(epoch, skip=skip)
    # the CPU generator keeps a seed's low 32 bits only: the rank enters through an odd 32-bit multiplier
    loader.generator.manual_seed((seed * 100003 + epoch + runtime.rank * 0x9E3779B1) & 0xFFFFFFFF)


def broadcast_buffers(model: torch.nn.Module) -> None:
    """Rank 0's buffers (BatchNorm's running statistics) to every rank of the default group, in place.

    Call it before the ranks evaluate their shards, so that every rank scores the model rank 0 saves: in each
    training forward DDP broadcasts the buffers first, and then every rank updates them from its own batch
    (SyncBatchNorm, which the CUDA runs take, keeps them equal; the CPU's gloo runs have none).
    """
    for buf in model.buffers():
        dist.broadcast(buf, src=0)
