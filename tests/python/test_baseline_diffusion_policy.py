"""The Diffusion-Policy-style baseline: its encoder, schedule, sampler, resume exactness, learning and CLI."""

import csv
import json
import math

import h5py
import numpy as np
import pytest
import torch
import torch.nn as nn

from r2diff.baselines import diffusion_policy as dp
from r2diff.errors import InputError
from r2diff.model.synthetic import write_synthetic_dataset

TINY = dict(image_size=32, encoder_width=8, down_dims=(32, 64), n_groups=8, step_embed_dim=32, diffusion_steps=20,
            batch_size=8, progress=False)


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = write_synthetic_dataset(str(tmp_path_factory.mktemp("data") / "syn.h5"), train=12, test=4, image_size=32,
                                   motion_length=16)
    # A fixed rotation: the helper's per-step rotation jitter, stretched to [-1, 1] by the normaliser, is
    # white noise that no model predicts, and would hide whether the loss falls.
    with h5py.File(path, "r+") as f:
        motion = f["train/motion"][...]
        motion[..., 3:9] = [1, 0, 0, 0, 1, 0]
        f["train/motion"][...] = motion
    return path


def _ckpt(run):
    return torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=False)


def test_resnet18_gn_has_resnet18_shape_and_no_batchnorm():
    net = dp.ResNet18GN(4, 64, dp.channels_per_group(16))
    out = net(torch.randn(2, 4, 64, 64))
    assert out.shape == (2, 512) and net.feature_dim == 512
    assert not any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in net.modules())
    # stem + 2 per basic block x 8 + 3 downsampling shortcuts
    assert sum(isinstance(m, nn.GroupNorm) for m in net.modules()) == 20
    # torchvision's resnet18 without its fc layer has 11,176,512 parameters; a 4th input channel adds 64 x 7 x 7.
    assert sum(p.numel() for p in net.parameters()) == 11_176_512 + 64 * 49


def test_unet_keeps_any_motion_length():
    unet = dp.ConditionalUnet1D(10, 8, (16, 32, 64), 5, 8, 16)
    for length in (13, 16, 100):
        assert unet(torch.randn(2, length, 10), torch.tensor([1, 7]), torch.randn(2, 8)).shape == (2, length, 10)


def _squaredcos_alpha_bars(steps):
    def f(t):
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = [min(1 - f(n / steps) / f((n - 1) / steps), 0.999) for n in range(1, steps + 1)]
    return np.cumprod(1 - np.array(betas))


def test_schedule_is_squaredcos_cap_v2():
    s = dp.noise_schedule(100)
    assert s.steps == 100 and s.alpha_bars[0] == 1.0
    np.testing.assert_allclose(s.alpha_bars[1:], _squaredcos_alpha_bars(100), rtol=1e-12, atol=1e-15)
    assert s.betas[-1] == pytest.approx(0.999)  # the cap is what keeps alpha_bar_N > 0


def test_sampler_with_an_oracle_noise_predictor_returns_the_motion():
    """DDPM from pure noise, with eps predicted exactly for one known x_0, ends at x_0: checks the
    coefficients and that sampling indexes the schedule as training does."""
    steps, length = 30, 12
    x0 = torch.linspace(-0.9, 0.9, length * 10).reshape(1, length, 10)
    s = dp.noise_schedule(steps)
    a, b = torch.tensor(s.sqrt_alpha_bars, dtype=torch.float32), torch.tensor(s.sqrt_one_minus_alpha_bars, dtype=torch.float32)

    class Oracle(nn.Module):
        def __init__(self):
            super().__init__()
            self.encoder = lambda image: torch.zeros(1, 1)
            self.unet = lambda x, n, feature: (x - a[n] * x0) / b[n]

    policy = dp.DiffusionPolicy(Oracle(), normaliser=None, motion_length=length, steps=steps, image_size=32)
    out = policy.predict(torch.zeros(1, 4, 8, 8), torch.Generator().manual_seed(0))
    torch.testing.assert_close(out.motion, x0[0], atol=1e-4, rtol=0)
    assert out.neighbours is None  # no retrieval: executed over the training split's median duration


