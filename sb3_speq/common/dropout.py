"""
Dropout masks drawn as the dropped positions (i.i.d. geometric gaps: the distribution of one Bernoulli draw per
element) instead of a random number per element, most of which are wasted at SPEQ's rates (docs/performance.md).
"""

from __future__ import annotations

import math

import torch as th

#: above this rate the geometric sampler draws almost as many numbers as the dense one
SPARSE_MAX_RATE = 0.25


def dropped_positions(numel: int, p: float, device: th.device | str = "cpu") -> th.Tensor:
    """
    Sorted flat positions of the zeros of an i.i.d. Bernoulli(``p``) mask of ``numel`` elements: each
    gap between two is Geometric(p), ``floor(log(V) / log(1 - p))`` with ``V`` uniform on (0, 1].
    """
    log_keep = math.log1p(-p)
    mean = numel * p
    # enough gaps to cover numel elements with overwhelming probability (8 sigma); the loop keeps it exact
    n_draws = int(mean + 8.0 * math.sqrt(mean) + 16)
    chunks = []
    start = 0
    while True:
        uniform = 1.0 - th.rand(n_draws, dtype=th.float64, device=device)  # in (0, 1]
        gaps = th.floor(th.log(uniform) / log_keep).to(th.int64)
        positions = th.cumsum(gaps + 1, dim=0) + (start - 1)
        if int(positions[-1]) >= numel:
            # positions are sorted: keep those inside the mask
            chunks.append(positions[: int(th.searchsorted(positions, numel))])
            break
        chunks.append(positions)
        start = int(positions[-1]) + 1
    return chunks[0] if len(chunks) == 1 else th.cat(chunks)


class PositionPool:
    """
    Dropped positions of ``masks_per_draw`` masks of ``numel`` elements drawn as one Bernoulli process (the same
    distribution as independent masks): a list pop per mask on the hot path instead of a dozen tensor operations.
    """

    def __init__(self, numel: int, p: float, device: th.device | str = "cpu", masks_per_draw: int = 64):
        self.numel = numel
        self.p = p
        self.device = device
        self.masks_per_draw = masks_per_draw
        self._bounds = th.arange(1, masks_per_draw + 1, device=device) * numel
        self._ready: list[tuple[th.Tensor, int]] = []

    def next(self) -> th.Tensor:
        """Positions of the zeros of the next mask (int64, sorted, in ``[0, numel)``)."""
        if not self._ready:
            positions = dropped_positions(self.numel * self.masks_per_draw, self.p, self.device)
            # positions are sorted: mask i holds those in [i * numel, (i + 1) * numel)
            ends = th.searchsorted(positions, self._bounds).tolist()
            starts = [0, *ends[:-1]]
            self._ready = [(positions[a:b], i) for i, (a, b) in enumerate(zip(starts, ends))][::-1]
        chunk, index = self._ready.pop()
        return chunk - index * self.numel if index else chunk


class MaskSampler:
    """
    Inverted-dropout masks (0 where a unit is dropped with probability ``p``, ``1 / (1 - p)`` elsewhere).

    :param p: drop probability, in [0, 1)
    :param method: ``"sparse"`` (:func:`dropped_positions`), ``"torch"`` (a Bernoulli draw per element) or
        ``"auto"``: sparse on CPU for ``p <= SPARSE_MAX_RATE``, torch otherwise (on CUDA it needs no host sync)
    :param reuse: rewrite one buffer per ``slot`` where the dropped positions change, not a new mask per draw
        (for a caller done with each slot's mask before that slot's next draw, as a phase update: one slot per
        hidden layer, so that two layers of one forward pass never share a buffer)
    """

    def __init__(self, p: float, method: str = "auto", reuse: bool = False):
        self.p = p
        self.method = method
        self.reuse = reuse
        self.scale = 1.0 / (1.0 - p)
        self._pools: dict[tuple[int, th.device], PositionPool] = {}
        self._buffers: dict[tuple[int, tuple[int, ...], th.device, th.dtype], tuple[th.Tensor, th.Tensor]] = {}

    def sparse(self, device: th.device) -> bool:
        """Whether masks on ``device`` are drawn as geometric positions."""
        return self.method == "sparse" or (self.method == "auto" and device.type == "cpu" and self.p <= SPARSE_MAX_RATE)

    def draw(self, shape: tuple[int, ...], device: th.device, dtype: th.dtype = th.float32, slot: int = 0) -> th.Tensor:
        """
        A new mask of ``shape`` (int64 positions are drawn on ``device``); with ``reuse``, written into the buffer
        of ``slot``, which the previous draw for that slot returned (a mask of another slot is never touched).
        """
        if not self.sparse(device):
            return th.empty(shape, device=device, dtype=dtype).bernoulli_(1.0 - self.p).mul_(self.scale)
        numel = math.prod(shape)
        pool = self._pools.get((numel, device))
        if pool is None:
            pool = self._pools[(numel, device)] = PositionPool(numel, self.p, device)
        positions = pool.next()
        key = (slot, shape, device, dtype)
        if self.reuse and key in self._buffers:
            mask, previous = self._buffers[key]
            mask.view(-1).index_fill_(0, previous, self.scale)
        else:
            mask = th.full(shape, self.scale, device=device, dtype=dtype)
        mask.view(-1).index_fill_(0, positions, 0.0)
        if self.reuse:
            self._buffers[key] = (mask, positions)
        return mask
