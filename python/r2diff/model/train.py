"""Training the R2-Diff denoiser under a tuned, linear or cosine DDPM schedule, for the config's prediction type.

The authors' defaults (Adam, lr 1e-4, batch 64, StepLR every 5000 iterations by 0.99, L1 loss summed over
the state groups), an EMA of the weights for export, atomic checkpoints that resume to the same weights as
an uninterrupted run, CSV and TensorBoard logs, and DistributedDataParallel under torchrun (one process per
GPU, or gloo processes on CPU).
"""

from __future__ import annotations

import copy
import csv
import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from r2diff.model import data as data_io
from r2diff.model.config import HEAD_GROUPS, RGB_CHANNELS, ModelConfig, preset
from r2diff.model.motion_basis import SPECTRUM_FLOOR, neighbour_spectrum
from r2diff.model.network import R2DiffNetwork
from r2diff.model.scheduler import Scheduler
from r2diff.model.ste import grid_transform
from r2diff.model.train_log import LOG_CSV, append_csv, deadline_after, logged_seconds, truncate_csv
from r2diff import schedule as sched

CHECKPOINT = "checkpoint.pt"
CSV_FIELDS = ["iteration", "loss", "val_loss", "lr", "samples_per_s", "elapsed_s"]


@dataclass
class TrainOptions:
    data: str
    out: str
    preset: str = "cpu"
    schedule: str = "tuned"  # tuned | linear | cosine
    iterations: int = 50000
    batch_size: int = 64
    lr: float = 1e-4
    lr_schedule: str = "step"  # step (the authors' StepLR) | cosine (annealed to 0 over `iterations`)
    lr_step: int = 5000
    lr_gamma: float = 0.99
    loss: str = "l1"  # l1 (authors' code) | l2 (paper)
    # Min-SNR-gamma loss weighting over steps (Scheduler.loss_weights); None: every step weighs 1 (the paper).
    snr_gamma: float | None = None
    ema_decay: float = 0.999
    seed: int = 0
    diffusion_steps: int = sched.DEFAULT_STEPS
    rank: int = 1
    # flat: the same noise in every term of the motion basis; neighbours: each term's noise scaled as the
    # nearest-neighbour differences the schedule is tuned on spread over the terms (model/motion_basis.py).
    noise_spectrum: str = "flat"
    # Smallest scale of the neighbours spectrum: the fast terms keep at least this share of the noise.
    spectrum_floor: float = SPECTRUM_FLOOR
    formula: str = "paper"
    statistic: str = "max"
    sigma: float = sched.DEFAULT_SIGMA
    w_rot: float = sched.DEFAULT_W_ROT
    w_grasp: float = sched.DEFAULT_W_GRASP
    beta0: float = sched.DEFAULT_BETA0
    lower_beta0: bool = False
    checkpoint_every: int = 500
    log_every: int = 10
    max_minutes: float | None = None
    limit_episodes: int | None = None
    # Train episodes after the first `limit_episodes` held out for choosing recipes (r2diff denoise-check
    # --split validation) and for the logged validation loss; 0 logs the loss on the first test motions.
    val_episodes: int = 0
    resume: bool = False
    # The network under torch.compile: 1.2x (1 thread) to 1.5x (2 threads) the samples/s of the cpu preset
    # here (docs/training), after a compilation of minutes at the first iteration.
    compile: bool = False
    progress: bool = True
    model_overrides: dict = field(default_factory=dict)


