"""Shared fixtures: diffusers' schedulers run in double precision, as references at 1e-12; a tiny model trained and
exported through the CLI."""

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


# A model of a few thousand weights on 32 px images: trains in seconds, enough to hold the engine to PyTorch.
TINY_MODEL = '{"image_size": 32, "dims": [8, 16, 32, 64], "feature_dim": 16, "num_layers": 1, "num_heads": 2, "ff_dim": 32}'


@pytest.fixture(scope="session")
def train_tiny_model():
    """train(data, root, *flags) -> the model file of `r2diff train` (3 iterations of TINY_MODEL, more flags
    appended) and `r2diff export` under ROOT."""
    from r2diff import cli

    def train(data, root, *flags):
        assert cli.main(["train", "--data", data, "--out", str(root / "run"), "--iterations", "3", "--batch-size", "4",
                         "--checkpoint-every", "3", "--diffusion-steps", "20", "--model-config", TINY_MODEL,
                         "--no-progress", *flags]) == 0
        model = str(root / "model.safetensors")
        assert cli.main(["export", str(root / "run"), "--data", data, "--out", model]) == 0
        return model

    return train
