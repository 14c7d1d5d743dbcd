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
from torch.nn import functional as F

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


def sparse_dropout(x: th.Tensor, p: float) -> th.Tensor:
    """
    Inverted dropout (``F.dropout`` in training mode) with a geometrically sampled mask.

    :param x: input activations
    :param p: drop probability, in [0, 1)
    :return: ``x`` with each element zeroed with probability ``p`` and the rest scaled by ``1/(1-p)``
    """
    if p == 0.0:
        return x
    positions = dropped_positions(x.numel(), p, device=x.device)
    # ``x * c`` saves nothing for its backward, so filling it in place is autograd-safe and
    # spares the copy an out-of-place ``index_fill`` makes.
    out = x * (1.0 / (1.0 - p))
    out.view(-1).index_fill_(0, positions, 0.0)
    return out


def dropout(x: th.Tensor, p: float, training: bool, method: str = "auto") -> th.Tensor:
    """
    Inverted dropout with a choice of mask sampler.

    :param x: input activations
    :param p: drop probability, in [0, 1)
    :param training: dropout is the identity when False
    :param method: ``"sparse"`` (geometric positions), ``"torch"`` (``F.dropout``) or ``"auto"``:
        sparse on CPU for ``p <= SPARSE_MAX_RATE`` (where it is measured faster), torch otherwise
        (on CUDA the dense Philox sampler is already fast and needs no host synchronisation).
    :return: the activations after dropout
    """
    if not training or p == 0.0:
        return x
    if method == "sparse" or (method == "auto" and x.device.type == "cpu" and p <= SPARSE_MAX_RATE):
        return sparse_dropout(x, p)
    return F.dropout(x, p, training=True)