def make_schedule(opts: TrainOptions, normalised_motions: np.ndarray
                  ) -> tuple[sched.Schedule, dict, sched.NeighbourStats | None]:
    """The DDPM schedule of the run, a JSON-able description of how it was made and, for a tuned schedule,
    the nearest neighbours it was tuned on."""
    stats = None
    if opts.schedule == "tuned":
        result = sched.tune(normalised_motions, rank=opts.rank, w_rot=opts.w_rot, w_grasp=opts.w_grasp,
                            formula=opts.formula, statistic=opts.statistic, sigma=opts.sigma,
                            steps=opts.diffusion_steps, beta0=opts.beta0, lower_beta0=opts.lower_beta0)
        s, stats = result.schedule, result.stats
        info = {"kind": "tuned", "rank": opts.rank, "formula": opts.formula, "statistic": opts.statistic,
                "sigma": opts.sigma, "w_rot": opts.w_rot, "w_grasp": opts.w_grasp, "distance": result.distance,
                "beta0": s.beta0, "gamma": s.gamma, "beta0_requested": s.beta0_requested,
                "target_alpha_bar": s.target_alpha_bar}
        if s.beta0_lowered:
            print(f"schedule: beta_0 lowered from {s.beta0_requested:g} to {s.beta0:g} to reach alpha_bar_N = {s.target_alpha_bar:.6g}")
    elif opts.schedule == "linear":
        s, info = sched.linear_schedule(opts.diffusion_steps), {"kind": "linear", "beta_start": 1e-4, "beta_end": 0.02}
    elif opts.schedule == "cosine":
        s, info = sched.cosine_schedule(opts.diffusion_steps), {"kind": "cosine", "max_beta": 0.999}
    else:
        raise ValueError(f"unknown schedule {opts.schedule!r}; use tuned, linear or cosine")
    info.update(steps=s.steps, alpha_bar_N=s.alpha_bar_N)
    return s, info, stats


def make_noise_spectrum(opts: TrainOptions, normalised_motions: np.ndarray, terms: int,
                        stats: sched.NeighbourStats | None = None) -> tuple[float, ...]:
    """The config's noise_spectrum for opts.noise_spectrum "neighbours": the spectrum of each motion's difference
    to its neighbour of rank opts.rank (the schedule tuning's neighbours and weights; `stats`, when the tuning
    already found them), floored at opts.spectrum_floor."""
    if opts.noise_spectrum != "neighbours":
        raise ValueError(f"unknown noise spectrum {opts.noise_spectrum!r}; use flat or neighbours")
    if not terms:
        raise ValueError("--noise-spectrum neighbours scales the terms of the motion basis: it needs --motion-basis K > 0")
    if not 0 < opts.spectrum_floor <= 1:
        raise ValueError(f"--spectrum-floor must lie in (0, 1], got {opts.spectrum_floor}")
    if stats is None:
        stats = sched.nearest_neighbours(normalised_motions, opts.rank, opts.w_rot, opts.w_grasp)
    weights = sched.dimension_weights(opts.w_rot, opts.w_grasp)
    scales = neighbour_spectrum(normalised_motions, stats.neighbour, terms, weights, opts.spectrum_floor)
    return tuple(float(s) for s in scales)


def make_lr_scheduler(optimizer: torch.optim.Optimizer, opts: TrainOptions) -> torch.optim.lr_scheduler.LRScheduler:
    if opts.lr_schedule == "step":
        return torch.optim.lr_scheduler.StepLR(optimizer, step_size=opts.lr_step, gamma=opts.lr_gamma)
    if opts.lr_schedule == "cosine":
        # A fixed budget annealed to zero: the run ends at the plateau its iteration count can reach.
        return torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=opts.iterations, eta_min=0.0)
    raise ValueError(f"unknown lr schedule {opts.lr_schedule!r}; use step or cosine")


def check_lr_schedule_resumable(saved: dict, opts: TrainOptions, ckpt_path) -> None:
    """A resumed run continues the checkpoint's learning-rate curve or refuses: a cosine curve is shaped by the
    iteration count, so extending such a run would silently restart the decay from a different curve."""
    kind = saved.get("lr_schedule", "step")
    if kind != opts.lr_schedule:
        raise ValueError(f"--resume: the checkpoint was trained with --lr-schedule {kind}, this run asks for {opts.lr_schedule} ({ckpt_path})")
    if kind == "cosine" and saved["iterations"] != opts.iterations:
        raise ValueError(f"--resume: a cosine learning-rate schedule spans the run's --iterations ({saved['iterations']} in the "
                         f"checkpoint, {opts.iterations} now); train a new run to change the budget ({ckpt_path})")


