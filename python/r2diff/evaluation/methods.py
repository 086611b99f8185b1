"""The methods `r2diff eval` compares, each turning one test image into one motion in the dataset's units.

R2-Diff and Basic diffusion run through the C++ engine (bindings) or the PyTorch reference with the same
injected noise, so the two engines give the same motions. MSE retrieval (and the mse-mean methods'
retrieval) needs every training image's feature map, which the model file does not hold: it always runs in
PyTorch, with the model file's weights; mse-mean-refine's refinement runs on the chosen engine.
"""

from __future__ import annotations

import os
import time
import zlib
from dataclasses import dataclass

import numpy as np
import torch

from r2diff.model import data as data_io
from r2diff.model.export import load_model_file
from r2diff.model.predict import noise_and_refine
from r2diff.model.retrieval import (CheatRetriever, MseRetriever, PixelIndex, PixelsMeanRetriever, Retrieval, Retriever,
                                    SteRetriever, feature_maps)

@dataclass(frozen=True)
class Method:
    """What one method of `r2diff eval` runs on and how it makes its motion."""

    needs: str | None  # the models key it runs on: "model", "basic_model", a baseline's run_key; None: nothing
    description: str
    # A diffusion model's start: one of RETRIEVALS (a retrieved motion) or "noise" (pure noise at N); None: the
    # method is no diffusion model's (replay, a learned baseline's own prediction).
    start: str | None = None
    refines: bool = False  # whether the start is refined (from n; a noise start from N)
    file_step: bool = False  # refined from the model file's n even where `r2diff eval --start-step` sets another
    # The models key whose file's retrieval gives the start, where it is not `needs`' own (None: needs).
    start_model: str | None = None

    @property
    def model_keys(self) -> tuple[str, ...]:
        """Every models key the method runs on."""
        return tuple(k for k in dict.fromkeys((self.needs, self.start_model)) if k)


# The retrieval rules a start can name (DiffusionModel.retriever).
RETRIEVALS = ("rule", "ste", "mse", "mse-mean", "pixels-mean", "cheat")
# Those that compare the query with the training images, which a model file does not hold (index_images).
TRAINING_IMAGE_RETRIEVALS = ("mse", "mse-mean", "pixels-mean")
METHODS = {
    "replay": Method(None, "the demonstration's own motion (the executor's ceiling, not a prediction)"),
    "r2diff-ret": Method("model", "R2-Diff: the model file's start (its retrieval rule: the mean of the nearest pooled "
                                  "feature maps' motions, or STE's nearest motion) noised to n and refined (tuned schedule)",
                         "rule", refines=True),
    "r2diff-start": Method("model", "retrieval only: the start r2diff-ret refines, unrefined", "rule"),
    "r2diff-rand": Method("model", "R2-Diff's denoiser from pure noise at N, no retrieval", "noise", refines=True),
    "basic-rand": Method("basic_model", "Basic diffusion: same architecture, linear schedule, from pure noise at N", "noise",
                         refines=True),
    "basic-ret": Method("basic_model", "Basic diffusion refining its own model file's start from n = N/2", "rule",
                        refines=True, file_step=True),
    # The paper's Basic diffusion (ret): the same start as R2-Diff (ret), so the two differ in the schedule alone.
    "basic-same-start": Method("basic_model", "Basic diffusion refining R2-Diff's start (the --model file's retrieval "
                                              "rule) from its own file's n = N/2", "rule", refines=True, file_step=True,
                               start_model="model"),
    "ste": Method("model", "retrieval only: the training motion of the smallest STE distance", "ste"),
    "mse": Method("model", "retrieval only: the training image of the smallest feature-map MSE", "mse"),
    "mse-mean": Method("model", "retrieval only: the mean of the k training motions of the smallest feature-map MSE "
                                "(k: eval --neighbours)", "mse-mean"),
    "mse-mean-refine": Method("model", "the mse-mean motion, then R2-Diff's refinement from n", "mse-mean", refines=True),
    "pixels-mean": Method("model", "retrieval only, no learning: the mean of the k training motions whose images' "
                                   "16 x 16-pooled pixels, standardised per cell, are nearest (k: eval --neighbours)",
                          "pixels-mean"),
    "pixels-mean-refine": Method("model", "the pixels-mean motion, then R2-Diff's refinement from n", "pixels-mean",
                                 refines=True),
    "cheat": Method("model", "retrieval only: the training motion nearest the ground truth (oracle)", "cheat"),
    "cheat-refine": Method("model", "Cheat retrieval, then R2-Diff's refinement from n", "cheat", refines=True),
    "dp": Method("dp_run", "Diffusion-Policy-style: ResNet-18 (GroupNorm) global condition, 1-D U-Net, cosine schedule"),
    "vinn": Method("vinn_run", "VINN: BYOL image features, distance-weighted k nearest training motions"),
    "rt1": Method("rt1_run", "RT1 from scratch: the whole motion as k bins per dimension and waypoint, classified at once"),
    "dmo-ebm": Method("dmo_ebm_run", "DMO-EBM: an STE energy model ranks the training motions, a Deep Motion Optimizer "
                                     "refines the best"),
}


