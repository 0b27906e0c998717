"""The order in which training sees samples: a pure function of (seed, step), so a resumed run reads
exactly what the uninterrupted one would have, and every DDP rank reads its own share."""

from __future__ import annotations

from typing import Iterator, List

import torch


def epoch_permutation(n: int, seed: int, epoch: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed * 100_003 + epoch)
    return torch.randperm(n, generator=g)


def batch_indices(n: int, seed: int, step: int, batch_size: int, rank: int = 0, world_size: int = 1) -> List[int]:
    """The dataset rows of one step's batch on one rank. The global stream of samples is the epochs'
    permutations back to back; step s, rank r, slot b reads position ((s * W + r) * B + b)."""
    out = []
    for b in range(batch_size):
        g = (step * world_size + rank) * batch_size + b
        epoch, pos = divmod(g, n)
        out.append(int(epoch_permutation(n, seed, epoch)[pos]))
    return out


class StepBatchSampler(torch.utils.data.Sampler):
    """Yields the batches of steps ``start .. stop - 1`` (for a DataLoader's ``batch_sampler``)."""

    def __init__(
        self, n: int, seed: int, start: int, stop: int, batch_size: int, rank: int = 0, world_size: int = 1
    ) -> None:
        if n < 1:
            raise ValueError("the training split is empty")
        self.n, self.seed, self.start, self.stop = n, seed, start, stop
        self.batch_size, self.rank, self.world_size = batch_size, rank, world_size

    def __iter__(self) -> Iterator[List[int]]:
        for step in range(self.start, self.stop):
            yield batch_indices(self.n, self.seed, step, self.batch_size, self.rank, self.world_size)

    def __len__(self) -> int:
        return max(0, self.stop - self.start)
