"""WarmupCosineLR: warm-up, cosine, and a trainer-derived end that survives a resume."""

import numpy as np
import pytest
import torch

from topogpt.lightning.schedule import WarmupCosineLR


def test_warmup_cosine_schedule():
    opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    s = WarmupCosineLR(opt, warmup_steps=10, max_steps=110, min_lr_ratio=0.1)
    f = np.array([s.factor(i) for i in range(120)])
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0)
    assert np.all(np.diff(f[:10]) > 0) and np.all(np.diff(f[10:111]) < 0)
    assert f[60] == pytest.approx(0.55) and f[110:] == pytest.approx(0.1)
    assert WarmupCosineLR(opt, warmup_steps=2).factor(1000) == 1.0  # no max_steps yet: constant
    # a trainer-derived end survives loading an older state (resume into a longer run)
    old = WarmupCosineLR(opt, warmup_steps=2)
    old.set_max_steps_from_trainer(50)
    new = WarmupCosineLR(opt, warmup_steps=2)
    new.set_max_steps_from_trainer(80)
    new.load_state_dict(old.state_dict())
    assert new.max_steps == 80
    fixed = WarmupCosineLR(opt, warmup_steps=2, max_steps=10)
    fixed.load_state_dict(old.state_dict())
    assert fixed.max_steps == 50  # an explicit schedule is restored as saved
