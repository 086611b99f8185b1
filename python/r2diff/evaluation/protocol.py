"""The evaluation protocol's fixed choices, shared by the suite that runs it and the reports that tabulate it: the
sweeps' variants, the rule K' is chosen by, the methods of a task's main evaluation, the plateau rule, the targets the
reports judge."""

from r2diff.baselines import KINDS

# The N / rank variants of --sweep-schedule-tasks: run name, train flags, table label.
# The two diffusion models every task trains, by run name, with the schedule each trains under.
DIFFUSION_MODELS = {"r2diff": "tuned", "basic": "linear"}
SCHEDULE_VARIANTS = (("N100", {"diffusion_steps": 100}, "N = 100, rank 1"),
                     ("N500", {"diffusion_steps": 500}, "N = 500, rank 1"),
                     ("rank5", {"rank": 5}, "N = 1000, rank 5"),
                     ("rank10", {"rank": 10}, "N = 1000, rank 10"))
# K' of --choose-correction: the DCT terms of each refinement's correction that the model file keeps (0: the
# whole correction, the paper's), and the roughness the ground-truth round trip may reach, as a multiple of the
# demonstrations' own, for a K' to be eligible.
CORRECTION_CANDIDATES = (0, 2, 4, 6, 8, 12)
ROUGHNESS_LIMIT = 2.0
CORRECTION_RULE = (f"least retrieved-start distance after refinement among the K' whose every ground-truth round trip "
                   f"is at most {ROUGHNESS_LIMIT:g}x as rough as the demonstrations; ties to the smaller K'; when none is, "
                   "the smoothest")
# The model file retrieval rules of --choose-retrieval: the learned feature-map mean (the export default), the paper's
# STE retrieval and the pixels mean that learns nothing. The R2-Diff (ret) of each on the validation episodes, the most
# successes chosen, ties to the earlier. STE is a candidate because no mean rule stands in for it on every task: on
# hard16's disassemble-v3 its refinement succeeds 94 times in 100 where the means' do 61 and 57
# (docs/results/hard16/ste-start/README.md).
RETRIEVAL_CANDIDATES = ("feature-map-mean", "ste", "pixels-mean")
RETRIEVAL_RULE = ("most R2-Diff (ret) successes on the validation episodes; ties to the earlier of feature-map-mean, "
                  "ste, pixels-mean")
# k of the mse-mean start (the mean of the k feature-map-MSE-nearest training motions), chosen on validation by
# denoise-check's retrieval rules (docs/results/retrieval-mean).
RETRIEVAL_MEAN_NEIGHBOURS = 5
MAIN_METHODS = ["replay", "r2diff-ret", "r2diff-start", "r2diff-rand", "basic-rand", "basic-ret", "ste", "mse", "cheat",
                "cheat-refine"]
SWEEP_ALPHA_BAR = "sweep-schedule-alpha-bar.json"


def choices_folder(model: str) -> str:
    """Where, in a task's directory, the choices on validation of its R2-Diff run `model` lie: the main run's
    ("r2diff") in the directory itself, a sweep model's (e.g. "r2diff-E25", "r2diff-rank5") in a folder of its own."""
    return "" if model == "r2diff" else f"{model}-choices"


# A run is at its plateau when its validation loss fell by less than PLATEAU_DROP over its last PLATEAU_SHARE.
PLATEAU_DROP, PLATEAU_SHARE = 0.01, 0.2

# The success targets the reports judge, each (method, relation, other, margin) on task averages of success in
# points: "at least" the other's plus the margin, or "at most" the other's minus it. SUITE_TARGETS: whether
# refinement pays for itself (r2diff suite); COMPARISON_TARGETS: the paper's claims (--report comparison), with
# DEMONSTRATION_TARGET on the demonstration sweep's tasks.
SUITE_TARGETS = (("r2diff-ret", "at least", "ste", 5), ("r2diff-ret", "at least", "mse", 0),
                 ("cheat-refine", "at least", "cheat", 0), ("r2diff-ret", "at least", "basic-rand", 10))
COMPARISON_TARGETS = (("r2diff-ret", "at least", "basic-rand", 8.5),
                      *(("r2diff-ret", "at least", kind, 6) for kind in KINDS),
                      ("r2diff-ret", "at least", "r2diff-start", 5), ("r2diff-ret", "at least", "mse", 0),
                      ("cheat-refine", "at least", "cheat", 5), ("r2diff-rand", "at most", "r2diff-ret", 20))
DEMONSTRATION_TARGET = ("r2diff-ret", "at least", "basic-rand", 10)
# On the validation motions: the share of tasks on which refinement must lower the retrieved start's distance.
REFINEMENT_LOWERS_SHARE = 0.75


def target_name(target: tuple, labels: dict) -> str:
    """A target as the reports write it, e.g. "R2-Diff (ret) >= Retrieval only (STE) + 5"."""
    method, relation, other, margin = target
    sign, offset = (">=", "+") if relation == "at least" else ("<=", "-")
    return f"{labels[method]} {sign} {labels[other]}" + (f" {offset} {margin:g}" if margin else "")


def target_met(target: tuple, value: float, other_value: float) -> bool:
    """Whether `value` (the method's average, points) meets the target against `other_value` (the other's)."""
    _, relation, _, margin = target
    eps = 1e-9  # averages of whole successes: a tie at the margin counts as met
    return value >= other_value + margin - eps if relation == "at least" else value <= other_value - margin + eps