def noise_loss(pred: torch.Tensor, target: torch.Tensor, kind: str, weights: torch.Tensor | None = None) -> torch.Tensor:
    """l1: sum over the state groups (uv, z, rotation, grasp) of each group's mean |error| (the authors');
    l2: mean squared error over all values (the paper's ||eps - eps_theta||^2). weights: one per motion
    (min-SNR), multiplying its share of the mean; None weighs every motion 1."""
    if kind == "l1":
        per_motion = sum((pred[..., a:b] - target[..., a:b]).abs().mean(dim=(1, 2)) for _, a, b in HEAD_GROUPS)
    elif kind == "l2":
        per_motion = ((pred - target) ** 2).mean(dim=(1, 2))
    else:
        raise ValueError(f"unknown loss {kind!r}; use l1 or l2")
    return per_motion.mean() if weights is None else (weights * per_motion).mean()


def optimisation_step(net: torch.nn.Module, scheduler: Scheduler, optimizer: torch.optim.Optimizer, images: torch.Tensor,
                      x0: torch.Tensor, eps: torch.Tensor, steps: torch.Tensor, loss: str = "l1",
                      snr_gamma: float | None = None) -> torch.Tensor:
    """One update of the denoiser: noise x0 with eps to the steps, predict, take the loss against the
    scheduler's target and an optimiser step. Returns the loss."""
    xn = scheduler.add_noise(x0, eps, steps)
    pred = net(images, xn, steps)
    value = noise_loss(pred, scheduler.target(x0, eps, steps), loss, scheduler.loss_weights(steps, snr_gamma))
    optimizer.zero_grad(set_to_none=True)
    value.backward()
    optimizer.step()
    return value


@torch.no_grad()
def ema_update(ema: torch.nn.Module, model: torch.nn.Module, decay: float, iteration: int) -> None:
    # Warm-up (1 + i) / (10 + i) keeps early EMA weights from lagging at their random initialisation.
    d = min(decay, (1.0 + iteration) / (10.0 + iteration))
    for e, p in zip(ema.parameters(), model.parameters()):
        e.mul_(d).add_(p.detach(), alpha=1.0 - d)
    for e, b in zip(ema.buffers(), model.buffers()):
        e.copy_(b)


class BatchOrder:
    """Epochs of shuffled episode indices from a generator shared by all ranks; each rank takes its slice."""

    def __init__(self, count: int, batch: int, seed: int) -> None:
        if batch > count:
            raise ValueError(f"batch size {batch} exceeds the {count} training episodes")
        self.count, self.batch = count, batch
        self.gen = torch.Generator().manual_seed(seed)
        self.perm = torch.randperm(count, generator=self.gen)
        self.pos = 0

    def next(self) -> torch.Tensor:
        if self.pos + self.batch > self.count:
            self.perm = torch.randperm(self.count, generator=self.gen)
            self.pos = 0
        idx = self.perm[self.pos : self.pos + self.batch]
        self.pos += self.batch
        return idx

    def state(self) -> dict:
        return {"gen": self.gen.get_state(), "perm": self.perm.clone(), "pos": self.pos}

    def load(self, state: dict) -> None:
        self.gen.set_state(state["gen"])
        self.perm, self.pos = state["perm"].clone(), state["pos"]


