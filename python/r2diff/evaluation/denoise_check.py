"""How well a model file's denoiser removes noise, without the simulator (`r2diff denoise-check`).

Measurements on a split's motions (by default the validation episodes the run held out of its train
split), each from the PyTorch reference with seeded noise:
- the noise-prediction error per band of steps n (mean |eps_theta - eps|, and the error of the clean motion
  it implies, x0_hat = (m_n - sqrt(1 - alpha_bar_n) eps_theta) / sqrt(alpha_bar_n), in normalised units);
- the round trip: the ground-truth motion noised to n and refined back to 0 by DDPM, i.e. R2-Diff with a
  perfect retrieval. Its hand-position error and roughness (metres, as `r2diff eval` records them) against
  the ground truth's own roughness show whether refining can only degrade a good motion at this training
  budget: a denoiser that has not learnt the small-noise steps leaves white per-state residuals;
- with each band, the x0 error when the denoiser is given another scene's image: equal to the first, the
  denoiser ignores the image and refinement cannot move a motion toward its scene's demonstration;
- R2-Diff as deployed: the start of the model file's retrieval rule (STE's nearest motion or the mean of the
  feature-map neighbours') and its distance to the demonstration before and after refinement from the model
  file's n. Refinement pays for itself only where "after" is the smaller;
- the same for Cheat's start (the training motion nearest the demonstration, eval's `cheat`), refined from the
  same n with the same noise: how far refinement moves an oracle start, where Cheat + refinement's gain comes from.
"""

from __future__ import annotations


import numpy as np


