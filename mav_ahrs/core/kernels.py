"""The filter step's small-matrix kernels: compiled with numba when it is installed, numpy otherwise.

The error-state update works on 22 x 22 matrices with one to three measurement rows. In numpy each
of its dozen operations costs a microsecond or two of call overhead, more than the arithmetic; a
compiled loop does the whole update in a few. Both implementations compute the same thing (tested
against each other to 1e-12, and the estimator end to end), and the numpy one is the reference.

The default is numpy. An :class:`~mav_ahrs.Estimator` is given its backend when it is made
(``Estimator(params, kernels="numba")``, ``pip install mav-ahrs[fast]``): the compiling, or loading the
machine code cached beside this file, happens then, before any sample. A replay records its choice
with :func:`select` (``mav-ahrs replay --fast`` takes numba only for a log long enough to pay back its
load time) and passes :func:`load`'s answer to the estimator it makes. They are not for the live
service, because numba costs about 160 MB of memory per process (LLVM) and the live service needs
0.5 % of a core anyway. Live and replay outputs are equal to the bit when both run on the same
backend; across backends they differ by round-off (summation order).

* ``innovation``: S = H P H^T + R, and the test ratios r^2 / (gate^2 (H P H^T + R_gate)).
* ``joseph``: K = P H^T S^-1 (rows masked), P <- (I - K H) P (I - K H)^T + K R K^T, returns K r.
  Multiplied out as P - K (P H^T)^T - (P H^T) K^T + K S K^T: the same for any gain, masked too.
* ``reset_attitude``: P <- G P G^T on the attitude rows and columns, G = I + [phi/2 x].
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mav_ahrs.core.state import ATT, ERROR_STATE_SIZE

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
    """P H^T, skipping H's zeros: the Jacobians have a few non-zeros in 19."""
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


Compiled = tuple[Callable[..., Any], Callable[..., Any], Callable[..., Any]]
BACKENDS = ("numba", "numpy")


@dataclass(frozen=True, slots=True)
class Kernels:
    """One backend's three kernels (see the module docstring), called as ``kernels.joseph(...)``."""

    name: str
    innovation: Callable[..., tuple[FloatArray, FloatArray]]
    joseph: Callable[..., FloatArray]
    reset_attitude: Callable[..., None]


NUMPY = Kernels("numpy", _innovation_np, _joseph_np, _reset_attitude_np)


def backend(name: str) -> Kernels:
    """The kernels of ``name`` ("numpy" or "numba", compiled now). ImportError if numba is asked for and
    not installed."""
    if name not in BACKENDS:
        raise ValueError(f"kernels {name!r}: expected numba or numpy")
    if name == "numpy":
        return NUMPY
    k = compiled()
    if k is None:
        raise ImportError('the numba kernels need numba: pip install "mav-ahrs[fast]"')
    return Kernels("numba", *k)


_REPLAY_CHOICE: list[str] = []


def select(name: str) -> str:
    """Record a replay's choice of backend (checked and compiled now) for :func:`load` to answer."""
    backend(name)
    _REPLAY_CHOICE[:] = [name]
    return name


def load() -> str:
    """The backend :func:`select` last recorded in this process, else "numpy"."""
    return _REPLAY_CHOICE[0] if _REPLAY_CHOICE else "numpy"


def numba_installed() -> bool:
    """Whether numba can be imported, without importing it (it costs ~0.5 s and 120 MB)."""
    import importlib.util

    return importlib.util.find_spec("numba") is not None


_COMPILED: list[Compiled | None] = []


def compiled() -> Compiled | None:
    """The compiled kernels (compiled or loaded from the cache on the first call), None without numba.
    An estimator uses them when it is made with ``kernels="numba"``."""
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


def _warm(k: Compiled) -> None:
    """Compile now, for the array types the filter passes (one and three measurement rows)."""
    for m in (1, 3):
        p = np.eye(ERROR_STATE_SIZE)
        h = np.zeros((m, ERROR_STATE_SIZE))
        h[:, :m] = np.eye(m)
        r = np.ones(m)
        s, _ = k[0](p, h, r, r, r, 1.0)
        k[1](p, h, s, r, r, np.ones(ERROR_STATE_SIZE))
    k[2](np.eye(ERROR_STATE_SIZE), ATT.start, 0.0, 0.0, 0.0)
