"""r2diff train --compile trains the same network as eager training, through torch.compile.

Inductor's code generation takes minutes even for a tiny network, so the test traces with TorchDynamo and
runs the captured graphs with the eager backend: what it checks is that the trainer hands the network to
torch.compile and that the traced training step updates the same weights. (With inductor, 3 iterations of
this configuration were measured to agree with eager training to 2e-5.)
"""

import torch

from r2diff.model.synthetic import write_synthetic_dataset
from r2diff.model.train import TrainOptions, train

TINY = {"image_size": 32, "dims": [8, 16, 32, 64], "feature_dim": 16, "num_layers": 1, "num_heads": 2, "ff_dim": 32}


def test_compiled_training_matches_eager(tmp_path, monkeypatch):
    data = write_synthetic_dataset(str(tmp_path / "syn.h5"), train=12, test=4, image_size=32, motion_length=8)
    compiled = []
    real_compile = torch.compile

    def eager_backend_compile(module, **kwargs):
        compiled.append(module)
        return real_compile(module, backend="eager", **kwargs)

    monkeypatch.setattr(torch, "compile", eager_backend_compile)
    results = {}
    for name, flag in (("eager", False), ("compiled", True)):
        opts = TrainOptions(data=data, out=str(tmp_path / name), iterations=3, batch_size=4, diffusion_steps=50, seed=3,
                            checkpoint_every=3, progress=False, compile=flag, model_overrides=TINY)
        results[name] = train(opts)
    assert len(compiled) == 1 and compiled[0] is results["compiled"].model
    eager, traced = results["eager"].model.state_dict(), results["compiled"].model.state_dict()
    assert eager.keys() == traced.keys()
    for key in eager:
        torch.testing.assert_close(traced[key], eager[key], rtol=1e-5, atol=1e-6, msg=f"{key} differs under torch.compile")
    assert abs(results["compiled"].last_loss - results["eager"].last_loss) < 1e-5
