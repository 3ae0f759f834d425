import os

import numpy as np
import pytest

os.environ.setdefault("WANDB_MODE", "offline")


@pytest.fixture(autouse=True)
def seed():
    """Deterministic numpy / torch RNGs for every test."""
    np.random.seed(0)
    try:
        import torch

        torch.manual_seed(0)
        dtype = torch.get_default_dtype()
        yield 0
        torch.set_default_dtype(dtype)
    except ImportError:  # pragma: no cover
        yield 0
