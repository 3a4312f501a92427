"""Admissible ranges of the inputs an RVE evaluation gets from outside (the wire, the macro
solver): checked before anything is allocated by their size.  No numba here: the macro server
and the wire import this without the kernels."""

from __future__ import annotations

import numpy as np

MAX_STRETCH = 100.0
"""The admissible principal stretches of a deformation gradient an RVE is deformed by lie in
[1/MAX_STRETCH, MAX_STRETCH].  Beyond it no granular RVE is meaningful (its particles separate
or are crushed), and the cell's search grid would grow with the stretched area."""

BATCH_TIMEOUT_RANGE = (0.1, 86_400.0)
"""Admissible seconds a worker may take to answer one batch (``[dispatch] batch_timeout``,
``fe2dem run --batch-timeout``)."""

PRECON_SHIFT_RANGE = (1e-6, 10.0)
"""Admissible shift δ of the stiffness preconditioner (``RelaxParams.precon_shift``, checked
there; job ``material.precon_shift``, ``fe2dem rve … --precon-shift``)."""


def overstretched(F) -> np.ndarray:
    """Mask (n,) of the finite deformation gradients (n, 2, 2) with det F > 0 whose principal
    stretches (singular values) leave [1/MAX_STRETCH, MAX_STRETCH]; non-finite or inverted F
    are left to the caller's own test (False here)."""
    F = np.asarray(F, dtype=np.float64).reshape(-1, 2, 2)
    out = np.zeros(F.shape[0], bool)
    with np.errstate(invalid="ignore", over="ignore"):
        det = F[:, 0, 0] * F[:, 1, 1] - F[:, 0, 1] * F[:, 1, 0]
        ok = np.isfinite(F).all(axis=(1, 2)) & np.isfinite(det) & (det > 0.0)
    if ok.any():
        s = np.linalg.svd(F[ok], compute_uv=False)
        out[ok] = (s[:, 0] > MAX_STRETCH) | (s[:, 1] < 1.0 / MAX_STRETCH)
    out |= (~ok) & np.isfinite(F).all(axis=(1, 2)) & ~np.isfinite(det)
    return out