def atomic_save(obj, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _dist_info() -> tuple[int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


@dataclass
class TrainResult:
    model: R2DiffNetwork
    ema: R2DiffNetwork
    iteration: int
    last_loss: float
    samples_per_s: float
    wall_s: float


def train(opts: TrainOptions) -> TrainResult:
    rank, world = _dist_info()
    out = Path(opts.out)
    if opts.batch_size % world:
        raise ValueError(f"batch size {opts.batch_size} is not divisible by the {world} processes")
    device = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if torch.cuda.is_available() else "cpu")

    info = data_io.read_info(opts.data)
    base = preset(opts.preset, motion_length=info.motion_length, **opts.model_overrides)
    cfg: ModelConfig = base
    train_count = data_io.training_episodes(opts.data, opts.limit_episodes, opts.val_episodes)
    train_split = data_io.read_split(opts.data, "train", cfg.image_size, train_count)
    if train_split.images.shape[1] == RGB_CHANNELS and cfg.in_channels != RGB_CHANNELS:
        if rank == 0:
            print(f"{opts.data} holds no depth: training an RGB-only model")
        cfg = cfg.replace(in_channels=RGB_CHANNELS)
    if cfg.in_channels != RGB_CHANNELS and "depth_clip" not in opts.model_overrides:
        cfg = cfg.replace(depth_clip=data_io.workspace_depth(train_split.motions))
    normaliser = data_io.normaliser_for(train_split.motions)
    normalised_motions = normaliser.normalise(train_split.motions)
    motions = torch.from_numpy(normalised_motions).to(torch.float32)
    if opts.val_episodes:
        val_split = data_io.read_validation(opts.data, cfg.image_size, len(train_split.motions), opts.val_episodes)
        if len(val_split.motions) < opts.val_episodes:
            raise ValueError(f"{opts.data}: --val-episodes {opts.val_episodes} after the {len(train_split.motions)} training "
                             f"episodes, but the train split holds only {len(val_split.motions)} more")
    else:
        val_split = data_io.read_split(opts.data, "test", cfg.image_size, 64)
    val_motions = torch.from_numpy(normaliser.normalise(val_split.motions)).to(torch.float32)
    schedule, schedule_info, neighbours = make_schedule(opts, normalised_motions)
    if opts.noise_spectrum != "flat":  # flat keeps the config's own (the preset's or --model's)
        cfg = cfg.replace(noise_spectrum=make_noise_spectrum(opts, normalised_motions, cfg.motion_basis, neighbours))
    scheduler = Scheduler(schedule, cfg.prediction_type)

    torch.manual_seed(opts.seed)  # the same initial weights on every rank
    model = R2DiffNetwork(cfg).use_scheduler(scheduler)
    scale, offset = grid_transform(normaliser.minimum[:2], normaliser.maximum[:2], info.stored_image_size, cfg.image_size)
    model.set_grid_transform(scale, offset)
    if cfg.center_image:
        model.set_image_mean(train_split.images)
    model.to(device)
    ema = copy.deepcopy(model).eval().requires_grad_(False)
    optimizer = torch.optim.Adam(model.parameters(), lr=opts.lr)
    lr_sched = make_lr_scheduler(optimizer, opts)
    order = BatchOrder(len(motions), opts.batch_size, opts.seed)
    noise_gen = torch.Generator().manual_seed(opts.seed * 1009 + 1 + rank)
    torch.manual_seed(opts.seed * 1009 + 7 + rank)  # drop-path draws
    iteration = 0
    earlier_s = 0.0  # logged seconds of a resumed run's earlier segments

    ckpt_path = out / CHECKPOINT
    if opts.resume:
        if not ckpt_path.exists():
            raise FileNotFoundError(f"--resume: no checkpoint at {ckpt_path}")
        ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        if "optimizer" not in ckpt:
            raise ValueError(f"--resume: {ckpt_path} holds an imported network (r2diff import-checkpoint), not a training state")
        if ModelConfig.from_dict(ckpt["config"]).to_dict() != cfg.to_dict():  # fields added since read as their defaults
            raise ValueError(f"--resume: the checkpoint's model config differs from this run's ({ckpt_path})")
        check_lr_schedule_resumable(ckpt["options"], opts, ckpt_path)
        model.load_state_dict(ckpt["model"])
        ema.load_state_dict(ckpt["ema"])
        optimizer.load_state_dict(ckpt["optimizer"])
        lr_sched.load_state_dict(ckpt["lr_scheduler"])
        order.load(ckpt["order"])
        noise_gen.set_state(ckpt["noise_gen"][rank])
        torch.set_rng_state(ckpt["torch_rng"][rank])
        iteration = ckpt["iteration"]
        if rank == 0:  # the cap is rank 0's: the ranks stop together when any one's deadline passes
            earlier_s = logged_seconds(truncate_csv(out / LOG_CSV, iteration, CSV_FIELDS))

    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    if opts.compile:
        net = torch.compile(net)  # the compiled module shares model's parameters: checkpoints and the EMA are unchanged

    writer = None
    if rank == 0:  # made only now, so that a run refused above (bad data, batch, resume, schedule) leaves nothing behind
        out.mkdir(parents=True, exist_ok=True)
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out / "tensorboard"), purge_step=iteration + 1)
        (out / "run.json").write_text(json.dumps({
            "options": asdict(opts), "config": cfg.to_dict(), "schedule": schedule_info, "world_size": world,
            "dataset": {"path": info.path, "task": info.task, "train_episodes": len(motions), "val_episodes": opts.val_episodes,
                        "stored_image_size": info.stored_image_size, "motion_length": info.motion_length},
        }, indent=2, default=str))

    def checkpoint(it: int) -> None:
        states = [None] * world
        rng = [None] * world
        if world > 1:
            dist.all_gather_object(states, noise_gen.get_state())
            dist.all_gather_object(rng, torch.get_rng_state())
        else:
            states, rng = [noise_gen.get_state()], [torch.get_rng_state()]
        if rank == 0:
            atomic_save({
                "iteration": it, "config": cfg.to_dict(), "model": model.state_dict(), "ema": ema.state_dict(),
                "optimizer": optimizer.state_dict(), "lr_scheduler": lr_sched.state_dict(), "order": order.state(),
                "noise_gen": states, "torch_rng": rng, "schedule": schedule_info,
                "betas": torch.from_numpy(schedule.betas), "normaliser_min": torch.from_numpy(normaliser.minimum),
                "normaliser_max": torch.from_numpy(normaliser.maximum), "options": asdict(opts),
            }, ckpt_path)

    val_gen = torch.Generator().manual_seed(12345)
    val_steps = torch.randint(1, schedule.steps + 1, (len(val_motions),), generator=val_gen)
    val_motions, val_eps = model.project(val_motions), model.project(model.shape_noise(torch.randn(val_motions.shape, generator=val_gen)))

    @torch.no_grad()
    def val_loss() -> float:
        x = scheduler.add_noise(val_motions, val_eps, val_steps)
        pred = torch.cat([ema(val_split.images[i : i + 32].to(device), x[i : i + 32].to(device), val_steps[i : i + 32].to(device)).cpu()
                          for i in range(0, len(x), 32)])
        return float(noise_loss(pred, scheduler.target(val_motions, val_eps, val_steps), opts.loss,
                                scheduler.loss_weights(val_steps, opts.snr_gamma)))

    per_rank = opts.batch_size // world
    start_time = time.perf_counter()
    deadline = deadline_after(start_time, opts.max_minutes, earlier_s)
    rows: list[dict] = []
    window_t, window_n = time.perf_counter(), 0
    samples_per_s = float("nan")
    last_loss = float("nan")
    bar = tqdm(total=opts.iterations, initial=iteration, desc="train", unit="it", disable=not (opts.progress and rank == 0), dynamic_ncols=True)
    model.train()
    while iteration < opts.iterations:
        idx = order.next()[rank * per_rank : (rank + 1) * per_rank]
        # With a motion basis, the motion and its noise are projected onto it: diffusion within its span (the noise
        # scaled per term by the noise spectrum, when the config has one).
        x0 = model.project(motions[idx])
        steps = torch.randint(1, schedule.steps + 1, (per_rank,), generator=noise_gen)
        eps = model.project(model.shape_noise(torch.randn(x0.shape, generator=noise_gen)))
        x0, eps, steps = x0.to(device), eps.to(device), steps.to(device)
        loss = optimisation_step(net, scheduler, optimizer, train_split.images[idx].to(device), x0, eps, steps, opts.loss,
                                 opts.snr_gamma)
        lr_sched.step()
        ema_update(ema, model, opts.ema_decay, iteration)
        iteration += 1
        window_n += opts.batch_size
        last_loss = float(loss.detach())
        if world > 1:
            t = torch.tensor([last_loss], dtype=torch.float64)
            dist.all_reduce(t)
            last_loss = float(t) / world
        bar.update(1)
        stop = deadline is not None and time.perf_counter() > deadline
        if world > 1:
            flag = torch.tensor([1 if stop else 0])
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            stop = bool(flag.item())
        is_ckpt = iteration % opts.checkpoint_every == 0 or iteration == opts.iterations or stop
        if iteration % opts.log_every == 0 or is_ckpt:
            now = time.perf_counter()
            samples_per_s = window_n / max(now - window_t, 1e-9)
            window_t, window_n = now, 0
            row = {"iteration": iteration, "loss": f"{last_loss:.6g}", "val_loss": "", "lr": f"{optimizer.param_groups[0]['lr']:.6g}",
                   "samples_per_s": f"{samples_per_s:.2f}", "elapsed_s": f"{now - start_time:.1f}"}
            if is_ckpt and rank == 0:
                v = val_loss()
                row["val_loss"] = f"{v:.6g}"
                writer.add_scalar("val/loss", v, iteration)
            if rank == 0:
                writer.add_scalar("train/loss", last_loss, iteration)
                writer.add_scalar("train/lr", optimizer.param_groups[0]["lr"], iteration)
                writer.add_scalar("train/samples_per_s", samples_per_s, iteration)
                rows.append(row)
            bar.set_postfix(loss=f"{last_loss:.4f}", samples_s=f"{samples_per_s:.1f}")
        if is_ckpt:
            if rank == 0:
                append_csv(out / LOG_CSV, rows, CSV_FIELDS)
                rows = []
            checkpoint(iteration)
        if stop:
            break
    bar.close()
    if writer is not None:
        writer.close()
    wall = time.perf_counter() - start_time
    return TrainResult(model, ema, iteration, last_loss, samples_per_s, wall)


def load_checkpoint(run_dir: str) -> dict:
    path = Path(run_dir) / CHECKPOINT
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path} (train with `r2diff train --out {run_dir}` first)")
    return torch.load(path, map_location="cpu", weights_only=False)


def plot_losses(csv_path: str, png_path: str, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(csv_path, newline="") as f:
        rows = list(csv.DictReader(f))
    it = [int(r["iteration"]) for r in rows]
    loss = [float(r["loss"]) for r in rows]
    val = [(int(r["iteration"]), float(r["val_loss"])) for r in rows if r["val_loss"]]
    fig, ax = plt.subplots(figsize=(7, 4))
    # A running mean over 20 logged points shows the trend under the per-batch noise.
    k = min(20, len(loss))
    smooth = np.convolve(loss, np.ones(k) / k, mode="valid") if k else []
    ax.plot(it, loss, color="0.75", lw=0.8, label="train (per batch)")
    if len(smooth):
        ax.plot(it[k - 1 :], smooth, color="C0", lw=1.5, label=f"train (mean of {k} logs)")
    if val:
        ax.plot(*zip(*val), "o-", color="C1", ms=3, label="test (EMA, fixed noise)")
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(png_path, dpi=110)
    plt.close(fig)
