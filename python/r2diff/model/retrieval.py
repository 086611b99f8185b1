"""Retrieval: which index entries' motions a query's refinement starts from, one Retriever per rule.

The index is the J training motions a model file holds (normalised) with what each rule compares a query with:
STE features along each motion (the paper's rule, the one the engine runs by default), pooled feature maps (the
feature-map-mean rule), the training images' whole feature maps (the paper's MSE baseline, which the file does not
hold), the training images' pooled, standardised pixels (pixels-mean, the reference that learns nothing) or the
true motion itself (Cheat, an oracle for evaluation). Every rule ranks the entries by a distance, ties
to the lower entry; a rule that averages starts from the mean of its k nearest entries' motions, the others from
each of them.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Protocol

import torch
import torch.nn.functional as F

from r2diff.model.data import clip_depth
from r2diff.model.network import R2DiffNetwork
from r2diff.schedule import dimension_weights

# Cells per side of the pixels-mean rule's average-pooled image: coarse enough to forgive a few pixels of shift.
PIXEL_CELLS = 16
# The least standard deviation a cell is standardised by: a cell that varies less over the training images (the
# background) is as good as constant, and dividing by its spread would weigh float rounding like a moved object.
PIXEL_STD_FLOOR = 1e-3


@torch.no_grad()
def ste_distances(model: R2DiffNetwork, feature_map: torch.Tensor, motions: torch.Tensor, features: torch.Tensor,
                  chunk: int = 256) -> torch.Tensor:
    """d_i = || features[i] - STE(F, motions[i]) || over (T, C) for every index entry; F is (1, C, S, S)."""
    if feature_map.shape[0] != 1:
        raise ValueError("ste_distances takes the feature map of one query image")
    out = []
    for start in range(0, motions.shape[0], chunk):
        sampled = model.ste(feature_map, motions[start : start + chunk])
        out.append(torch.linalg.vector_norm(features[start : start + chunk] - sampled, dim=(1, 2)))
    return torch.cat(out)


def top_k(distances: torch.Tensor, k: int) -> torch.Tensor:
    """The k smallest distances' indices in increasing order, ties to the lower index."""
    if not 1 <= k <= distances.numel():
        raise ValueError(f"top-k needs 1 <= k <= {distances.numel()}, got {k}")
    return torch.sort(distances, stable=True).indices[:k]


@torch.no_grad()
def feature_maps(model: R2DiffNetwork, images: torch.Tensor, batch: int = 32) -> torch.Tensor:
    """Feature maps (B, C, S, S) of an image stack, encoded `batch` images at a time."""
    return torch.cat([model.encode(images[i : i + batch]) for i in range(0, len(images), batch)])


@torch.no_grad()
def index_features(model: R2DiffNetwork, images: torch.Tensor, motions: torch.Tensor, batch: int = 32) -> torch.Tensor:
    """STE features (J, T, C) of each training image along its own motion."""
    return torch.cat([model.ste(model.encode(images[i : i + batch]), motions[i : i + batch]) for i in range(0, len(images), batch)])


