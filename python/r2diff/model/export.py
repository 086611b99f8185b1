"""The model file (docs/model-format.md): write it from a training run, read it back, run its self-test."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np
import torch
from safetensors import safe_open
from safetensors.numpy import save_file

from r2diff import __version__
from r2diff.data import storage
from r2diff.errors import InputError
from r2diff.model import data as data_io
from r2diff.model.config import RGBD_CHANNELS, ModelConfig
from r2diff.model.network import R2DiffNetwork
from r2diff.model.model_file import FORMAT_VERSION, permissions_as_open, read_metadata
from r2diff.model.predict import predict
from r2diff.model.retrieval import (PixelIndex, Retriever, RetrievalRule, index_features, index_pooled_maps, pixel_pool,
                                    rule_retriever)
from r2diff.model.scheduler import Scheduler
from r2diff.schedule import Normaliser, Schedule, ddpm_schedule

SELFTEST_TOLERANCE = 1e-4
# The start `r2diff export` gives a model: the mean of the 5 training motions whose feature maps, pooled to 8 x 8
# cells, lie nearest the query's (chosen on validation: docs/results/retrieval-mean); "ste" is the paper's;
# "pixels-mean" averages the 5 whose standardised pooled pixels lie nearest (docs/results/hard16).
DEFAULT_RETRIEVAL = "feature-map-mean"
DEFAULT_NEIGHBOURS = 5
DEFAULT_POOLED_CELLS = 8


def retrieval_rule(name: str, image_size: int, count: int, neighbours: int | None = None,
                   pool: int | None = None) -> RetrievalRule:
    """The rule `name` for a network of `image_size` px and an index of `count` motions, its unset options at the
    defaults (neighbours: 5, or all of a smaller index; pool: the window that leaves 8 x 8 feature-map cells, so
    the index stays J x 8 x 8 x C at any image size, or 16 x 16 pixel cells)."""
    if name == "ste":
        if neighbours is not None or pool is not None:
            raise ValueError("neighbours and pool belong to the feature-map-mean and pixels-mean rules")
        return RetrievalRule()
    if neighbours is not None and neighbours > count:
        raise ValueError(f"{neighbours} neighbours from an index of {count} motions")
    if pool is not None and image_size % pool:
        raise ValueError(f"pool {pool} does not divide the network image size {image_size}")
    default_pool = pixel_pool(image_size) if name == "pixels-mean" else max(1, image_size // DEFAULT_POOLED_CELLS)
    return RetrievalRule(name, min(DEFAULT_NEIGHBOURS, count) if neighbours is None else neighbours,
                         default_pool if pool is None else pool)


@dataclass
class ModelFile:
    """Everything a model file holds, as PyTorch / numpy objects."""

    model: R2DiffNetwork
    schedule: Schedule
    schedule_info: dict
    normaliser: Normaliser
    camera: dict  # name, intrinsics (3,3), extrinsics (4,4), stored_image_size
    index_motions: torch.Tensor  # (J, T, 10) normalised
    index_features: torch.Tensor  # (J, T, C)
    selftest: dict  # rgb, depth, noise, distances, expected, expected_motion, meta
    metadata: dict
    motion_point: str = "hand"  # what the motions follow: "mocap" (commanded) or "hand" (files without it)
    index_durations: np.ndarray | None = None  # (J,) demonstration lengths of the index motions, env steps
    retrieval: RetrievalRule = RetrievalRule()  # files without a rule retrieve by STE
    index_pooled: torch.Tensor | None = None  # (J, P, P, C) pooled feature maps of the feature-map-mean rule
    index_pixels: PixelIndex | None = None  # the pixels-mean rule's standardised pixel codes

    def duration(self, entry: int | None) -> float:
        """Env steps a motion started from index entry `entry` spans (None: a random start)."""
        if self.index_durations is None:
            return float(self.index_motions.shape[1] - 1)
        return float(self.index_durations[entry]) if entry is not None else fallback_duration(self.index_durations)

    def mean_duration(self, entries) -> float:
        """Env steps of a motion started from the mean of index entries `entries`: the mean of theirs (the
        engine's MotionTiming::mean_duration)."""
        return float(np.mean([self.duration(int(j)) for j in entries]))

    def retriever(self) -> Retriever:
        """The file's own retrieval rule over its index."""
        return rule_retriever(self.retrieval, self.model, self.index_motions, self.index_features, self.index_pooled,
                              self.index_pixels)

    def scheduler(self, dtype: torch.dtype = torch.float32) -> Scheduler:
        return Scheduler(self.schedule, self.model.cfg.prediction_type, dtype)

    @property
    def refine_step(self) -> int:
        return int(self.schedule_info["refine_step"])

    def validation_offset(self, path: str) -> int:
        """The first train-split episode the run did not train on: its validation episodes start there. A file
        of a run with --limit-episodes but no --val-episodes (older ones) never saw them either."""
        training = self.metadata.get("training", {})
        trained = training.get("train_episodes", training.get("limit_episodes"))
        if trained is None:
            raise ValueError(f"{path} trained on the whole train split: it has no validation episodes "
                             "(train with --val-episodes, or use the test split)")
        return int(trained)


def fallback_duration(lengths: np.ndarray) -> float:
    """The duration of a motion that starts from no demonstration: the upper median of the lengths (the
    engine's MotionTiming::fallback)."""
    return float(np.sort(np.asarray(lengths, dtype=np.float64))[len(lengths) // 2])


def make_selftest(model: R2DiffNetwork, schedule: Schedule, normaliser: Normaliser, rgb: np.ndarray, depth: np.ndarray | None,
                  index_motions: torch.Tensor, index_feats: torch.Tensor, refine_step: int, seed: int, top_k: int = 3,
                  rule: RetrievalRule = RetrievalRule(), index_pooled: torch.Tensor | None = None,
                  index_pixels: PixelIndex | None = None) -> dict:
    """Retrieval by `rule` and DDPM refinement of one stored image with recorded noise (docs/model-format.md); an
    RGB-only model's self-test has no depth."""
    image = data_io.preprocess_image(rgb, depth, model.cfg.image_size)
    t, d = model.cfg.motion_length, model.cfg.state_dim
    noise = torch.randn((refine_step + 1, 1, t, d), generator=torch.Generator().manual_seed(seed))
    retriever = rule_retriever(rule, model, index_motions, index_feats, index_pooled, index_pixels)
    pred = predict(model, image, Scheduler(schedule, model.cfg.prediction_type), retriever, n=refine_step, noise=noise)
    ranked = torch.sort(pred.distances, stable=True).indices[:top_k]
    expected = pred.motion[0]
    meta = {"mode": rule.name, "refine_step": refine_step, "retrieved_index": int(pred.indices[0]),
            "top_k": [int(i) for i in ranked], "tolerance": SELFTEST_TOLERANCE}
    if rule.averages:
        meta["neighbours"] = [int(i) for i in pred.indices]
    return {
        "rgb": np.ascontiguousarray(rgb, dtype=np.uint8),
        **({} if depth is None else {"depth": np.ascontiguousarray(depth, dtype=np.float32)}),
        "noise": noise[:, 0].numpy(),
        "distances": pred.distances.numpy().astype(np.float32),
        "expected": expected.numpy(),
        "expected_motion": normaliser.denormalise(expected.numpy()).astype(np.float32),
        "meta": meta,
    }


def write_model_file(path: str, model: R2DiffNetwork, schedule: Schedule, schedule_info: dict, normaliser: Normaliser,
                     camera: dict, index_motions: torch.Tensor, index_feats: torch.Tensor, selftest: dict,
                     training: dict, motion_point: str = "hand", index_durations: np.ndarray | None = None,
                     rule: RetrievalRule = RetrievalRule(), index_pooled: torch.Tensor | None = None,
                     index_pixels: PixelIndex | None = None) -> None:
    """`motion_point` and `index_durations` (the index motions' demonstration lengths) make the `motion`
    section; a file without lengths is executed at one waypoint a step. `rule` is the retrieval the file's
    prediction starts from; feature-map-mean needs `index_pooled` (J, P, P, C), pixels-mean `index_pixels`."""
    cfg = model.cfg
    stored = int(camera["stored_image_size"])
    tensors = {f"denoiser.{k}": v.detach().to(torch.float32).contiguous().numpy() for k, v in model.state_dict().items()}
    tensors.update({
        "schedule.betas": np.asarray(schedule.betas, dtype=np.float64),
        "normaliser.min": np.asarray(normaliser.minimum, dtype=np.float64),
        "normaliser.max": np.asarray(normaliser.maximum, dtype=np.float64),
        "camera.intrinsics": np.asarray(camera["intrinsics"], dtype=np.float64),
        "camera.extrinsics": np.asarray(camera["extrinsics"], dtype=np.float64),
        "retrieval.motions": index_motions.to(torch.float32).contiguous().numpy(),
        "retrieval.features": index_feats.to(torch.float32).contiguous().numpy(),
    })
    if rule.name == "feature-map-mean":
        cells = cfg.image_size // rule.pool
        if index_pooled is None or tuple(index_pooled.shape) != (index_motions.shape[0], cells, cells, cfg.feature_dim):
            raise ValueError(f"the feature-map-mean rule needs pooled maps ({index_motions.shape[0]}, {cells}, {cells}, "
                             f"{cfg.feature_dim}), got {None if index_pooled is None else tuple(index_pooled.shape)}")
        tensors["retrieval.pooled_maps"] = index_pooled.to(torch.float32).contiguous().numpy()
    if rule.name == "pixels-mean":
        cells = cfg.image_size // rule.pool
        shape = (cells, cells, cfg.in_channels)
        if index_pixels is None or index_pixels.pool != rule.pool or tuple(index_pixels.codes.shape) != (index_motions.shape[0], *shape):
            raise ValueError(f"the pixels-mean rule needs pixel codes ({index_motions.shape[0]}, {cells}, {cells}, "
                             f"{cfg.in_channels}) pooled over {rule.pool}, got "
                             f"{None if index_pixels is None else (tuple(index_pixels.codes.shape), index_pixels.pool)}")
        tensors.update({"retrieval.pixel_codes": index_pixels.codes.to(torch.float32).contiguous().numpy(),
                        "retrieval.pixel_mean": index_pixels.mean.to(torch.float32).contiguous().numpy(),
                        "retrieval.pixel_std": index_pixels.std.to(torch.float32).contiguous().numpy()})
    if selftest["meta"].get("mode", "ste") != rule.name:
        raise ValueError(f"the self-test retrieves by {selftest['meta'].get('mode')!r}, the file by {rule.name!r}")
    if ("depth" in selftest) != (cfg.in_channels == RGBD_CHANNELS):
        raise ValueError(f"a model of {cfg.in_channels} input channels needs a self-test {'with' if cfg.in_channels == RGBD_CHANNELS else 'without'} depth")
    for key in ("rgb", "depth", "noise", "distances", "expected", "expected_motion"):
        if key in selftest:
            tensors[f"selftest.{key}"] = np.ascontiguousarray(selftest[key])
    if motion_point not in storage.MOTION_POINTS:
        raise ValueError(f"motion_point must be one of {storage.MOTION_POINTS}, got {motion_point!r}")
    motion = {"point": motion_point}
    if index_durations is not None:
        durations = np.asarray(index_durations, dtype=np.float64)
        if durations.shape != (index_motions.shape[0],) or not np.all(durations > 0):
            raise ValueError(f"index_durations must be ({index_motions.shape[0]},) positive steps, got {durations.shape}")
        tensors["retrieval.durations"] = durations
        motion["durations"] = "retrieval.durations"
    info = dict(schedule_info, steps=schedule.steps, alpha_bar_N=schedule.alpha_bar_N, betas="schedule.betas")
    info.setdefault("refine_step", schedule.steps // 2)
    metadata = {
        "format_version": FORMAT_VERSION,
        "config": cfg.to_json(),
        "schedule": json.dumps(info, sort_keys=True),
        "normaliser": json.dumps({"min": "normaliser.min", "max": "normaliser.max"}),
        "camera": json.dumps({"name": camera["name"], "intrinsics": "camera.intrinsics", "extrinsics": "camera.extrinsics",
                              "stored_image_size": stored}),
        "preprocess": json.dumps({"stored_image_size": stored, "network_image_size": cfg.image_size,
                                  "box_factor": stored // cfg.image_size, "rgb_scale": 1.0 / 255.0,
                                  "depth": "metres" if cfg.in_channels == RGBD_CHANNELS else "none"}),
        "retrieval": json.dumps({"count": int(index_motions.shape[0]), "motions": "retrieval.motions",
                                 "features": "retrieval.features", "distance": "euclidean over (T, C)", **rule.metadata()}),
        "selftest": json.dumps(selftest["meta"], sort_keys=True),
        "motion": json.dumps(motion),
        "training": json.dumps(dict(training, r2diff=__version__), sort_keys=True, default=str),
    }
    partial = f"{path}.partial"  # a failed or killed export leaves an existing file as it was
    save_file(tensors, partial, metadata=metadata)
    permissions_as_open(partial)
    os.replace(partial, path)


def export_run(run_dir: str, data: str, out: str, selftest_episode: int = 0, selftest_steps: int = 3,
               seed: int = 0, batch: int = 32, refine_step: int | None = None,
               correction_terms: int | None = None, retrieval: str = DEFAULT_RETRIEVAL, neighbours: int | None = None,
               pool: int | None = None) -> ModelFile:
    """Model file from RUN_DIR/checkpoint.pt (EMA weights) and the training dataset (index, camera, self-test).
    refine_step: the n the engine refines a retrieved motion from (None: N/2, the paper's); correction_terms:
    the config's (ModelConfig.correction_terms; None: the run's); retrieval, neighbours, pool: the rule that
    picks the start (retrieval_rule)."""
    from r2diff.model.train import load_checkpoint

    ckpt = load_checkpoint(run_dir)
    cfg = ModelConfig.from_dict(ckpt["config"])
    if correction_terms is not None:
        cfg = cfg.replace(correction_terms=correction_terms)
    schedule = ddpm_schedule(ckpt["betas"].numpy(), ckpt["schedule"]["kind"])
    model = R2DiffNetwork(cfg).use_scheduler(Scheduler(schedule, cfg.prediction_type))
    model.load_state_dict(ckpt["ema"])
    model.eval()
    info = data_io.read_info(data)
    opts = ckpt["options"]
    imported = ckpt.get("imported")  # r2diff import-checkpoint: a fixed normaliser, no training options
    if info.motion_length != cfg.motion_length:
        hint = (f" (import the checkpoint again with --data {data} or --motion-length {info.motion_length})" if imported
                else "")
        raise ValueError(f"{data}: motion length {info.motion_length} differs from the run's {cfg.motion_length}{hint}")
    train_count = data_io.training_episodes(data, opts.get("limit_episodes"), opts.get("val_episodes", 0))
    train = data_io.read_split(data, "train", cfg.image_size, train_count)
    retrieval = retrieval_rule(retrieval, cfg.image_size, len(train.motions), neighbours, pool)
    normaliser = Normaliser(ckpt["normaliser_min"].numpy(), ckpt["normaliser_max"].numpy(), cfg.rotation_6d)
    if imported:
        if info.stored_image_size != imported["stored_image_size"]:
            raise ValueError(f"{data}: stored images of {info.stored_image_size} px, the run was imported for "
                             f"{imported['stored_image_size']} px (r2diff import-checkpoint --data {data})")
    else:
        check = data_io.normaliser_for(train.motions)
        if not (np.array_equal(check.minimum, normaliser.minimum) and np.array_equal(check.maximum, normaliser.maximum)):
            raise ValueError(f"{data}: its train motions do not give the run's normaliser; is it the dataset the run trained on?")
    index_motions = torch.from_numpy(normaliser.normalise(train.motions)).to(torch.float32)
    feats = index_features(model, train.images, index_motions, batch)
    pooled = index_pooled_maps(model, train.images, retrieval.pool, batch) if retrieval.name == "feature-map-mean" else None
    pixels = PixelIndex.of_images(model, train.images, retrieval.pool) if retrieval.name == "pixels-mean" else None
    with __import__("h5py").File(data, "r") as f:
        if selftest_episode >= f["test/rgb"].shape[0]:
            raise ValueError(f"--selftest-episode {selftest_episode}: the test split has {f['test/rgb'].shape[0]} episodes")
        rgb = f["test/rgb"][selftest_episode]
        depth = f["test/depth"][selftest_episode] if cfg.in_channels == RGBD_CHANNELS else None
    selftest = make_selftest(model, schedule, normaliser, rgb, depth, index_motions, feats, selftest_steps, seed,
                             rule=retrieval, index_pooled=pooled, index_pixels=pixels)
    camera = {"name": info.camera_name, "intrinsics": info.intrinsics, "extrinsics": info.extrinsics,
              "stored_image_size": info.stored_image_size}
    training = {"task": info.task, "dataset": info.path, "iteration": ckpt["iteration"], "seed": opts.get("seed"),
                "loss": opts.get("loss"), "snr_gamma": opts.get("snr_gamma"), "lr_schedule": opts.get("lr_schedule"),
                "iterations": opts.get("iterations"), "ema_decay": opts.get("ema_decay"), "preset": cfg.preset,
                "limit_episodes": opts.get("limit_episodes"), "train_episodes": train_count,
                "val_episodes": opts.get("val_episodes", 0), "schedule": ckpt["schedule"]["kind"]}
    if imported:
        training["imported"] = imported
    with storage.open_dataset(data) as f:  # a dataset without lengths (synthetic) is replayed a waypoint a step
        point = storage.motion_point_of(f)
        durations = f["train/length"][:train_count].astype(np.float64) if "length" in f["train"] else None
    schedule_info = dict(ckpt["schedule"])
    if refine_step is not None:
        if not 0 <= refine_step <= schedule.steps:
            raise ValueError(f"refine step {refine_step} outside 0..N = {schedule.steps}")
        schedule_info["refine_step"] = refine_step
    write_model_file(out, model, schedule, schedule_info, normaliser, camera, index_motions, feats, selftest, training,
                     point, durations, retrieval, pooled, pixels)
    return load_model_file(out)


def load_model_file(path: str) -> ModelFile:
    meta = read_metadata(path)
    with safe_open(path, "np") as f:
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    cfg = ModelConfig.from_dict(meta["config"])
    schedule = ddpm_schedule(tensors["schedule.betas"], meta["schedule"]["kind"])
    model = R2DiffNetwork(cfg).use_scheduler(Scheduler(schedule, cfg.prediction_type))
    state = {k[len("denoiser."):]: torch.from_numpy(v.copy()) for k, v in tensors.items() if k.startswith("denoiser.")}
    model.load_state_dict(state, strict=True)
    model.eval()
    retrieval = meta["retrieval"]
    rule = RetrievalRule(retrieval.get("rule", "ste"), int(retrieval.get("neighbours", 1)), int(retrieval.get("pool", 1)))
    pooled = tensors.get(retrieval.get("pooled_maps", "retrieval.pooled_maps")) if rule.name == "feature-map-mean" else None
    pixels = None
    if rule.name == "pixels-mean":
        names = [retrieval.get(key, f"retrieval.{key}") for key in ("pixel_codes", "pixel_mean", "pixel_std")]
        missing = [name for name in names if name not in tensors]
        if missing:
            raise InputError(f"{path}: missing tensor '{missing[0]}' of the pixels-mean rule")
        pixels = PixelIndex(*(torch.from_numpy(tensors[name].copy()) for name in names), rule.pool)
    return ModelFile(
        model=model,
        schedule=schedule,
        schedule_info=meta["schedule"],
        normaliser=Normaliser(tensors["normaliser.min"], tensors["normaliser.max"], cfg.rotation_6d),
        camera=dict(meta["camera"], intrinsics=tensors["camera.intrinsics"], extrinsics=tensors["camera.extrinsics"]),
        index_motions=torch.from_numpy(tensors["retrieval.motions"].copy()),
        index_features=torch.from_numpy(tensors["retrieval.features"].copy()),
        selftest={**{k[len("selftest."):]: v for k, v in tensors.items() if k.startswith("selftest.")}, "meta": meta["selftest"]},
        metadata=meta,
        motion_point=meta.get("motion", {}).get("point", "hand"),
        index_durations=tensors.get(meta.get("motion", {}).get("durations", "")),
        retrieval=rule,
        index_pooled=None if pooled is None else torch.from_numpy(pooled.copy()),
        index_pixels=pixels,
    )


def run_selftest(mf: ModelFile) -> float:
    """Re-run the recorded self-test; returns the max abs error, raises if retrieval or output disagree."""
    st = mf.selftest
    n = int(st["meta"]["refine_step"])
    depth = st.get("depth")
    image = data_io.preprocess_image(st["rgb"], depth, mf.model.cfg.image_size)
    pred = predict(mf.model, image, mf.scheduler(), mf.retriever(), n=n, noise=torch.from_numpy(st["noise"].copy())[:, None])
    if int(pred.indices[0]) != int(st["meta"]["retrieved_index"]):
        raise ValueError(f"self-test: retrieved {int(pred.indices[0])}, the file expects {st['meta']['retrieved_index']}")
    if mf.retrieval.averages and [int(i) for i in pred.indices] != st["meta"]["neighbours"]:
        raise ValueError(f"self-test: averaged {[int(i) for i in pred.indices]}, the file expects {st['meta']['neighbours']}")
    err = float(np.abs(pred.motion[0].numpy() - st["expected"]).max())
    if not err <= float(st["meta"]["tolerance"]):  # NaN fails too
        raise ValueError(f"self-test: max abs error {err:.3g} exceeds the tolerance {st['meta']['tolerance']}")
    return err
