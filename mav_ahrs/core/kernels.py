"""The filter step's small-matrix kernels: compiled with numba when it is installed, numpy otherwise.

The error-state update works on 18 x 18 matrices with one to three measurement rows. In numpy each
of its dozen operations costs a microsecond or two of call overhead, more than the arithmetic; a
compiled loop does the whole update in a few. Both implementations compute the same thing (tested
against each other to 1e-12, and the estimator end to end), and the numpy one is the reference.

The default is numpy. ``MAV_AHRS_KERNELS=numba`` (``pip install mav-ahrs[fast]``) makes a process use
the compiled kernels; a replay passes its own choice to :func:`select` (``mav-ahrs replay --fast``
takes numba only for a log long enough to pay back its load time). They are not for the live
service, because numba costs about 160 MB of memory per process (LLVM) and the live service needs
0.5 % of a core anyway. The choice is made once per process, at the first :func:`load` (an
:class:`~mav_ahrs.Estimator` calls it when it is made, so that compiling, or loading the machine code
cached beside this file, happens before any sample). Live and replay outputs are equal to the bit
when both run on the same backend; across backends they differ by round-off (summation order).

* :func:`innovation`: S = H P H^T + R, and the test ratios r^2 / (gate^2 (H P H^T + R_gate)).
* :func:`joseph`: K = P H^T S^-1 (rows masked), P <- (I - K H) P (I - K H)^T + K R K^T, returns K r.
  Multiplied out as P - K (P H^T)^T - (P H^T) K^T + K S K^T: the same for any gain, masked too.
* :func:`reset_attitude`: P <- G P G^T on the attitude rows and columns, G = I + [phi/2 x].
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

_DIAG = {m: np.diag_indices(m) for m in range(1, 7)}


# ---------------------------------------------------------------------------- numpy (the reference)
def _innovation_np(
    p: FloatArray, h: FloatArray, r: FloatArray, r_gate: FloatArray, residual: FloatArray, gate_sigma: float
) -> tuple[FloatArray, FloatArray]:
    hph = h @ p @ h.T
    hph_diag = hph.diagonal().copy()
    s = hph
    s[_DIAG[len(hph_diag)]] += r
    ratios: FloatArray = residual**2 / (gate_sigma * gate_sigma * (hph_diag + r_gate))
    return s, ratios


def _joseph_np(
    p: FloatArray, h: FloatArray, s: FloatArray, r: FloatArray, residual: FloatArray, mask: FloatArray
) -> FloatArray:
    ph_t = p @ h.T
    if s.shape[0] == 1:
        gain = ph_t / s[0, 0]
    else:
        gain = np.linalg.solve(s, ph_t.T).T
    gain *= mask[:, None]
    k_b = gain @ ph_t.T
    new_p = p - k_b - k_b.T + (gain @ s) @ gain.T
    p[:, :] = 0.5 * (new_p + new_p.T)
    dx: FloatArray = gain @ residual
    return dx


def _reset_attitude_np(p: FloatArray, att: int, phi0: float, phi1: float, phi2: float) -> None:
    g = np.array(
        [[1.0, -0.5 * phi2, 0.5 * phi1], [0.5 * phi2, 1.0, -0.5 * phi0], [-0.5 * phi1, 0.5 * phi0, 1.0]]
    )
    block = slice(att, att + 3)
    p[block, :] = g @ p[block, :]
    p[:, block] = p[:, block] @ g.T


# ---------------------------------------------------------------------------- compiled
def _ph_t_loops(p: Any, h: Any) -> Any:
    """P H^T, skipping H's zeros: the Jacobians have a few non-zeros in 18."""
    m, n = h.shape
    ph_t = np.zeros((n, m))
    for i in range(n):
        for j in range(m):
            acc = 0.0
            for k in range(n):
                if h[j, k] != 0.0:
                    acc += p[i, k] * h[j, k]
            ph_t[i, j] = acc
    return ph_t