def noise_bands(steps: int) -> list[tuple[int, int]]:
    """Contiguous bands (first, last) covering 1..N: up to N/10, N/4, N/2, 3N/4, N (the small-noise end first)."""
    edges = sorted({0, steps // 10, steps // 4, steps // 2, 3 * steps // 4, steps})
    return [(lo + 1, hi) for lo, hi in zip(edges[:-1], edges[1:])]


def check(model_path: str, data: str, episodes: int, start_steps: list[int] | None, seed: int,
          split: str = "validation", retrieval_step: int | None = None, sampler: str = "ddpm", ddim_steps: int = 10,
          correction_terms: list[int] | None = None) -> dict:
    import torch

    from r2diff.data import storage
    from r2diff.evaluation.harness import motion_errors
    from r2diff.model.data import read_split, read_validation
    from r2diff.model.export import load_model_file
    from r2diff.model.predict import noise_and_refine
    from r2diff.model.retrieval import CheatRetriever, Query, SteRetriever, feature_maps

    mf = load_model_file(model_path)
    model, scheduler = mf.model, mf.scheduler()
    sweep = [] if correction_terms is None else correction_terms
    for k in sweep:
        model.cfg.replace(correction_terms=k)  # the config's own range check, before any work
    steps = scheduler.steps
    if split == "validation":
        from r2diff.evaluation.methods import is_training_dataset

        if not is_training_dataset(mf, data):
            raise ValueError(f"--split validation: {data} is not the model's training dataset (its first train motions "
                             f"are not the index of {model_path})")
        motions = read_validation(data, model.cfg.image_size, mf.validation_offset(model_path), episodes)
    elif split == "test":
        motions = read_split(data, "test", model.cfg.image_size, episodes)
    else:
        raise ValueError(f"unknown split {split!r}; use validation or test")
    if len(motions.motions) == 0:
        raise ValueError(f"{data}: the {split} split is empty")
    if motions.motions.shape[1:] != (model.cfg.motion_length, model.cfg.state_dim):
        raise ValueError(f"{data}: motions {motions.motions.shape[1:]} do not match the model's "
                         f"({model.cfg.motion_length}, {model.cfg.state_dim})")
    camera = storage.read_camera(data)
    truth = torch.from_numpy(mf.normaliser.normalise(motions.motions)).to(torch.float32)
    x0 = model.project(truth)
    count = len(x0)
    gen = torch.Generator().manual_seed(seed)

    def errors(normalised: torch.Tensor) -> dict:
        raw = mf.normaliser.denormalise(normalised.numpy().astype(np.float64))
        e = [motion_errors(m, t, camera) for m, t in zip(raw, motions.motions)]
        return {"position_error_m": float(np.mean([x["position_error"] for x in e])),
                "roughness_m": float(np.mean([x["roughness"] for x in e]))}

    result = {"model": model_path, "data": data, "split": split, "episodes": count, "steps": steps,
              "alpha_bar_N": float(scheduler.alpha_bars[-1]), "motion_basis": model.cfg.motion_basis,
              "motion_basis_kind": model.cfg.motion_basis_kind,
              "noise_spectrum": list(model.cfg.noise_spectrum),
              "motion_conv_kernel": model.cfg.motion_conv_kernel, "prediction_type": model.cfg.prediction_type,
              "correction_terms": model.cfg.correction_terms, "sampler": sampler,
              "ddim_steps": ddim_steps if sampler == "ddim" else None, "bands": [],
              "round_trips": []}
    with torch.no_grad():
        maps = feature_maps(model, motions.images, batch=8)
        for lo, hi in noise_bands(steps):
            n = torch.randint(lo, hi + 1, (count,), generator=gen)
            eps = model.project(model.shape_noise(torch.randn(x0.shape, generator=gen)))
            xn = scheduler.add_noise(x0, eps, n)
            x0_hat, eps_hat = scheduler.estimates(model.model_output(maps, xn, n), n, xn)
            # The same inputs with the next motion's image: equal errors mean the denoiser ignores the image.
            x0_other = scheduler.estimates(model.model_output(maps.roll(1, 0), xn, n), n, xn)[0]
            # Predicting zero noise is the trivial reference: a denoiser must do better to remove anything.
            result["bands"].append({"steps": [lo, hi], "eps_abs_error": float((eps_hat - eps).abs().mean()),
                                    "zero_eps_abs_error": float(eps.abs().mean()),
                                    "x0_abs_error": float((x0_hat - x0).abs().mean()),
                                    "x0_abs_error_other_image": float((x0_other - x0).abs().mean())})
        result["truth_roughness_m"] = float(np.mean([motion_errors(m, m, camera)["roughness"] for m in motions.motions]))
        # What the basis itself cannot represent of the demonstrations (0 without a basis).
        result["basis"] = errors(x0)
        # Each refinement runs once with its whole correction; the model file's correction_terms and those of the
        # sweep are kept of that one result (keep_correction), so every figure shares the noise.
        result["correction_sweep"] = [{"terms": k, "round_trips": []} for k in sweep]
        for n in start_steps if start_steps is not None else [steps // 4, steps // 2]:
            if not 0 < n <= steps:
                raise ValueError(f"start step {n} outside 1..N = {steps}")
            noise = torch.cat([torch.randn((1, *x0.shape), generator=gen), torch.randn((n, *x0.shape), generator=gen)])
            # From the demonstration itself (a perfect retrieval, as the index stores it); noising projects it.
            refined = noise_and_refine(model, maps, truth, scheduler, n, noise, sampler, ddim_steps, correction_terms=0)
            result["round_trips"].append({"start_step": n, **errors(model.keep_correction(truth, refined))})
            for row in result["correction_sweep"]:
                row["round_trips"].append({"start_step": n, **errors(model.keep_correction(truth, refined, row["terms"]))})
        # R2-Diff as deployed: the model file's start (its retrieval rule), and the same motion refined from n.
        n = mf.refine_step if retrieval_step is None else retrieval_step
        if not 0 < n <= steps:
            raise ValueError(f"retrieval refine step {n} outside 1..N = {steps}")
        def starts(retriever) -> torch.Tensor:
            return torch.cat([retriever.retrieve(Query(maps[i : i + 1], truth=truth[i], image=motions.images[i : i + 1])).starts
                              for i in range(count)])

        ste_start = starts(SteRetriever(model, mf.index_motions, mf.index_features))
        retrieved = ste_start if mf.retrieval.name == "ste" else starts(mf.retriever())
        noise = torch.cat([torch.randn((1, *x0.shape), generator=gen), torch.randn((n, *x0.shape), generator=gen)])

        def refine_from(start: torch.Tensor) -> tuple[torch.Tensor, dict]:
            """`start` refined from n with the same noise, and both against the demonstration."""
            refined = noise_and_refine(model, maps, start, scheduler, n, noise, sampler, ddim_steps, correction_terms=0)
            return refined, {"start_step": n, "retrieved": errors(start), "refined": errors(model.keep_correction(start, refined))}

        refined, figures = refine_from(retrieved)
        result["retrieval"] = {"rule": mf.retrieval.name, "neighbours": mf.retrieval.neighbours, "pool": mf.retrieval.pool,
                               **figures}
        for row in result["correction_sweep"]:
            row["refined"] = errors(model.keep_correction(retrieved, refined, row["terms"]))
        _, result["cheat"] = refine_from(starts(CheatRetriever(mf.index_motions)))
        result["retrieval_rules"] = [{"rule": "ste", "neighbours": 1, **errors(ste_start)},
                                     *retrieval_rules(mf, model, data, maps, motions.images, errors)]
    return result


# k of the mean of the k nearest training motions (k = 1: the paper's MSE retrieval, for the feature maps).
RETRIEVAL_NEIGHBOURS = (1, 3, 5, 10)


def retrieval_rules(mf, model, data: str, maps, images, errors) -> list[dict]:
    """The starts a refinement could be given instead of the STE-retrieved motion, against the demonstration: the
    mean of the k training motions whose images' feature maps are nearest in mean squared difference (mse-mean),
    and, as the reference that learns nothing, those whose pooled pixels are nearest after each cell is
    standardised over the training images (pixels-mean): a learned encoder should retrieve better than that."""
    import torch

    from r2diff.evaluation.methods import index_images
    from r2diff.model.retrieval import MseRetriever, PixelIndex, PixelsMeanRetriever, Query, feature_maps

    motions = mf.index_motions
    train_images = index_images(mf, data)
    retrievers = {"mse-mean": MseRetriever(motions, feature_maps(model, train_images, batch=8)),
                  "pixels-mean": PixelsMeanRetriever(model, motions, PixelIndex.of_images(model, train_images))}
    queries = [Query(maps[i : i + 1], image=images[i : i + 1]) for i in range(len(maps))]
    rules = {rule: torch.stack([r.distances(q) for q in queries]) for rule, r in retrievers.items()}
    rows = []
    for rule, distances in rules.items():
        order = torch.sort(distances, dim=1, stable=True).indices
        rows += [{"rule": rule, "neighbours": k, **errors(motions[order[:, :k]].mean(1))}
                 for k in RETRIEVAL_NEIGHBOURS if k <= len(motions)]
    return rows


def basis_name(r: dict) -> str:
    """'none', or K and the kind (results before the kind was recorded are dct)."""
    return f"{r['motion_basis']} {r.get('motion_basis_kind', 'dct')}" if r["motion_basis"] else "none"


def format_result(r: dict) -> str:
    def mm(e: dict) -> str:
        return f"position error {1000 * e['position_error_m']:.1f} mm, roughness {1000 * e['roughness_m']:.2f} mm"

    lines = [f"{r['model']} on {r['episodes']} {r['split']} motions of {r['data']} (N = {r['steps']}, "
             f"alpha_bar_N = {r['alpha_bar_N']:.4g}, motion basis {basis_name(r)}, "
             f"motion convolution {r.get('motion_conv_kernel') or 'none'}, "
             f"correction terms {r.get('correction_terms') or 'all'})",
             "noise prediction per band of steps (normalised units; predicting zero scores the second figure; "
             "the last, the x0 error given another scene's image)"]
    for band in r["bands"]:
        lo, hi = band["steps"]
        lines.append(f"  n {lo:>5}..{hi:<5}  mean |eps error| {band['eps_abs_error']:.3f} (zero {band['zero_eps_abs_error']:.3f})"
                     f"   mean |x0_hat error| {band['x0_abs_error']:.4f} (other image {band['x0_abs_error_other_image']:.4f})")
    if r["motion_basis"]:
        lines.append(f"demonstrations projected onto the basis: {mm(r['basis'])}")
    how = "DDPM" if r["sampler"] == "ddpm" else f"DDIM-{r['ddim_steps']}"
    lines.append(f"ground truth noised to n and refined by {how} (ground-truth roughness {1000 * r['truth_roughness_m']:.2f} mm):")
    for trip in r["round_trips"]:
        lines.append(f"  n = {trip['start_step']:>5}: {mm(trip)}")
    ret = r["retrieval"]
    start = ("STE-retrieved motion" if ret.get("rule", "ste") == "ste"
             else f"{ret['rule']} start (k = {ret['neighbours']}, pool {ret['pool']})")

    def before_and_after(label: str, row: dict) -> None:
        lines.append(f"{label}: {mm(row['retrieved'])}")
        lines.append(f"  refined by {how} from n = {row['start_step']}:{' ' * (8 - len(how))}{mm(row['refined'])}")

    before_and_after(f"{start} against the demonstration", ret)
    if "cheat" in r:  # results written before the Cheat row have none
        before_and_after("Cheat start (the training motion nearest the demonstration)", r["cheat"])
    if r.get("retrieval_rules"):
        lines.append("retrieved starts against the demonstration (mse-mean k: the mean of the k training motions of the "
                     "nearest feature maps; pixels-mean k: of the nearest standardised pooled pixels):")
        for rule in r["retrieval_rules"]:
            lines.append(f"  {rule['rule']:>11} k = {rule['neighbours']:>2}: {mm(rule)}")
    if r.get("correction_sweep"):
        lines.append("keeping the first K DCT terms of each refinement's correction to its start (the same refinements):")
        for row in r["correction_sweep"]:
            trips = ", ".join(f"n = {t['start_step']} {mm(t)}" for t in row["round_trips"])
            lines.append(f"  K = {row['terms']:>3}: start refined: {mm(row['refined'])}; round trips: {trips}")
    return "\n".join(lines)
