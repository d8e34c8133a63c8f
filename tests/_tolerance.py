"""Float tolerances that follow from the computation being compared (docs/development.md, "Tolerances").

Two float computations of the same sums differ when their kernels add in another order, as they do
on another CPU's instruction set. A sum of `terms` numbers of size up to `magnitude` rounds once per
addition, so two orders differ by up to about `terms * magnitude * eps`; `rtol = terms * eps` covers
outputs larger than `magnitude`. Tests about the algebra (batched == per-agent loop, merged ==
unmerged) run in float64, where this bound is about 1e-14 and still catches any real error.
"""

import torch


def sum_tolerance(terms: int, magnitude: float = 1.0, dtype: torch.dtype = torch.float32) -> dict[str, float]:
    """`rtol` and `atol` for `torch.testing.assert_close` / `np.testing.assert_allclose` comparing two
    summation orders of sums of `terms` numbers of size up to `magnitude`, in `dtype`."""
    if terms < 1 or magnitude <= 0:
        raise ValueError(f"terms must be >= 1 and magnitude > 0, got {terms} and {magnitude}")
    eps = torch.finfo(dtype).eps
    return {"rtol": terms * eps, "atol": terms * magnitude * eps}
