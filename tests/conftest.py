"""Shared test set-up: hypothesis profiles and one thread for torch (stable timings on small machines)."""

import os

import pytest
import torch
from hypothesis import HealthCheck, settings

torch.set_num_threads(1)

settings.register_profile("ci", max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("dev", max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture
def count_calls(monkeypatch):
    """``count_calls(owner, name)``: a list that grows by one at each call of ``owner.name``, still the real one."""

    def install(owner, name):
        calls, real = [], getattr(owner, name)

        def counted(*args, **kwargs):
            calls.append(1)
            return real(*args, **kwargs)

        monkeypatch.setattr(owner, name, counted)
        return calls

    return install


@pytest.fixture(scope="session")
def fused_cpu_adamw() -> bool:
    """Whether this PyTorch has AdamW's fused kernel for CPU parameters (from 2.4; it checks in the constructor)."""
    try:
        torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], fused=True)
    except RuntimeError:
        return False
    return True


@pytest.fixture
def fresh_dynamo():
    """Empty Dynamo caches: every compile test compiles new blocks, and ``FoPASM.forward``'s entries (one per
    block, layout, ``requires_grad`` and path) would otherwise add up across the tests in one process toward
    Dynamo's recompile limit (8), which ``fullgraph=True`` turns into a failure."""
    torch._dynamo.reset()
