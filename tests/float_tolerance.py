"""How far two float32 runs of the same deterministic sampler may differ when only the batch size
or the BLAS thread count changes.

BLAS picks its kernel (blocking, vector width, how a dot product is split across threads) by the
matrix shapes and the thread count, and every kernel sums in its own order, so one float32 matmul
can differ in its last bit or two, i.e. by about the float32 epsilon relative to its output. One
network pass is a chain of some dozen such matmuls and reductions (embeddings, attention,
feedforward, norms, output), so we allow :data:`EPS_PER_PASS` epsilons per pass; the sampler feeds
each pass's output into the next, so the differences add up over its passes. The positions are the
cumulative sum of the de-normalised increments, so the absolute scale is the largest coordinate.

Measured: the shipped model's ddim, 4 passes, chunked on 2 threads against one thread: 1.95e-6 on
outputs of 3.9 (the bound: 7.4e-6); a tiny model's dpmsolver++, 20 passes, batch 4 against 6:
3e-5 m at 223 m (the bound: 8.5e-3 m; 3e-5 m was also seen across machines). A real batching bug
(another trajectory's noise or class, a dropped chunk) moves positions by centimetres to metres.
"""

from __future__ import annotations

import numpy as np

FLOAT32_EPS = float(np.finfo(np.float32).eps)
EPS_PER_PASS = 16  # float32 epsilons one network pass may add (see the module docstring)


def network_passes(steps: int, guidance: float) -> int:
    """Denoiser calls of a deterministic sampler: two per step under classifier-free guidance."""
    return steps * (1 if guidance == 1.0 else 2)


def kernel_tolerance(positions: np.ndarray, passes: int) -> float:
    """The absolute tolerance: :data:`EPS_PER_PASS` float32 epsilons per network pass, at the
    largest coordinate (see the module docstring)."""
    return passes * EPS_PER_PASS * FLOAT32_EPS * float(np.abs(positions).max())


def assert_same_up_to_kernels(actual: np.ndarray, expected: np.ndarray, passes: int) -> None:
    """The two runs agree up to BLAS kernel choice (see the module docstring)."""
    np.testing.assert_allclose(actual, expected, rtol=0, atol=kernel_tolerance(expected, passes))