def run_key(kind: str) -> str:
    """The models key (and eval option, --<kind>-run) of a learned baseline's run directory."""
    return f"{kind.replace('-', '_')}_run"


@dataclass
class Query:
    """One test start: the stored first frame and the ground-truth motion (for Cheat only)."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres
    truth: np.ndarray  # (T, 10) raw
    seed: int


@dataclass
class MethodOutput:
    motion: np.ndarray  # (T, 10) raw: pixels, metres, r6d, grasp
    normalised: np.ndarray  # (T, 10), in the producing model's normalisation
    retrieved: np.ndarray | None  # (T, 10) raw start motion of the retrieving methods
    index: int | None  # retrieved training episode (the nearest of the averaged ones)
    latency_ms: float
    neighbours: list[int] | None = None  # the training episodes a mean of retrieved motions averages
    # Env steps the executor spreads the motion over, from the model that made it (its index's demonstration
    # lengths), never from the evaluated dataset; None: the test episode's own length (replay).
    duration: float | None = None


def noise_seed(seed: int, episode_seed: int, method: str) -> int:
    """A seed per (run seed, test episode, method): methods draw independent noise, runs repeat exactly."""
    return zlib.crc32(f"{seed}:{episode_seed}:{method}".encode())


def is_training_dataset(model_file, data: str) -> bool:
    """Whether `data`'s first J train episodes are the model's index: its motions, normalised by the model, equal the
    file's index motions (float32). A model's index is the first J train episodes it was exported with."""
    from r2diff.data import storage

    count = len(model_file.index_motions)
    with storage.open_dataset(data) as f:
        if f["train/motion"].shape[0] < count or tuple(f["train/motion"].shape[1:]) != tuple(model_file.index_motions.shape[1:]):
            return False
        motions = np.asarray(f["train/motion"][:count], dtype=np.float64)
    index = model_file.index_motions.numpy().astype(np.float64)
    return bool(np.allclose(model_file.normaliser.normalise(motions), index, rtol=0, atol=1e-5))


def index_images(model_file, data: str) -> torch.Tensor:
    """The training images of a model's index, which the file does not hold: from `data` when it is the model's
    training dataset, else from the dataset its training recorded; an error naming both when neither is."""
    recorded = str(model_file.metadata.get("training", {}).get("dataset", ""))
    for candidate in dict.fromkeys(c for c in (data, recorded) if c):
        if os.path.isfile(candidate) and is_training_dataset(model_file, candidate):
            return data_io.read_split(candidate, "train", model_file.model.cfg.image_size, len(model_file.index_motions)).images
    raise ValueError(f"MSE and pixels-mean retrieval compare the query with the images the model trained on, which the "
                     f"model file does not hold: {data} is not the model's training dataset and its own "
                     f"({recorded or 'not recorded'}) is not here")


class EncodedQuery:
    """One query image as a DiffusionModel encoded it, a RetrievalQuery: the engine's EncodedImage (engine cpp), the
    network's PyTorch input, whose feature map is computed only when a step needs it, and the true motion in the
    model's normalisation (for Cheat)."""

    def __init__(self, network, engine_image, image: torch.Tensor, truth: torch.Tensor):
        self._network, self.engine_image, self.image, self.truth = network, engine_image, image, truth
        self._feature_map: torch.Tensor | None = None

    @property
    def feature_map(self) -> torch.Tensor:
        if self._feature_map is None:
            with torch.no_grad():
                self._feature_map = self._network.encode(self.image)
        return self._feature_map


