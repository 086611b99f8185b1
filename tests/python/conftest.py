"""Shared fixtures: diffusers' schedulers run in double precision, as references at 1e-12."""

import types

import pytest
import torch


class _Float64Torch(types.ModuleType):
    """torch as a diffusers scheduler module sees it, with float32 meaning float64: runs diffusers' own
    schedule code in double precision so that it can be compared at 1e-12."""

    def __init__(self):
        super().__init__("torch")
        self.float32 = torch.float64

    def __getattr__(self, name):
        return getattr(torch, name)


@pytest.fixture
def float64_diffusers(monkeypatch):
    """make(SchedulerClass, **config) -> a diffusers scheduler whose tables are float64."""
    import importlib

    def make(cls, **config):
        module = importlib.import_module(cls.__module__)
        monkeypatch.setattr(module, "torch", _Float64Torch())
        previous = torch.get_default_dtype()
        torch.set_default_dtype(torch.float64)  # the scalars diffusers creates without a dtype
        try:
            scheduler = cls(**config)
        finally:
            torch.set_default_dtype(previous)
        assert scheduler.betas.dtype == torch.float64 and scheduler.alphas_cumprod.dtype == torch.float64
        return scheduler

    return make
