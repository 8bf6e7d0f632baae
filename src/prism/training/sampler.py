"""A resumable, shardable batch sampler: the data order is a pure function of (seed, epoch).

Each epoch draws one permutation of the dataset from a generator seeded with (seed, epoch)
and cuts it into global batches of ``batch_size`` windows (the incomplete tail is dropped, so
every step sees the same number of windows). Global batch ``i`` is split into
``world_size * grad_accum`` equal micro-batches; rank r, accumulation step a gets micro-batch
``a * world_size + r``. The trainer's checkpoint stores (epoch, batches done in the epoch), and
``iter_epoch(epoch, start=k)`` resumes exactly there, for any world size that divides the batch.
"""

from __future__ import annotations

from typing import Iterator

import torch


class ResumableBatchSampler:
    def __init__(self, num_items: int, batch_size: int, seed: int, rank: int = 0, world_size: int = 1,
                 grad_accum: int = 1, shuffle: bool = True):
        if num_items < batch_size:
            raise ValueError(f"the dataset has {num_items} training windows, fewer than train.batch_size="
                             f"{batch_size}; lower train.batch_size or add data")
        parts = world_size * grad_accum
        if batch_size % parts:
            raise ValueError(f"train.batch_size={batch_size} must be divisible by world size x train.grad_accum "
                             f"= {world_size} x {grad_accum}")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is outside world size {world_size}")
        self.num_items, self.batch_size, self.seed = num_items, batch_size, seed
        self.rank, self.world_size, self.grad_accum, self.shuffle = rank, world_size, grad_accum, shuffle
        self.micro_batch = batch_size // parts

    @property
    def batches_per_epoch(self) -> int:
        return self.num_items // self.batch_size

    def permutation(self, epoch: int) -> torch.Tensor:
        if not self.shuffle:
            return torch.arange(self.num_items)
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
        return torch.randperm(self.num_items, generator=g)

    def global_batch(self, epoch: int, index: int) -> list[int]:
        perm = self.permutation(epoch)
        return perm[index * self.batch_size:(index + 1) * self.batch_size].tolist()

    def iter_epoch(self, epoch: int, start: int = 0) -> Iterator[list[int]]:
        """This rank's micro-batches of ``epoch`` from global batch ``start`` on, in order
        (``grad_accum`` consecutive items per optimizer step)."""
        perm = self.permutation(epoch)
        for i in range(start, self.batches_per_epoch):
            batch = perm[i * self.batch_size:(i + 1) * self.batch_size]
            for a in range(self.grad_accum):
                j = a * self.world_size + self.rank
                yield batch[j * self.micro_batch:(j + 1) * self.micro_batch].tolist()


class EpochBatches:
    """Adapter for ``DataLoader(batch_sampler=...)``: one epoch from a start position."""

    def __init__(self, sampler: ResumableBatchSampler, epoch: int, start: int):
        self.sampler, self.epoch, self.start = sampler, epoch, start

    def __iter__(self) -> Iterator[list[int]]:
        return self.sampler.iter_epoch(self.epoch, self.start)

    def __len__(self) -> int:
        return (self.sampler.batches_per_epoch - self.start) * self.sampler.grad_accum