class DiffusionModel:
    """A model file's denoiser and index in the PyTorch reference (engine "torch"); EngineDiffusionModel runs the same
    stages in the C++ engine. Each stage after encode() takes the EncodedQuery that encode() returned. MSE and Cheat
    retrieval, which need what the model file does not hold, run here for both."""

    engine = "torch"

    def __init__(self, path: str):
        self.path = path
        self.file = load_model_file(path)
        self.model = self.file.model.eval()
        self.scheduler = self.file.scheduler()
        self.normaliser = self.file.normaliser
        self.index_motions = self.file.index_motions
        self._train_maps = self._train_pixels = None

    @property
    def steps(self) -> int:
        return self.scheduler.steps

    @property
    def refine_step(self) -> int:
        return self.file.refine_step

    def encode(self, query: Query) -> EncodedQuery:
        return EncodedQuery(self.model, None, data_io.preprocess_image(query.rgb, query.depth, self.model.cfg.image_size),
                            self._normalised_truth(query))

    def _normalised_truth(self, query: Query) -> torch.Tensor:
        return torch.from_numpy(self.normaliser.normalise(query.truth)).to(self.index_motions.dtype)

    def ste_retriever(self) -> Retriever:
        return SteRetriever(self.model, self.index_motions, self.file.index_features)

    def rule_retriever(self) -> Retriever:
        """The model file's own start: its nearest entry by STE, or the mean of its rule's neighbours."""
        return self.file.retriever()

    def retriever(self, start: str, train_images, neighbours: int) -> Retriever:
        """The retriever of one of RETRIEVALS over this model's index; train_images() gives the training images MSE
        compares with (encoded once, for every query and both MSE rules); neighbours: the k of mse-mean."""
        if start == "rule":
            return self.rule_retriever()
        if start == "ste":
            return self.ste_retriever()
        if start in ("mse", "mse-mean"):
            if self._train_maps is None:
                self._train_maps = feature_maps(self.model, train_images())
            if start == "mse-mean":
                return MseRetriever(self.index_motions, self._train_maps, neighbours, average=True)
            return MseRetriever(self.index_motions, self._train_maps)
        if start == "pixels-mean":
            if self._train_pixels is None:
                self._train_pixels = PixelIndex.of_images(self.model, train_images())
            return PixelsMeanRetriever(self.model, self.index_motions, self._train_pixels, neighbours)
        if start == "cheat":
            return CheatRetriever(self.index_motions)
        raise ValueError(f"unknown retrieval {start!r}; known: {', '.join(RETRIEVALS)}")

    def refine(self, query: EncodedQuery, start: torch.Tensor | None, n: int, noise: torch.Tensor, sampler: str = "ddpm",
               ddim_steps: int = 10) -> np.ndarray:
        """DDPM (or DDIM over ddim_steps) from `start` (T, 10) noised to n, or from pure noise at N when start
        is None; noise (n + 1, 1, T, 10)."""
        first = None if start is None else start[None]
        return noise_and_refine(self.model, query.feature_map, first, self.scheduler, n, noise, sampler,
                                ddim_steps)[0].numpy()


class EngineRetriever(Retriever):
    """A model file's own retrieval run by the C++ engine on the query's EncodedImage: its STE search or, with
    averages, the mean of its rule's neighbours (pooled feature maps or pixels). The engine reports the k nearest
    entries' distances only."""

    def __init__(self, predictor, motions: torch.Tensor, k: int = 1, averages: bool = False):
        super().__init__(motions, k)
        self.predictor, self.averages = predictor, averages
        self._search = predictor.retrieve_neighbours if averages else predictor.retrieve

    def retrieve(self, query: EncodedQuery) -> Retrieval:
        indices, _ = self._search(query.engine_image, self.k)
        return self.retrieval(torch.from_numpy(np.asarray(indices, dtype=np.int64)), None)


class EngineDiffusionModel(DiffusionModel):
    """The model file's encoder, its own retrieval and refinement in the C++ engine (engine "cpp"), with
    the injected noise of the PyTorch reference, so both give the same motions."""

    engine = "cpp"

    def __init__(self, path: str, threads: int = 1):
        from r2diff import _engine

        super().__init__(path)
        self.predictor = _engine.Predictor(path, threads=threads, self_test=False)
        self._samplers = {"ddpm": _engine.Sampler.ddpm, "ddim": _engine.Sampler.ddim}

    def encode(self, query: Query) -> EncodedQuery:
        return EncodedQuery(self.model, self.predictor.encode(query.rgb, query.depth),
                            data_io.preprocess_image(query.rgb, query.depth, self.model.cfg.image_size),
                            self._normalised_truth(query))

    def ste_retriever(self) -> Retriever:
        return EngineRetriever(self.predictor, self.index_motions)

    def rule_retriever(self) -> Retriever:
        rule = self.file.retrieval
        if rule.name == "ste":
            return self.ste_retriever()
        return EngineRetriever(self.predictor, self.index_motions, rule.neighbours, averages=True)

    def refine(self, query: EncodedQuery, start: torch.Tensor | None, n: int, noise: torch.Tensor, sampler: str = "ddpm",
               ddim_steps: int = 10) -> np.ndarray:
        first = None if start is None else start[None].numpy()
        return np.asarray(self.predictor.refine(query.engine_image, first, noise.numpy(), n, self._samplers[sampler],
                                                ddim_steps))[0]


