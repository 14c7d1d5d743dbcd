"""
Dropout whose mask is drawn by sampling the dropped positions instead of one uniform per element.

Why: on CPU, ``torch.nn.functional.dropout`` draws one random number per element with the
Mersenne-Twister engine, about 0.4 ms per 256x256 activation on the 2-core Xeon this package is
developed on. At the dropout rates SPEQ uses (1e-4 to 1e-1) almost every draw is wasted. The
positions of the zeros of an i.i.d. Bernoulli(p) mask are the partial sums of i.i.d. geometric gaps,
so drawing ``~n*p`` geometric variables gives a mask with exactly the same distribution (up to the
float64 resolution of the uniform draws) for a small fraction of the cost.
"""

from __future__ import annotations

import math

import torch as th

#: Above this rate the geometric sampler draws almost as many numbers as the dense one.
SPARSE_MAX_RATE = 0.25


def dropped_positions(numel: int, p: float, device: th.device | str = "cpu") -> th.Tensor:
    """
    Flat positions of the zeros of an i.i.d. Bernoulli mask with drop probability ``p``.

    Each gap between two dropped positions is Geometric(p): ``floor(log(V) / log(1 - p))``
    with ``V`` uniform on (0, 1].

    :param numel: number of elements of the mask
    :param p: probability that an element is dropped, in (0, 1)
    :param device: where to draw the random numbers
    :return: a sorted int64 tensor of distinct positions in ``[0, numel)``
    """
    log_keep = math.log1p(-p)
    mean = numel * p
    # Draw enough gaps to cover ``numel`` elements with overwhelming probability (8 sigma); the
    # loop below keeps the result exact in the rare case they do not.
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
    Dropped positions for many masks of one size, drawn together.

    One Bernoulli process over ``masks_per_draw * numel`` elements is ``masks_per_draw`` independent
    masks of ``numel`` elements, so drawing them at once changes nothing in distribution; it replaces
    a dozen small tensor operations per mask by a list pop, which matters on the hot path (each short
    serial section between two multithreaded kernels was measured to cost more inside the update
    than in isolation).

    :param numel: elements per mask
    :param p: drop probability, in (0, 1)
    :param device: where to draw
    :param masks_per_draw: masks drawn together
    """

    def __init__(self, numel: int, p: float, device: th.device | str = "cpu", masks_per_draw: int = 64):
        self.numel, self.p, self.device, self.masks_per_draw = numel, p, device, masks_per_draw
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
    Inverted-dropout masks for activations of a given shape: 0 where a unit is dropped, ``1 / (1 - p)``
    where it is kept, each element dropped independently with probability ``p``.

    :param p: drop probability, in [0, 1)
    :param method: ``"sparse"`` (the dropped positions drawn as geometric gaps, see
        :func:`dropped_positions`), ``"torch"`` (one Bernoulli draw per element with torch's
        generator) or ``"auto"``: sparse on CPU for ``p <= SPARSE_MAX_RATE``, where it is measured
        faster, torch otherwise (on CUDA the dense Philox sampler is fast and needs no host
        synchronisation)
    :param reuse: keep one buffer per shape and rewrite only the positions that change (the
        previous and the new dropped ones) instead of allocating a mask per draw. A reused mask is
        overwritten by the next draw of the same shape, so only a caller that is done with a mask
        before drawing the next one (a phase update) may ask for it
    """

    def __init__(self, p: float, method: str = "auto", reuse: bool = False):
        self.p, self.method, self.reuse = p, method, reuse
        self.scale = 1.0 / (1.0 - p)
        self._pools: dict[tuple[int, th.device], PositionPool] = {}
        self._buffers: dict[tuple[tuple[int, ...], th.device, th.dtype], tuple[th.Tensor, th.Tensor | None]] = {}

    def sparse(self, device: th.device) -> bool:
        """Whether masks on ``device`` are drawn as geometric positions."""
        return self.method == "sparse" or (self.method == "auto" and device.type == "cpu" and self.p <= SPARSE_MAX_RATE)

    def draw(self, shape: tuple[int, ...], device: th.device, dtype: th.dtype = th.float32) -> th.Tensor:
        """A new mask of ``shape`` (int64 positions are drawn on ``device``)."""
        if not self.sparse(device):
            return th.empty(shape, device=device, dtype=dtype).bernoulli_(1.0 - self.p).mul_(self.scale)
        numel = math.prod(shape)
        pool = self._pools.get((numel, device))
        if pool is None:
            pool = self._pools[(numel, device)] = PositionPool(numel, self.p, device)
        positions = pool.next()
        key = (shape, device, dtype)
        if self.reuse and key in self._buffers:
            mask, previous = self._buffers[key]
            mask.view(-1).index_fill_(0, previous, self.scale)  # type: ignore[arg-type]
        else:
            mask = th.full(shape, self.scale, device=device, dtype=dtype)
        mask.view(-1).index_fill_(0, positions, 0.0)
        if self.reuse:
            self._buffers[key] = (mask, positions)
        return mask