def test_resumed_run_matches_uninterrupted(dataset, tmp_path):
    def opts(out, iterations, resume=False):
        return dp.DiffusionPolicyOptions(dataset, str(out), iterations=iterations, seed=3, checkpoint_every=1, resume=resume, **TINY)

    dp.train(opts(tmp_path / "split", 2))
    dp.train(opts(tmp_path / "split", 4, resume=True))
    dp.train(opts(tmp_path / "straight", 4))
    a, b = _ckpt(tmp_path / "split"), _ckpt(tmp_path / "straight")
    assert a["iteration"] == b["iteration"] == 4
    for part in ("model", "ema"):
        assert a[part].keys() == b[part].keys()
        for key in a[part]:
            assert torch.equal(a[part][key], b[part][key]), f"{part}.{key} differs after resume"
    assert not torch.equal(a["model"]["unet.final.1.weight"], a["ema"]["unet.final.1.weight"])
    with open(tmp_path / "split" / "train.csv", newline="") as f:
        assert [int(r["iteration"]) for r in csv.DictReader(f)] == [1, 2, 3, 4]

    # A finished run is kept: training it again (as the evaluation does after a restart) returns at once.
    before = (tmp_path / "split" / "checkpoint.pt").stat().st_mtime_ns
    result = dp.train(opts(tmp_path / "split", 4))
    assert result.iteration == 4 and (tmp_path / "split" / "checkpoint.pt").stat().st_mtime_ns == before

    with pytest.raises(ValueError, match="lr"):
        dp.train(dp.DiffusionPolicyOptions(dataset, str(tmp_path / "split"), iterations=6, seed=3, resume=True,
                                           **(TINY | {"lr": 1e-3})))
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        dp.train(opts(tmp_path / "none", 2, resume=True))


def test_training_lowers_the_loss_and_predictions_are_reproducible(dataset, tmp_path):
    run = tmp_path / "run"
    dp.train(dp.DiffusionPolicyOptions(dataset, str(run), iterations=150, lr=1e-3, checkpoint_every=150, **TINY))
    with open(run / "train.csv", newline="") as f:
        losses = [float(r["loss"]) for r in csv.DictReader(f)]
    assert len(losses) == 150
    first, last = np.mean(losses[:10]), np.mean(losses[-25:])
    assert first > 0.9  # an untrained net predicts no noise: MSE ~ 1
    assert last < 0.8 * first, f"loss fell only from {first:.3f} to {last:.3f}"

    info = json.loads((run / "baseline.json").read_text())
    assert info["kind"] == "dp" and info["motion_length"] == 16 and info["image_size"] == 32
    policy = dp.load(str(run))
    np.testing.assert_allclose(policy.normaliser.minimum, info["normaliser"]["minimum"])
    np.testing.assert_allclose(policy.schedule.alpha_bars[1:], _squaredcos_alpha_bars(20), rtol=1e-12, atol=1e-15)
    assert all(torch.equal(p, e) for p, e in zip(policy.net.state_dict().values(), _ckpt(run)["ema"].values()))
    image = torch.rand(1, 4, 32, 32)
    one = policy.predict(image, torch.Generator().manual_seed(5)).motion
    assert one.shape == (16, 10) and one.abs().max() <= 1.0
    assert torch.equal(one, policy.predict(image, torch.Generator().manual_seed(5)).motion)
    assert not torch.equal(one, policy.predict(image, torch.Generator().manual_seed(6)).motion)


def test_missing_dataset_names_the_path(tmp_path):
    with pytest.raises(InputError, match="nowhere.h5: no such dataset"):
        dp.train(dp.DiffusionPolicyOptions(str(tmp_path / "nowhere.h5"), str(tmp_path / "run"), **TINY))


def test_command_parses_every_option_with_help():
    from r2diff.cli import build_parser
    from r2diff.commands.baseline import options_from_args

    parser = build_parser("baseline")
    args = parser.parse_args(["baseline", "dp", "--data", "d.h5", "--out", "run", "--iterations", "7", "--lr", "3e-4",
                              "--threads", "1", "--max-minutes", "2.5", "--limit-episodes", "40", "--down-dims", "16", "32",
                              "--resume", "--no-progress"])
    opts = options_from_args(args)
    assert (opts.data, opts.out, opts.iterations, opts.lr, opts.threads) == ("d.h5", "run", 7, 3e-4, 1)
    assert (opts.max_minutes, opts.limit_episodes, opts.down_dims, opts.resume, opts.progress) == (2.5, 40, (16, 32), True, False)
    defaults = options_from_args(parser.parse_args(["baseline", "dp", "--data", "d.h5", "--out", "run"]))
    assert defaults == dp.DiffusionPolicyOptions("d.h5", "run")
    baseline = parser._subparsers._group_actions[0].choices["baseline"]
    sub = baseline._subparsers._group_actions[0].choices["dp"]
    assert all(action.help for action in sub._actions)
