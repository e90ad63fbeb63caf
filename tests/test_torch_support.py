"""The torch the source tree needs: version parsing, a clear error on an old release, the Adam fallback."""

from __future__ import annotations

import pytest
import torch

from sensorppo.ppo import optim
from sensorppo.ppo.optim import SeedAdam
from sensorppo.torch_support import MIN_TORCH, check_torch, torch_version


def test_versions_parse_with_local_tags():
    assert torch_version("2.11.0+cu130") == (2, 11)
    assert torch_version("2.13.0") == (2, 13)
    assert torch_version() >= MIN_TORCH


def test_an_old_torch_is_one_clear_error():
    with pytest.raises(ImportError, match=r"needs torch >= 2\.4, found 2\.3\.1"):
        check_torch("2.3.1")
    check_torch("2.4.0")
    check_torch("2.11.0+cu130")


def test_fused_adam_falls_back_to_foreach_when_the_private_kernel_is_missing(monkeypatch):
    monkeypatch.setattr(optim, "fused_adam_available", lambda: False)
    p = torch.nn.Parameter(torch.ones(2, 3))
    with pytest.warns(RuntimeWarning, match="foreach"):
        opt = SeedAdam([p], 2, lr=0.1, kernel="fused")
    assert opt.kernel == "foreach"
    p.grad = torch.ones(2, 3)
    opt.step()
    torch.testing.assert_close(p.detach(), torch.full((2, 3), 0.9))