_ph_t: Any = _ph_t_loops  # the kernels call it by this name: compiled() rebinds it to its compiled self


def _innovation_loops(
    p: Any, h: Any, r: Any, r_gate: Any, residual: Any, gate_sigma: float
) -> tuple[Any, Any]:
    m, n = h.shape
    ph_t = _ph_t(p, h)
    s = np.zeros((m, m))
    for a in range(m):
        for b in range(m):
            acc = 0.0
            for k in range(n):
                if h[a, k] != 0.0:
                    acc += h[a, k] * ph_t[k, b]
            s[a, b] = acc
    ratios = np.empty(m)
    for a in range(m):
        ratios[a] = residual[a] ** 2 / (gate_sigma * gate_sigma * (s[a, a] + r_gate[a]))
        s[a, a] += r[a]
    return s, ratios


def _joseph_loops(p: Any, h: Any, s: Any, r: Any, residual: Any, mask: Any) -> Any:
    m, n = h.shape
    ph_t = _ph_t(p, h)
    s_inv = np.linalg.inv(s) if m > 1 else np.full((1, 1), 1.0 / s[0, 0])
    gain = np.zeros((n, m))
    for i in range(n):
        for j in range(m):
            acc = 0.0
            for k in range(m):
                acc += ph_t[i, k] * s_inv[k, j]
            gain[i, j] = acc * mask[i]
    k_s = np.zeros((n, m))
    for i in range(n):
        for j in range(m):
            acc = 0.0
            for k in range(m):
                acc += gain[i, k] * s[k, j]
            k_s[i, j] = acc
    for i in range(n):
        for j in range(i, n):
            acc = 0.0
            for k in range(m):
                acc += k_s[i, k] * gain[j, k] - gain[i, k] * ph_t[j, k] - ph_t[i, k] * gain[j, k]
            # The correction is symmetric (S is): symmetrising P alone is 0.5 (P + P^T) of the result.
            v = 0.5 * (p[i, j] + p[j, i]) + acc
            p[i, j] = v
            p[j, i] = v
    dx = np.zeros(n)
    for i in range(n):
        acc = 0.0
        for k in range(m):
            acc += gain[i, k] * residual[k]
        dx[i] = acc
    return dx


def _reset_attitude_loops(p: Any, att: int, phi0: float, phi1: float, phi2: float) -> None:
    n = p.shape[0]
    g = np.array(
        [[1.0, -0.5 * phi2, 0.5 * phi1], [0.5 * phi2, 1.0, -0.5 * phi0], [-0.5 * phi1, 0.5 * phi0, 1.0]]
    )
    rows = np.empty((3, n))
    for a in range(3):
        for j in range(n):
            rows[a, j] = g[a, 0] * p[att, j] + g[a, 1] * p[att + 1, j] + g[a, 2] * p[att + 2, j]
    for a in range(3):
        for j in range(n):
            p[att + a, j] = rows[a, j]
    cols = np.empty((n, 3))
    for i in range(n):
        for a in range(3):
            cols[i, a] = p[i, att] * g[a, 0] + p[i, att + 1] * g[a, 1] + p[i, att + 2] * g[a, 2]
    for i in range(n):
        for a in range(3):
            p[i, att + a] = cols[i, a]


Kernels = tuple[Callable[..., Any], Callable[..., Any], Callable[..., Any]]
_KERNELS: Kernels | None = None
_BACKEND: str | None = None


def load() -> str:
    """Choose the backend (once per process) and compile; returns ``"numba"`` or ``"numpy"``."""
    global _KERNELS, _BACKEND
    if _BACKEND is not None:
        return _BACKEND
    choice = os.environ.get("MAV_AHRS_KERNELS", "numpy")
    if choice not in ("numba", "numpy"):
        raise ValueError(f"MAV_AHRS_KERNELS={choice!r}: expected numba or numpy")
    _KERNELS = compiled() if choice == "numba" else None
    if choice == "numba" and _KERNELS is None:
        raise ImportError("MAV_AHRS_KERNELS=numba needs numba: pip install mav-ahrs[fast]")
    _BACKEND = choice
    return _BACKEND