def pixel_pool(image_size: int) -> int:
    """The window side that pools a network image of `image_size` px to PIXEL_CELLS cells a side (fewer when the
    side is not a multiple)."""
    return max(1, image_size // PIXEL_CELLS)


def pixel_codes(model: R2DiffNetwork, images: torch.Tensor, pool: int) -> torch.Tensor:
    """(B, P, P, C): the channels the network reads of (B, 4, S, S) images (depth clipped as it clips them),
    averaged over pool x pool windows, channels-last as the engine stores them."""
    channels = clip_depth(images, model.cfg.depth_clip)[:, : model.cfg.in_channels]
    return pooled_maps(channels, pool)


@dataclass(frozen=True)
class PixelIndex:
    """The pixels-mean rule's index: every training image's pixel codes, each cell standardised by its mean and
    standard deviation over the training images (which the model file stores, so a query is standardised alike)."""

    codes: torch.Tensor  # (J, P, P, C), standardised
    mean: torch.Tensor  # (P, P, C)
    std: torch.Tensor  # (P, P, C), at least PIXEL_STD_FLOOR
    pool: int

    @classmethod
    @torch.no_grad()
    def of_images(cls, model: R2DiffNetwork, images: torch.Tensor, pool: int | None = None) -> PixelIndex:
        pool = pixel_pool(model.cfg.image_size) if pool is None else pool
        codes = pixel_codes(model, images, pool)
        # One image has no spread: every cell then takes the floor.
        mean, std = codes.mean(0), codes.std(0, correction=1 if len(codes) > 1 else 0).clamp_min(PIXEL_STD_FLOOR)
        return cls((codes - mean) / std, mean, std, pool)

    def code(self, model: R2DiffNetwork, images: torch.Tensor) -> torch.Tensor:
        """The standardised codes (B, P, P, C) of query images (B, 4, S, S)."""
        return (pixel_codes(model, images, self.pool) - self.mean) / self.std


def feature_map_mse(maps: torch.Tensor, feature_map: torch.Tensor) -> torch.Tensor:
    """Mean squared difference of a query's map to each of `maps` (B, ...), over all but the first dimension: the
    paper's MSE on whole feature maps (B, C, S, S), the mean rules' distance on pooled cells."""
    return ((maps - feature_map) ** 2).mean(dim=(1, 2, 3))


def cheat_distances(truth: torch.Tensor, motions: torch.Tensor, w_rot: float = 0.01, w_grasp: float = 0.0) -> torch.Tensor:
    """Weighted squared motion distance to the ground truth (evaluation only: needs the true motion)."""
    w = torch.from_numpy(dimension_weights(w_rot, w_grasp)).to(motions.dtype)
    return (((motions - truth) ** 2) * w).sum(dim=(1, 2))


def pooled_maps(maps: torch.Tensor, pool: int) -> torch.Tensor:
    """Feature maps (B, C, S, S) averaged over pool x pool windows, channels-last (B, S/pool, S/pool, C) as the
    engine stores them."""
    if maps.shape[-1] % pool:
        raise ValueError(f"pool {pool} does not divide the feature map size {maps.shape[-1]}")
    return F.avg_pool2d(maps, pool).permute(0, 2, 3, 1).contiguous()


@torch.no_grad()
def index_pooled_maps(model: R2DiffNetwork, images: torch.Tensor, pool: int, batch: int = 32) -> torch.Tensor:
    """Pooled feature maps (J, P, P, C) of the training images: the feature-map-mean rule's index."""
    return torch.cat([pooled_maps(model.encode(images[i : i + batch]), pool) for i in range(0, len(images), batch)])


RETRIEVAL_RULES = ("ste", "feature-map-mean", "pixels-mean")
# The rules that start from the mean of their k nearest entries (the others refine each of them).
MEAN_RULES = ("feature-map-mean", "pixels-mean")


@dataclass(frozen=True)
class RetrievalRule:
    """How a model file picks the motion it refines (docs/model-format.md, "retrieval"): "ste", the paper's
    nearest entry by STE distance; "feature-map-mean", the mean motion of the `neighbours` entries whose feature
    maps, average-pooled over pool x pool windows, have the least mean squared difference to the query's; or
    "pixels-mean", the same over the network image's pixels pooled and standardised (PixelIndex)."""

    name: str = "ste"
    neighbours: int = 1
    pool: int = 1

    def __post_init__(self):
        if self.name not in RETRIEVAL_RULES:
            raise ValueError(f"unknown retrieval rule {self.name!r}; use {', '.join(RETRIEVAL_RULES)}")
        if self.neighbours < 1 or self.pool < 1:
            raise ValueError(f"retrieval needs neighbours >= 1 and pool >= 1, got {self.neighbours} and {self.pool}")
        if self.name == "ste" and (self.neighbours, self.pool) != (1, 1):
            raise ValueError("the STE rule refines one retrieved motion: neighbours and pool are 1")

    @property
    def averages(self) -> bool:
        return self.name in MEAN_RULES

    def metadata(self) -> dict:
        """The model file's retrieval fields of this rule."""
        if self.name == "ste":
            return {"rule": "ste"}
        fields = {"rule": self.name, "neighbours": self.neighbours, "pool": self.pool}
        if self.name == "feature-map-mean":
            return {**fields, "pooled_maps": "retrieval.pooled_maps"}
        return {**fields, "pixel_codes": "retrieval.pixel_codes", "pixel_mean": "retrieval.pixel_mean",
                "pixel_std": "retrieval.pixel_std"}


class RetrievalQuery(Protocol):
    """One query as a retriever reads it."""

    feature_map: torch.Tensor  # (1, C, S, S), the encoder's output for the query image
    truth: torch.Tensor | None  # (T, 10) its true motion, normalised; only Cheat, an oracle, reads it
    image: torch.Tensor | None  # (1, 4, S, S), the network's input; only pixels-mean reads it


@dataclass(frozen=True)
class Query:
    """A RetrievalQuery of a computed feature map."""

    feature_map: torch.Tensor
    truth: torch.Tensor | None = None
    image: torch.Tensor | None = None


@dataclass(frozen=True)
class Retrieval:
    """What a retriever picked for one query."""

    indices: torch.Tensor  # (k,) index entries, nearest first
    distances: torch.Tensor | None  # (J,) every entry's distance (None where the rule's backend does not report them)
    starts: torch.Tensor  # (1 or k, T, 10) the start motions, normalised: the k entries' mean, or each of them
    averages: bool  # whether starts is the k entries' mean

    @property
    def neighbours(self) -> list[int] | None:
        """The entries a mean averages, nearest first (None for a rule that does not average)."""
        return [int(i) for i in self.indices] if self.averages else None


class Retriever(ABC):
    """A retrieval rule over one index of motions (J, T, 10), normalised: `retrieve` picks the k entries nearest a
    query and the motions a refinement starts from."""

    averages = False

    def __init__(self, motions: torch.Tensor, k: int = 1):
        if not 1 <= k <= len(motions):
            raise ValueError(f"a retriever keeps 1 <= k <= {len(motions)} of the index's entries, got {k}")
        self.motions, self.k = motions, k

    @abstractmethod
    def retrieve(self, query: RetrievalQuery) -> Retrieval:
        """The k entries nearest the query, nearest first, and their start motions."""

    def retrieval(self, indices: torch.Tensor, distances: torch.Tensor | None) -> Retrieval:
        """The Retrieval of the chosen entries; the normalisation is affine per dimension, so the mean of
        normalised motions is that of raw ones."""
        picked = self.motions[indices]
        return Retrieval(indices, distances, picked.mean(0, keepdim=True) if self.averages else picked, self.averages)


class DistanceRetriever(Retriever):
    """A rule that ranks every entry by a distance it computes here in PyTorch."""

    @abstractmethod
    def distances(self, query: RetrievalQuery) -> torch.Tensor:
        """(J,) each index entry's distance to the query."""

    def retrieve(self, query: RetrievalQuery) -> Retrieval:
        distances = self.distances(query)
        return self.retrieval(top_k(distances, self.k), distances)


class SteRetriever(DistanceRetriever):
    """The paper's rule: the STE distance between each entry's stored features (J, T, C) along its motion and the
    query image's features along the same motion."""

    def __init__(self, model: R2DiffNetwork, motions: torch.Tensor, features: torch.Tensor, k: int = 1):
        super().__init__(motions, k)
        self.model, self.features = model, features

    def distances(self, query: RetrievalQuery) -> torch.Tensor:
        return ste_distances(self.model, query.feature_map, self.motions, self.features)


class PooledMeanRetriever(DistanceRetriever):
    """The feature-map-mean rule: the mean motion of the rule's neighbours by pooled feature-map MSE."""

    averages = True

    def __init__(self, motions: torch.Tensor, pooled_index: torch.Tensor, rule: RetrievalRule):
        if rule.name != "feature-map-mean":
            raise ValueError(f"PooledMeanRetriever runs the feature-map-mean rule, not {rule.name}")
        super().__init__(motions, rule.neighbours)
        self.pooled_index, self.pool = pooled_index, rule.pool

    def distances(self, query: RetrievalQuery) -> torch.Tensor:
        return feature_map_mse(self.pooled_index, pooled_maps(query.feature_map, self.pool))


class MseRetriever(DistanceRetriever):
    """The paper's MSE retrieval: the entries whose training images' whole feature maps (J, C, S, S) are nearest;
    with average, the mean motion of the k nearest."""

    def __init__(self, motions: torch.Tensor, train_maps: torch.Tensor, k: int = 1, average: bool = False):
        super().__init__(motions, k)
        self.train_maps, self.averages = train_maps, average

    def distances(self, query: RetrievalQuery) -> torch.Tensor:
        return feature_map_mse(self.train_maps, query.feature_map)


class PixelsMeanRetriever(DistanceRetriever):
    """The pixels-mean rule, the reference that learns nothing: the mean motion of the k entries whose standardised
    pixel codes (PixelIndex) have the least mean squared difference to the query's. A learned encoder whose
    retrieval is no closer to the demonstrations reads the image no better than its pixels."""

    averages = True

    def __init__(self, model: R2DiffNetwork, motions: torch.Tensor, pixels: PixelIndex, k: int = 1):
        super().__init__(motions, k)
        if len(pixels.codes) != len(motions):
            raise ValueError(f"pixels-mean: {len(pixels.codes)} pixel codes for an index of {len(motions)} motions")
        self.model, self.pixels = model, pixels

    def distances(self, query: RetrievalQuery) -> torch.Tensor:
        if query.image is None:
            raise ValueError("pixels-mean retrieval needs the query image")
        return feature_map_mse(self.pixels.codes, self.pixels.code(self.model, query.image))


class CheatRetriever(DistanceRetriever):
    """The oracle: the entries nearest the query's true motion (evaluation only)."""

    def distances(self, query: RetrievalQuery) -> torch.Tensor:
        if query.truth is None:
            raise ValueError("Cheat retrieval needs the ground-truth motion")
        t, d = self.motions.shape[1:]
        return cheat_distances(query.truth.reshape(1, t, d).to(self.motions.dtype), self.motions)


def rule_retriever(rule: RetrievalRule, model: R2DiffNetwork, motions: torch.Tensor, features: torch.Tensor,
                   pooled_index: torch.Tensor | None = None, pixels: PixelIndex | None = None) -> Retriever:
    """The retriever of a model file's rule over its index."""
    if rule.name == "ste":
        return SteRetriever(model, motions, features)
    if rule.name == "pixels-mean":
        if pixels is None:
            raise ValueError("the pixels-mean rule needs the index's pixel codes")
        return PixelsMeanRetriever(model, motions, pixels, rule.neighbours)
    if pooled_index is None:
        raise ValueError("the feature-map-mean rule needs the pooled index maps")
    return PooledMeanRetriever(motions, pooled_index, rule)