def open_diffusion_model(path: str, engine: str, threads: int = 1) -> DiffusionModel:
    """The model file at `path` run by the C++ engine ("cpp") or the PyTorch reference ("torch")."""
    if engine == "cpp":
        return EngineDiffusionModel(path, threads)
    if engine == "torch":
        return DiffusionModel(path)
    raise ValueError(f"engine must be cpp or torch, got {engine!r}")


class MethodRunner:
    """Runs any method of METHODS on a query, given the models the chosen methods need."""

    def __init__(self, models: dict, train_images_path: str | None = None, start_step: int | None = None, seed: int = 0,
                 sampler: str = "ddpm", ddim_steps: int = 10, neighbours: int = 5):
        self.models = models  # "model" / "basic_model": DiffusionModel, run_key(kind): a learned baseline's policy
        self.start_step = start_step
        self.neighbours = neighbours  # k of the mse-mean and pixels-mean methods
        self.seed = seed
        self.sampler, self.ddim_steps = sampler, ddim_steps  # of every diffusion method (not the dp baseline)
        self._train_images_path = train_images_path
        self._train_images: torch.Tensor | None = None
        self._retrievers: dict[str, Retriever] = {}

    def training_images(self, model: DiffusionModel) -> torch.Tensor:
        if self._train_images is None:
            if self._train_images_path is None:
                raise ValueError("MSE retrieval needs the dataset's training images")
            self._train_images = index_images(model.file, self._train_images_path)
        return self._train_images

    def retriever(self, name: str, model: DiffusionModel) -> Retriever:
        """Method `name`'s retriever over its model's index, made on its first query and kept for the others."""
        if name not in self._retrievers:
            self._retrievers[name] = model.retriever(METHODS[name].start, lambda: self.training_images(model),
                                                     self.neighbours)
        return self._retrievers[name]

    def run(self, name: str, query: Query) -> MethodOutput:
        if name not in METHODS:
            raise ValueError(f"unknown method {name!r}; known: {', '.join(METHODS)}")
        method = METHODS[name]
        if method.needs is None:  # replay
            normalised = np.full_like(query.truth, np.nan)  # in no model's normalisation
            return MethodOutput(query.truth, normalised, None, None, 0.0)  # over the demonstration's own length
        for key in method.model_keys:
            if self.models.get(key) is None:
                raise ValueError(f"method {name} needs --{key.replace('_', '-')}")
        generator = torch.Generator().manual_seed(noise_seed(self.seed, query.seed, name))
        start_time = time.perf_counter()
        if method.start is None:  # a learned baseline's own prediction
            policy = self.models[method.needs]
            image = data_io.preprocess_image(query.rgb, query.depth, policy.image_size)
            prediction = policy.predict(image, generator)
            latency = (time.perf_counter() - start_time) * 1e3
            normalised = prediction.motion.detach().numpy().astype(np.float64)
            neighbours = prediction.neighbours
            return MethodOutput(policy.normaliser.denormalise(normalised), normalised, None,
                                neighbours[0] if neighbours else None, latency, neighbours, prediction.duration)
        model: DiffusionModel = self.models[method.needs]
        source: DiffusionModel = self.models[method.start_model] if method.start_model else model  # whose start
        encoded = model.encode(query)
        index = neighbours = start = None
        if method.start != "noise":
            retrieval = self.retriever(name, source).retrieve(encoded if source is model else source.encode(query))
            index, neighbours, start = int(retrieval.indices[0]), retrieval.neighbours, retrieval.starts[0]
            if source is not model:  # into the refining model's normalisation
                raw = source.normaliser.denormalise(start.numpy().astype(np.float64))
                start = torch.from_numpy(model.normaliser.normalise(raw)).to(start.dtype)
        t, d = model.index_motions.shape[1:]
        if not method.refines:
            normalised = start.numpy().astype(np.float64)
        elif start is None:
            noise = torch.randn((model.steps + 1, 1, t, d), generator=generator)
            normalised = model.refine(encoded, None, model.steps, noise, self.sampler, self.ddim_steps).astype(np.float64)
        else:
            n = model.refine_step if self.start_step is None or method.file_step else self.start_step
            noise = torch.randn((n + 1, 1, t, d), generator=generator)
            normalised = model.refine(encoded, start, n, noise, self.sampler, min(self.ddim_steps, max(n, 1))).astype(np.float64)
        latency = (time.perf_counter() - start_time) * 1e3
        retrieved = None if start is None else model.normaliser.denormalise(start.numpy())
        duration = source.file.mean_duration(neighbours) if neighbours is not None else source.file.duration(index)
        return MethodOutput(model.normaliser.denormalise(normalised), normalised, retrieved, index, latency, neighbours,
                            duration)
