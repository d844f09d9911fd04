"""Shared random-process and digitisation helpers."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def gauss_markov(
    rng: np.random.Generator, n: int, dt: float, sigma: float, tau: float, dims: int = 3
) -> Array:
    """First-order Gauss-Markov process sampled every ``dt``: exact discretisation
    ``b[k+1] = phi b[k] + sigma sqrt(1 - phi^2) w[k]``, ``phi = exp(-dt/tau)``, started from its
    stationary distribution N(0, sigma^2) so its variance is sigma^2 at all times."""
    if n <= 0:
        return np.zeros((0, dims))
    if sigma == 0.0:
        rng.standard_normal((n, dims))  # keep the stream position independent of sigma
        return np.zeros((n, dims))
    w = rng.standard_normal((n, dims))
    phi = math.exp(-dt / tau)
    u = w * (sigma * math.sqrt(1.0 - phi * phi))
    u[0] = w[0] * sigma
    return ar1(u, phi)


def ar1(u: Array, phi: float) -> Array:
    """``x[0] = u[0]; x[k] = phi x[k-1] + u[k]`` vectorised in blocks: inside a block
    ``x[j] = phi^j (x0 + sum_{i<=j} phi^-i u[i])``, with blocks short enough that phi^-j stays tame."""
    n = len(u)
    x = np.empty_like(u)
    if phi <= 0.0:
        x[:] = u
        return x
    blk = int(min(max(math.log(1e8) / max(-math.log(phi), 1e-300), 1.0), 1 << 16))
    carry = np.zeros(u.shape[1:])
    for s in range(0, n, blk):
        e = min(s + blk, n)
        j = np.arange(e - s, dtype=float)
        pw = phi**j
        shape = (-1,) + (1,) * (u.ndim - 1)
        acc = np.cumsum(u[s:e] / pw.reshape(shape), axis=0)
        x[s:e] = pw.reshape(shape) * (carry * phi + acc)
        carry = x[e - 1]
    return x


def quantise(x: Array, full_scale: float, bits: int) -> Array:
    """Round to the LSB of a signed ``bits``-bit converter spanning +/-full_scale and saturate
    (two's-complement range). ``bits = 0`` means no rounding, saturation only."""
    if not math.isfinite(full_scale):
        return x
    if bits <= 0:
        return np.clip(x, -full_scale, full_scale)
    lsb = full_scale / float(1 << (bits - 1))
    top = float((1 << (bits - 1)) - 1)
    return np.clip(np.round(x / lsb), -top - 1.0, top) * lsb


def round_to(x: Array, step: float) -> Array:
    return x if step <= 0 else np.round(x / step) * step


def random_unit_vector(rng: np.random.Generator) -> Array:
    v = rng.standard_normal(3)
    return v / np.linalg.norm(v)


def spawn_rngs(seq: np.random.SeedSequence, k: int) -> list[np.random.Generator]:
    """``k`` independent generators from child seed sequences (order of calls fixes the streams)."""
    return [np.random.default_rng(s) for s in seq.spawn(k)]
