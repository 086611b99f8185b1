"""The VINN baseline: BYOL training resumes exactly and learns, and the kNN rule is softmax(-d) over the k nearest."""

import csv
import json

import numpy as np
import pytest
import torch

from r2diff.baselines import load as load_baseline
from r2diff.baselines import vinn
from r2diff.baselines.fit import LOG_CSV
from r2diff.errors import InputError
from r2diff.model.data import read_split
from r2diff.model.synthetic import write_synthetic_dataset

torch.set_num_threads(1)
SIZE = 32


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_synthetic_dataset(str(tmp_path_factory.mktemp("data") / "syn.h5"), train=12, test=4, image_size=SIZE,
                                   motion_length=8)


def _opts(data, out, iterations, **kw):
    return vinn.VinnOptions(data=data, out=str(out), iterations=iterations, batch_size=4, seed=3, k=3,
                            image_size=SIZE, progress=False, threads=1, **kw)


def test_resumed_run_matches_uninterrupted(dataset, tmp_path):
    vinn.train(_opts(dataset, tmp_path / "split", 2))
    vinn.train(_opts(dataset, tmp_path / "split", 4, resume=True))
    vinn.train(_opts(dataset, tmp_path / "straight", 4))
    a, b = (torch.load(tmp_path / run / vinn.CHECKPOINT, weights_only=False) for run in ("split", "straight"))
    assert a["iteration"] == b["iteration"] == 4
    for part in ("online", "target"):
        assert a[part].keys() == b[part].keys()
        for key in a[part]:
            assert torch.equal(a[part][key], b[part][key]), f"{part}.{key} differs after resume"
    ia, ib = (torch.load(tmp_path / run / vinn.INDEX, weights_only=True) for run in ("split", "straight"))
    assert ia["iteration"] == 4 and torch.equal(ia["features"], ib["features"])
    with open(tmp_path / "split" / LOG_CSV, newline="") as f:
        assert [int(r["iteration"]) for r in csv.DictReader(f)] == [1, 2, 3, 4]

    # A finished run called again only rebuilds a missing index, from the same weights.
    (tmp_path / "split" / vinn.INDEX).unlink()
    result = vinn.train(_opts(dataset, tmp_path / "split", 4, resume=True))
    assert result.iteration == 4
    assert torch.equal(torch.load(tmp_path / "split" / vinn.INDEX, weights_only=True)["features"], ia["features"])

    info = json.loads((tmp_path / "split" / "baseline.json").read_text())
    assert info["kind"] == "vinn" and info["k"] == 3 and info["image_size"] == SIZE and info["motion_length"] == 8


def test_resume_checks_the_checkpoint(dataset, tmp_path):
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        vinn.train(_opts(dataset, tmp_path / "none", 2, resume=True))
    vinn.train(_opts(dataset, tmp_path / "run", 1))
    with pytest.raises(ValueError, match="lr"):
        vinn.train(vinn.VinnOptions(**{**vars(_opts(dataset, tmp_path / "run", 2, resume=True)), "lr": 1e-3}))


def test_knn_rule_matches_hand_computed_weights():
    features = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0], [3.0, 4.0], [0.5, 0.5]])
    motions = torch.arange(5 * 2 * 3, dtype=torch.float32).reshape(5, 2, 3)
    query = torch.tensor([0.2, 0.1])
    d = np.sqrt(((features.numpy() - query.numpy()) ** 2).sum(axis=1))
    order = np.argsort(d)[:3]  # rows 0, 4, 1
    w = np.exp(-d[order]) / np.exp(-d[order]).sum()
    expected = (w[:, None, None] * motions.numpy()[order]).sum(axis=0)

    idx, dist, weights = vinn.nearest(features, query, 3)
    assert idx.tolist() == [0, 4, 1]
    np.testing.assert_allclose(dist.numpy(), d[order], rtol=1e-6)
    np.testing.assert_allclose(weights.numpy(), w, rtol=1e-6)
    np.testing.assert_allclose(vinn.knn_motion(features, motions, query, 3)[0].numpy(), expected, rtol=1e-6)
    with pytest.raises(ValueError, match="k = 6"):
        vinn.nearest(features, query, 6)


def test_trained_policy_retrieves_a_training_image_first(dataset, tmp_path):
    vinn.train(_opts(dataset, tmp_path / "run", 3))
    policy = load_baseline(str(tmp_path / "run"))  # through the package's kind dispatch
    assert isinstance(policy, vinn.VinnPolicy) and policy.k == 3
    train = read_split(dataset, "train", SIZE)
    motions = torch.from_numpy(policy.normaliser.normalise(train.motions)).float()
    # At 32 px two synthetic goals can fall on the same pixels; query images that have no twin.
    same = (train.images[:, None] == train.images[None]).flatten(2).all(-1)
    unique = [i for i in range(len(same)) if same[i].sum() == 1]
    assert len(unique) >= 2
    for i in unique[:2]:
        idx, dist = policy.neighbours(train.images[i : i + 1])
        assert idx[0] == i and dist[0] < 1e-4 and dist[1] > 10 * dist[0] + 1e-4
        prediction = policy.predict(train.images[i : i + 1], torch.Generator())
        pred = prediction.motion
        assert pred.shape == (8, 10) and prediction.neighbours == [int(j) for j in idx]
        # Distance ~0 against ~O(1) to the next: softmax(-d) puts the largest weight on the image's own motion.
        assert (pred - motions[i]).abs().mean() < (pred - motions[idx[1]]).abs().mean()
    with pytest.raises(ValueError, match="image must be"):
        policy.predict(train.images[:2], None)


def test_byol_loss_decreases(dataset, tmp_path):
    vinn.train(_opts(dataset, tmp_path / "run", 30))
    with open(tmp_path / "run" / LOG_CSV, newline="") as f:
        loss = [float(r["loss"]) for r in csv.DictReader(f)]
    assert len(loss) == 30 and np.isfinite(loss).all()
    assert np.mean(loss[-5:]) < 0.7 * np.mean(loss[:5]), loss


def test_command_parses_every_option():
    from r2diff.cli import build_parser
    from r2diff.commands.baseline import options_from_args

    parser = build_parser("baseline")
    args = parser.parse_args(["baseline", "vinn", "--data", "d.h5", "--out", "run", "--iterations", "7", "--k", "9",
                              "--resume", "--threads", "1", "--max-minutes", "2.5", "--limit-episodes", "40", "--no-progress"])
    opts = options_from_args(args)
    assert isinstance(opts, vinn.VinnOptions)
    assert (opts.data, opts.out, opts.iterations, opts.k, opts.resume, opts.threads, opts.max_minutes,
            opts.limit_episodes, opts.progress) == ("d.h5", "run", 7, 9, True, 1, 2.5, 40, False)
    assert opts.batch_size == 64 and opts.lr == 3e-4 and opts.image_size == 64
    baseline = parser._subparsers._group_actions[0].choices["baseline"]
    help_text = baseline._subparsers._group_actions[0].choices["vinn"].format_help()
    assert "--limit-episodes" in help_text and "softmax" in help_text


def test_bad_inputs_are_clear_errors(dataset, tmp_path):
    with pytest.raises(InputError, match="nope.h5: no such dataset"):
        vinn.train(_opts(str(tmp_path / "nope.h5"), tmp_path / "run", 1))
    with pytest.raises(ValueError, match="k = 13 .* 12 training episodes"):
        vinn.train(vinn.VinnOptions(**{**vars(_opts(dataset, tmp_path / "run", 1)), "k": 13}))
    with pytest.raises(FileNotFoundError, match="no baseline.json"):
        load_baseline(str(tmp_path / "empty"))
