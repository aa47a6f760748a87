"""Shared helpers for the test-suite: tolerances per dtype, seeding, float64 gradcheck."""

from __future__ import annotations

import random

import numpy as np
import torch

__all__ = ["TOLERANCES", "assert_close", "seed_everything", "gradcheck64"]

#: (rtol, atol) per dtype, as kornia's testing module keeps them.
TOLERANCES: dict[torch.dtype, tuple[float, float]] = {
    torch.float16: (1e-2, 1e-2),
    torch.float32: (1e-4, 1e-5),
    torch.float64: (1e-7, 1e-9),
}


def assert_close(actual: torch.Tensor, expected: torch.Tensor, *, rtol=None, atol=None) -> None:
    """``torch.testing.assert_close`` with the tolerance of ``actual``'s dtype."""
    r, a = TOLERANCES.get(actual.dtype, (1e-5, 1e-8))
    torch.testing.assert_close(
        actual, expected.to(actual), rtol=r if rtol is None else rtol, atol=a if atol is None else atol
    )


def seed_everything(seed: int = 0) -> torch.Generator:
    """Seed Python, NumPy and torch; return a torch generator seeded the same way."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    return torch.Generator().manual_seed(seed)


def gradcheck64(fn, inputs, **kwargs) -> bool:
    """``torch.autograd.gradcheck`` on float64 copies of ``inputs`` that require grad."""
    inputs = tuple(
        x.detach().to(torch.float64).requires_grad_(True) if torch.is_tensor(x) and x.is_floating_point() else x
        for x in inputs
    )
    return torch.autograd.gradcheck(fn, inputs, **kwargs)


def failing_worker(*args, **kwargs):
    """An evidence worker's task that always fails (``torchtrack.lookahead``'s tests: a worker process
    imports it by name, so it must live in the package)."""
    raise RuntimeError("the worker failed")