def select(backend: str) -> str:
    """Use ``backend`` ("numpy" or "numba") from now on in this process, whatever :func:`load` chose:
    a replay passes its choice explicitly. ImportError if numba is asked for and not installed."""
    global _KERNELS, _BACKEND
    if backend not in ("numba", "numpy"):
        raise ValueError(f"kernels {backend!r}: expected numba or numpy")
    chosen = compiled() if backend == "numba" else None
    if backend == "numba" and chosen is None:
        raise ImportError('the numba kernels need numba: pip install "mav-ahrs[fast]"')
    _KERNELS, _BACKEND = chosen, backend
    return backend


def numba_installed() -> bool:
    """Whether numba can be imported, without importing it (it costs ~0.5 s and 120 MB)."""
    import importlib.util

    return importlib.util.find_spec("numba") is not None


_COMPILED: list[Kernels | None] = []


def compiled() -> Kernels | None:
    """The compiled kernels (compiled or loaded from the cache on the first call), None without numba.
    Whether this process's filter uses them is :func:`load`'s choice."""
    if not _COMPILED:
        try:
            import numba  # type: ignore[import-untyped, unused-ignore]
        except ImportError:
            _COMPILED.append(None)
        else:
            global _ph_t
            jit = numba.njit(cache=True, error_model="numpy")  # x/0 -> inf, as the numpy path, not raise
            _ph_t = jit(_ph_t_loops)  # before the kernels that call it are compiled
            k = (jit(_innovation_loops), jit(_joseph_loops), jit(_reset_attitude_loops))
            _warm(k)
            _COMPILED.append(k)
    return _COMPILED[0]


def _warm(k: Kernels) -> None:
    """Compile now, for the array types the filter passes (one and three measurement rows)."""
    for m in (1, 3):
        p = np.eye(18)
        h = np.zeros((m, 18))
        h[:, :m] = np.eye(m)
        r = np.ones(m)
        s, _ = k[0](p, h, r, r, r, 1.0)
        k[1](p, h, s, r, r, np.ones(18))
    k[2](np.eye(18), 6, 0.0, 0.0, 0.0)


# ---------------------------------------------------------------------------- the API
def innovation(
    p: FloatArray, h: FloatArray, r: FloatArray, r_gate: FloatArray, residual: FloatArray, gate_sigma: float
) -> tuple[FloatArray, FloatArray]:
    """(S, test ratios) of one observation; ``p`` is not changed."""
    if _BACKEND is None:
        load()
    if _KERNELS is None:
        return _innovation_np(p, h, r, r_gate, residual, gate_sigma)
    s, ratios = _KERNELS[0](p, h, r, r_gate, residual, gate_sigma)
    return s, ratios


def joseph(
    p: FloatArray, h: FloatArray, s: FloatArray, r: FloatArray, residual: FloatArray, mask: FloatArray
) -> FloatArray:
    """Update ``p`` in place; return dx. ``mask`` (0/1 per state) zeroes the gain rows it excludes."""
    if _BACKEND is None:
        load()
    if _KERNELS is None:
        return _joseph_np(p, h, s, r, residual, mask)
    dx: FloatArray = _KERNELS[1](p, h, s, r, residual, mask)
    return dx


def reset_attitude(p: FloatArray, att: int, phi: tuple[float, float, float]) -> None:
    """P <- G P G^T on the attitude block starting at row ``att``, G = I + [phi/2 x], in place."""
    if _BACKEND is None:
        load()
    if _KERNELS is None:
        _reset_attitude_np(p, att, *phi)
    else:
        _KERNELS[2](p, att, *phi)


def reference() -> Kernels:
    """The numpy implementations (for tests comparing the two)."""
    return _innovation_np, _joseph_np, _reset_attitude_np

