"""Test-suite set-up: pinned threads (two threads stall when another process holds a core,
and batched MKL solves can hang with two threads), seeded randomness, a ``--device`` option."""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)


def pytest_addoption(parser):
    parser.addoption("--device", default="cpu", help="torch device for device-aware tests (cpu, cuda)")


@pytest.fixture
def device(request) -> torch.device:
    dev = torch.device(request.config.getoption("--device"))
    if dev.type == "cuda" and not torch.cuda.is_available():
        pytest.skip("CUDA is not available")
    return dev


@pytest.fixture(autouse=True)
def _seed():
    from torchtrack.testing import seed_everything

    seed_everything(0)
    yield
