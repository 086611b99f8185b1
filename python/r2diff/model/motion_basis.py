"""A smooth motion basis: a K-dimensional span of smooth functions over the T states of a motion.

With `ModelConfig.motion_basis = K > 0` the whole diffusion process lives in that span: the training motions
and their noise are projected onto it, and so are the network's output, the start of a refinement and the
result of every step. A denoiser that cannot remove small per-state noise then cannot leave it behind
either. Two kinds (`ModelConfig.motion_basis_kind`):

- "dct": the first K orthonormal DCT-II vectors, no component faster than K/2 cycles over the motion. A cut
  cosine series rings: a demonstration projected onto it is rougher than the demonstration itself.
- "bspline": the clamped uniform cubic B-splines with K coefficients over the motion's span of time,
  orthonormalised in their order (Gram-Schmidt; the Q of a QR with a positive diagonal). Piecewise cubic with
  continuous second derivatives and local support, so a projection follows the demonstration without ringing.

The C++ engine (include/r2diff/motion_basis.hpp) builds the same basis from the kind, T and K; nothing of it is
stored in a model file.

A noise spectrum (`ModelConfig.noise_spectrum`) scales the noise per term: z -> B diag(s) B^T z. Retrieval errors
live in the slow terms (a motion to a wrong place is a wrong offset and drift, not a jitter), so noise as large
in the fast terms only gives the denoiser residual to leave behind there.
"""

from __future__ import annotations

import numpy as np
import torch

from r2diff.model.config import BASIS_KINDS, BSPLINE_DEGREE


def dct_basis(length: int, terms: int) -> np.ndarray:
    """(T, K) float64, column k = the k-th orthonormal DCT-II vector: c_k cos(pi (t + 1/2) k / T),
    c_0 = sqrt(1 / T), c_k = sqrt(2 / T)."""
    if not 1 <= terms <= length:
        raise ValueError(f"motion basis: need 1 <= K <= T = {length}, got K = {terms}")
    t = np.arange(length, dtype=np.float64)[:, None] + 0.5
    k = np.arange(terms, dtype=np.float64)[None, :]
    basis = np.sqrt(2.0 / length) * np.cos(np.pi * t * k / length)
    basis[:, 0] = np.sqrt(1.0 / length)
    return basis


def bspline_knots(terms: int, degree: int = BSPLINE_DEGREE) -> np.ndarray:
    """The K + degree + 1 knots of K clamped uniform B-splines on [0, 1]: degree + 1 at each end."""
    if terms <= degree:
        raise ValueError(f"motion basis: degree-{degree} B-splines need K > {degree} terms, got K = {terms}")
    return np.concatenate([np.zeros(degree), np.arange(terms - degree + 1) / (terms - degree), np.ones(degree)])


def bspline_values(length: int, terms: int, degree: int = BSPLINE_DEGREE) -> np.ndarray:
    """(T, K) float64: the K clamped uniform B-splines at the state times (t + 1/2) / T, by Cox-de Boor."""
    knots = bspline_knots(terms, degree)
    x = (np.arange(length, dtype=np.float64) + 0.5) / length
    # Degree 0: the indicator of each knot interval [k_j, k_{j+1}); the times lie inside (0, 1).
    values = ((knots[None, :-1] <= x[:, None]) & (x[:, None] < knots[None, 1:])).astype(np.float64)
    for p in range(1, degree + 1):
        nxt = np.zeros((length, len(knots) - 1 - p))
        for j in range(nxt.shape[1]):
            left, right = knots[j + p] - knots[j], knots[j + p + 1] - knots[j + 1]
            if left > 0:
                nxt[:, j] += (x - knots[j]) / left * values[:, j]
            if right > 0:
                nxt[:, j] += (knots[j + p + 1] - x) / right * values[:, j + 1]
        values = nxt
    return values


def bspline_basis(length: int, terms: int) -> np.ndarray:
    """(T, K) float64: the B-splines of `bspline_values` orthonormalised in their order, the Q of their QR
    decomposition with a positive diagonal of R (so it is unique: Gram-Schmidt's result)."""
    if not terms <= length:
        raise ValueError(f"motion basis: need K <= T = {length}, got K = {terms}")
    q, r = np.linalg.qr(bspline_values(length, terms))
    if not np.all(np.abs(np.diag(r)) > 1e-8):
        raise ValueError(f"motion basis: {terms} B-splines are not independent over {length} states")
    return q * np.sign(np.diag(r))[None, :]


def motion_basis(kind: str, length: int, terms: int) -> np.ndarray:
    """(T, K) float64 orthonormal basis of a kind of `BASIS_KINDS`."""
    if kind == "dct":
        return dct_basis(length, terms)
    if kind == "bspline":
        return bspline_basis(length, terms)
    raise ValueError(f"motion basis: kind must be one of {BASIS_KINDS}, got {kind!r}")


def project(x: torch.Tensor, basis: torch.Tensor) -> torch.Tensor:
    """x (..., T, D) -> B (B^T x): the nearest motion of the span, per state dimension."""
    return basis @ (basis.transpose(0, 1) @ x)


def shape(z: torch.Tensor, basis: torch.Tensor, scales: torch.Tensor) -> torch.Tensor:
    """z (..., T, D) -> B diag(scales) B^T z: onto the span, each term's coefficient times its scale."""
    return basis @ (scales[:, None] * (basis.transpose(0, 1) @ z))


# Smallest scale of a neighbour spectrum: every term keeps some noise, so the process still moves each of them.
SPECTRUM_FLOOR = 0.01


def neighbour_spectrum(motions: np.ndarray, neighbour: np.ndarray, terms: int, weights: np.ndarray,
                       floor: float = SPECTRUM_FLOOR) -> np.ndarray:
    """(K,) noise scales from the retrieval errors a refinement is tuned for: the RMS per DCT term of each
    normalised motion (J, T, D) minus its nearest neighbour (`neighbour`, as the schedule tuning finds it),
    with the tuning's per-dimension weights, over the largest term's, floored at `floor`."""
    basis = dct_basis(motions.shape[1], terms)
    coefficients = np.einsum("tk,jtd->jkd", basis, motions - motions[neighbour])
    rms = np.sqrt((coefficients**2 * weights).sum(axis=(0, 2)) / (len(motions) * weights.sum()))
    if not rms.max() > 0:
        raise ValueError("noise spectrum: every motion equals its neighbour, so the retrieval errors have no spectrum")
    return np.maximum(rms / rms.max(), floor)
