"""Shared pieces of the filter's modules: dtype and shape checks, the autocast guard, Cholesky with jitter."""

from __future__ import annotations

import functools

import torch

from torchtrack.errors import TorchtrackError

_FLOATS = (torch.float32, torch.float64)


def _no_autocast(fn):
    """Run ``fn`` with autocast disabled on the device of its first tensor argument."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        dev = next((a.device.type for a in (*args, *kwargs.values()) if torch.is_tensor(a)), "cpu")
        if dev not in ("cpu", "cuda"):
            return fn(*args, **kwargs)
        with torch.autocast(device_type=dev, enabled=False):
            return fn(*args, **kwargs)

    return wrapper


def _check_float(name: str, x: torch.Tensor) -> None:
    if not torch.is_tensor(x):
        raise TypeError(f"{name} must be a tensor, got {type(x).__name__}")
    if x.dtype not in _FLOATS:
        raise TypeError(f"{name} must be float32 or float64 (filter algebra), got {x.dtype}")


def _sym(P: torch.Tensor) -> torch.Tensor:
    return 0.5 * (P + P.transpose(-1, -2))


def _eye_like(P: torch.Tensor) -> torch.Tensor:
    return torch.eye(P.shape[-1], dtype=P.dtype, device=P.device)


def _cholesky(A: torch.Tensor, what: str, retries: int = 6) -> torch.Tensor:
    """Lower Cholesky factor of SPD ``A: (*, n, n)``, retrying failed items with growing diagonal jitter.

    The jitter starts at ``eps * mean(diag)`` and grows tenfold per retry; only the items whose
    factorisation failed are perturbed. Raises :class:`TorchtrackError` if ``A`` stays indefinite.
    """
    L, info = torch.linalg.cholesky_ex(A)
    bad = info > 0
    if not bool(bad.any()):
        return L
    eps = torch.finfo(A.dtype).eps
    scale = A.diagonal(dim1=-2, dim2=-1).abs().mean(-1).clamp_min(torch.finfo(A.dtype).tiny)
    eye = _eye_like(A)
    for k in range(retries):
        jitter = (eps * 10.0**k * scale)[..., None, None] * eye
        L2, info2 = torch.linalg.cholesky_ex(A + jitter)
        L = torch.where(bad[..., None, None], L2, L)
        bad = bad & (info2 > 0)
        if not bool(bad.any()):
            return L
    raise TorchtrackError(None, f"{what} is not positive definite (items {bad.nonzero().flatten().tolist()})")


def _as_tensor(x, dtype, device) -> torch.Tensor:
    if torch.is_tensor(x):
        return x.to(dtype=dtype, device=device)
    return torch.tensor(x, dtype=dtype, device=device)


def _state_dims(u: torch.Tensor, P: torch.Tensor) -> tuple[int, int]:
    _check_float("u", u)
    _check_float("P", P)
    if u.ndim != 2 or u.shape[-1] % 2:
        raise ValueError(f"u must be (B, 2D), got {tuple(u.shape)}")
    B, N = u.shape
    if P.shape != (B, N, N):
        raise ValueError(f"P must be (B, {N}, {N}) to match u {tuple(u.shape)}, got {tuple(P.shape)}")
    if P.dtype != u.dtype or P.device != u.device:
        raise TypeError(
            f"u and P must share dtype and device, got {u.dtype}/{u.device} and {P.dtype}/{P.device}"
        )
    return B, N
