"""`r2diff export`: the model file of a training run, or the golden vectors of the engine's parity tests."""

from __future__ import annotations

import argparse

from r2diff.commands import HelpFormatter, summary
from r2diff.errors import InputError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "export",
        help=summary("export"),
        description="With RUN_DIR: write MODEL.safetensors from RUN_DIR/checkpoint.pt (EMA weights) and DATASET "
        "(retrieval index of the training motions, their STE features and, for the feature-map-mean rule, their "
        "pooled feature maps or, for pixels-mean, their standardised pooled pixels; camera; self-test from a test "
        "image), "
        "then reload it and re-run its self-test. With --golden DIR: write DIR/model.safetensors, "
        "DIR/layers_f32.safetensors and DIR/layers_f64.safetensors from a small random model regenerated from --seed.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("run_dir", nargs="?", help="training run directory (r2diff train --out)")
    p.add_argument("--data", help="the dataset HDF5 file the run trained on")
    p.add_argument("--out", help="model file to write (.safetensors)")
    p.add_argument("--golden", metavar="DIR", help="write golden vectors to DIR instead of exporting a run")
    p.add_argument("--seed", type=int, default=0, help="seed of the golden model / the self-test noise")
    p.add_argument("--selftest-episode", type=int, default=0, help="test-split episode whose image is the self-test input")
    p.add_argument("--refine-step", type=int, default=None,
                   help="n the engine refines a retrieved motion from, e.g. chosen by r2diff eval --split validation "
                   "--start-step (default: N/2, the paper's)")
    p.add_argument("--correction-terms", type=int, default=None, metavar="K",
                   help="keep only the first K DCT terms of a refinement's correction to the retrieved motion, "
                   "e.g. chosen by r2diff denoise-check --correction-terms on validation; 0 keeps the whole "
                   "refined motion (the paper's; default: the run's config, 0 unless set)")
    p.add_argument("--retrieval", choices=["feature-map-mean", "pixels-mean", "ste"], default="feature-map-mean",
                   help="how a prediction picks the motion it refines: the mean of the --neighbours training motions "
                   "whose feature maps, average-pooled over --pool x --pool windows, lie nearest the query's; "
                   "pixels-mean, the same over the network image's pixels (depth clipped as the network clips it), "
                   "each pooled cell standardised over the training images, which learns nothing and wins where the "
                   "encoder's retrieval misses (docs/results/hard16); or ste, the paper's single nearest motion by "
                   "STE distance")
    p.add_argument("--neighbours", type=int, default=None, metavar="K",
                   help="motions the feature-map-mean or pixels-mean start averages (default 5, chosen on "
                   "validation: docs/results/retrieval-mean)")
    p.add_argument("--pool", type=int, default=None, metavar="P",
                   help="side of the mean rules' pooling window; it must divide the network image size (default: "
                   "the window that leaves 8 x 8 feature-map cells or 16 x 16 pixel cells, 8 or 4 for the cpu "
                   "preset's 64 px)")
    p.add_argument("--selftest-steps", type=int, default=3, help="refinement steps n of the self-test (kept small: it runs at every load)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.golden:
        if args.run_dir:
            raise InputError("give either RUN_DIR or --golden DIR, not both")
        from r2diff.model.golden import write_golden

        for path in write_golden(args.golden, args.seed):
            print(f"wrote {path}")
        return 0
    if not (args.run_dir and args.data and args.out):
        raise InputError("RUN_DIR, --data and --out are required (or --golden DIR)")
    import os

    from r2diff.model.export import export_run, run_selftest

    if args.retrieval == "ste" and (args.neighbours is not None or args.pool is not None):
        raise InputError("--neighbours and --pool belong to --retrieval feature-map-mean and pixels-mean")
    try:
        mf = export_run(args.run_dir, args.data, args.out, args.selftest_episode, args.selftest_steps, args.seed,
                        refine_step=args.refine_step, correction_terms=args.correction_terms, retrieval=args.retrieval,
                        neighbours=args.neighbours, pool=args.pool)
        err = run_selftest(mf)
    except (ValueError, FileNotFoundError) as error:
        raise InputError(f"{error}")
    st = mf.selftest["meta"]
    print(f"wrote {args.out} ({os.path.getsize(args.out) / 1e6:.1f} MB): {mf.model.cfg.preset} preset, "
          f"{mf.index_motions.shape[0]} retrieval entries, alpha_bar_N {mf.schedule.alpha_bar_N:.6g}, refines from "
          f"n = {mf.refine_step}"
          f"{f' keeping {mf.model.cfg.correction_terms} DCT terms of its correction' if mf.model.cfg.correction_terms else ''}; "
          f"start: {describe_rule(mf.retrieval)}; self-test retrieves {st.get('neighbours', st['retrieved_index'])}, "
          f"max abs error {err:.2g} after reload")
    return 0


def describe_rule(rule) -> str:
    if rule.name == "ste":
        return "the nearest training motion by STE distance"
    what = "feature maps" if rule.name == "feature-map-mean" else "standardised pixels"
    return f"the mean of the {rule.neighbours} training motions of nearest {rule.pool} x {rule.pool}-pooled {what}"
