"""A smooth motion basis: the span of the first K orthonormal DCT-II vectors over the T states of a motion.

With `ModelConfig.motion_basis = K > 0` the whole diffusion process lives in that span: the training motions
and their noise are projected onto it, and so are the network's output, the start of a refinement and the
result of every step. A denoiser that cannot remove small per-state noise then cannot leave it behind
either: a motion of the span has no component faster than K/2 cycles over its length. The C++ engine
(include/r2diff/motion_basis.hpp) builds the same basis from T and K; nothing of it is stored in a model file.

A noise spectrum (`ModelConfig.noise_spectrum`) scales the noise per term: z -> B diag(s) B^T z. Retrieval errors
live in the slow terms (a motion to a wrong place is a wrong offset and drift, not a jitter), so noise as large
in the fast terms only gives the denoiser residual to leave behind there.
"""

from __future__ import annotations

import numpy as np
import torch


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


def reconstruction_error(motions: np.ndarray, terms: int) -> np.ndarray:
    """|m - B B^T m| per value of raw motions (E, T, D): what the basis of K terms cannot represent."""
    basis = dct_basis(motions.shape[1], terms)
    return np.abs(motions - basis @ (basis.T @ motions))
