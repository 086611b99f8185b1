"""DistributedDataParallel on CPU: two gloo processes train and their replicas stay identical."""

import json
import os
import socket

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from r2diff.model.synthetic import write_synthetic_dataset
from r2diff.model.train import TrainOptions, train

TINY = {"image_size": 32, "dims": [8, 16, 32, 64], "feature_dim": 16, "num_layers": 1, "num_heads": 2, "ff_dim": 32}


def _worker(rank, world, port, data, out, result_dir):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        opts = TrainOptions(data=data, out=out, iterations=5, batch_size=4, checkpoint_every=5, log_every=1,
                            diffusion_steps=50, seed=1, progress=False, model_overrides=TINY)
        result = train(opts)
        flat = torch.cat([p.detach().flatten() for p in result.model.parameters()])
        ema = torch.cat([p.detach().flatten() for p in result.ema.parameters()])
        torch.save({"params": flat, "ema": ema}, os.path.join(result_dir, f"rank{rank}.pt"))
    finally:
        dist.destroy_process_group()


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_gloo_replicas_stay_identical(tmp_path):
    data = write_synthetic_dataset(str(tmp_path / "syn.h5"), train=12, test=4, image_size=32, motion_length=8)
    mp.spawn(_worker, args=(2, _free_port(), data, str(tmp_path / "run"), str(tmp_path)), nprocs=2, join=True)
    r0, r1 = torch.load(tmp_path / "rank0.pt"), torch.load(tmp_path / "rank1.pt")
    assert torch.equal(r0["params"], r1["params"])
    assert torch.equal(r0["ema"], r1["ema"])
    # The replicas did train: the saved weights differ from the shared initialisation.
    ckpt = torch.load(tmp_path / "run" / "checkpoint.pt", map_location="cpu", weights_only=False)
    assert ckpt["iteration"] == 5
    torch.manual_seed(1)
    from r2diff.model.config import preset
    from r2diff.model.network import R2DiffNetwork

    init = torch.cat([p.flatten() for p in R2DiffNetwork(preset("cpu", motion_length=8, **{k: tuple(v) if isinstance(v, list) else v for k, v in TINY.items()})).parameters()])
    assert not torch.equal(init, r0["params"])
    assert json.loads((tmp_path / "run" / "run.json").read_text())["world_size"] == 2
