"""The r2diff engine against PyTorch eager and ONNX Runtime on the same model files, side by side in one run.

  python benchmarks/compare.py MODEL.safetensors [MODEL ...] [--threads 1 2] [--iterations 200]
      [--predict-iterations 3] [--markdown docs/performance.md]

Per model file and thread count: one denoise step (the engine timed in C++ through its bindings, no Python in
the loop; PyTorch in inference mode; ONNX Runtime on the step exported with torch.onnx, TorchScript
exporter, opset 17), the encoder, and the whole prediction of one image (encoder, STE retrieval, refinement
from the model's refine step with DDPM, and with DDIM over 10 steps). A 512^3 matmul in PyTorch, timed in the
same run, gives the GEMM peak that the step's achieved GFLOP/s is compared with. Tables give medians (and the
step's p99); "engine / it" is the engine's median over that runtime's. The load average before the run is
printed: figures are only comparable on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from r2diff import _engine
from r2diff.model import data as data_io
from r2diff.model.export import load_model_file


def cpu_model() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown CPU"


def denoise_flops(cfg, batch: int) -> float:
    """2 x multiply-adds of one denoiser call (the same count as benchmarks/bench_engine.cpp)."""
    T, L, d, ff, h = cfg.motion_length, 2 * cfg.motion_length + 1, cfg.feature_dim, cfg.ff_dim, cfg.head_hidden
    layer = L * d * 3 * d + 2 * L * L * d + L * d * d + 2 * L * d * ff
    return 2.0 * batch * (cfg.num_layers * layer + T * (10 * d + 4 * d * d) + T * (4 * (d * h + h * h) + h * 10))


def summary(seconds: np.ndarray) -> tuple[float, float]:
    return float(np.median(seconds) * 1e3), float(np.percentile(seconds, 99) * 1e3)


def time_calls(fn, iterations: int, warmup: int = 10) -> np.ndarray:
    for _ in range(warmup):
        fn()
    out = np.empty(iterations)
    for i in range(iterations):
        start = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - start
    return out


class Step(torch.nn.Module):
    """The denoiser step as one graph: (F, x, n) -> epsilon."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, feature_map, x, steps):
        return self.model.model_output(feature_map, x, steps)


def gemm_peak(iterations: int = 50) -> float:
    a = torch.randn(512, 512)
    with torch.inference_mode():
        return 2 * 512**3 / float(np.median(time_calls(lambda: a @ a, iterations)))


def compare(model_path: str, threads_list: list[int], iterations: int, predict_iterations: int) -> list[dict]:
    """Rows {threads, figure, runtime, median_ms, p99_ms, gflops, peak} for one model file."""
    import onnxruntime as ort

    from r2diff.model.predict import predict
    from r2diff.model.retrieval import SteRetriever

    mf = load_model_file(model_path)
    cfg, model = mf.model.cfg, mf.model
    st = mf.selftest
    image = data_io.preprocess_images(st["rgb"][None], st["depth"][None], cfg.image_size)
    with torch.inference_mode():
        feature_map = model.encode(image)
    x = mf.index_motions[:1].clone()
    step = mf.refine_step
    steps = torch.full((1,), step, dtype=torch.long)
    flops = denoise_flops(cfg, 1)
    scheduler = mf.scheduler()

    onnx_path = Path(tempfile.mkdtemp()) / "denoise_step.onnx"
    torch.onnx.export(Step(model), (feature_map, x, steps), str(onnx_path), input_names=["feature_map", "x", "steps"],
                      output_names=["epsilon"], opset_version=17, dynamo=False)
    feeds = {"feature_map": feature_map.contiguous().numpy(), "x": x.numpy(), "steps": steps.numpy()}

    rows = []

    def add(threads, figure, runtime, seconds, gflops=None, peak=None):
        median, p99 = summary(np.asarray(seconds))
        rows.append(dict(threads=threads, figure=figure, runtime=runtime, median_ms=median, p99_ms=p99,
                         gflops=gflops, peak=peak))

    for threads in threads_list:
        torch.set_num_threads(threads)
        peak = gemm_peak()
        with torch.inference_mode():
            torch_s = time_calls(lambda: model.model_output(feature_map, x, steps), iterations)
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        session = ort.InferenceSession(str(onnx_path), options, providers=["CPUExecutionProvider"])
        onnx_s = time_calls(lambda: session.run(None, feeds), iterations)
        engine = _engine.Predictor(model_path, threads=threads, self_test=False)
        encoded = engine.encode(st["rgb"], st["depth"])
        engine_s = engine.time_denoise_step(encoded, 1, step, iterations + 10)[10:]
        for name, seconds in (("pytorch eager", torch_s), ("onnxruntime", onnx_s), ("r2diff", engine_s)):
            add(threads, "denoise step", name, seconds, flops / np.median(seconds) * 1e-9, peak * 1e-9)

        encoder_iterations = max(3, iterations // 20)
        with torch.inference_mode():
            add(threads, "encoder", "pytorch eager", time_calls(lambda: model.encode(image), encoder_iterations, warmup=2))
        add(threads, "encoder", "r2diff",
            time_calls(lambda: engine.encode(st["rgb"], st["depth"], out=encoded), encoder_iterations, warmup=2))

        for sampler, label in (("ddpm", f"predict, DDPM from n = {step}"), ("ddim", f"predict, DDIM-10 from n = {step}")) if predict_iterations else ():
            generator = torch.Generator().manual_seed(0)

            def torch_predict():
                with torch.inference_mode():
                    predict(model, image, scheduler, SteRetriever(model, mf.index_motions, mf.index_features), n=step,
                            sampler=sampler, ddim_steps=10, generator=generator)

            add(threads, label, "pytorch eager", time_calls(torch_predict, predict_iterations, warmup=1))
            predictor = _engine.Predictor(model_path, threads=threads, start_step=step,
                                          sampler=getattr(_engine.Sampler, sampler), ddim_steps=10, self_test=False)
            add(threads, label, "r2diff",
                time_calls(lambda: predictor.predict(st["rgb"], st["depth"]), predict_iterations, warmup=1))
    return rows


def table(rows: list[dict]) -> list[str]:
    """Markdown rows: one per (threads, figure, runtime), with the engine's ratio to that runtime."""
    engine = {(r["threads"], r["figure"]): r["median_ms"] for r in rows if r["runtime"] == "r2diff"}
    lines = ["| threads | figure | runtime | median ms | p99 ms | GFLOP/s | engine / it |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        gflops = f"{r['gflops']:.1f} ({r['gflops'] / r['peak']:.0%} of {r['peak']:.0f})" if r["gflops"] else ""
        ratio = engine[(r["threads"], r["figure"])] / r["median_ms"]
        lines.append(f"| {r['threads']} | {r['figure']} | {r['runtime']} | {r['median_ms']:.3f} | {r['p99_ms']:.3f} | "
                     f"{gflops} | {ratio:.2f} |")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("models", nargs="+", metavar="MODEL", help="model files (docs/model-format.md)")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="thread counts to compare (default: 1 2)")
    parser.add_argument("--iterations", type=int, default=200, help="timed denoise steps per runtime (default: %(default)s)")
    parser.add_argument("--predict-iterations", type=int, default=3,
                        help="timed whole predictions per runtime and sampler; 0 leaves the predict rows out (default: %(default)s)")
    parser.add_argument("--markdown", type=Path, help="also write the tables, machine and load to this Markdown file")
    args = parser.parse_args()
    if args.iterations < 1 or args.predict_iterations < 0:
        parser.error("--iterations must be at least 1 and --predict-iterations at least 0")

    import onnxruntime as ort

    load = os.getloadavg()
    header = [f"- CPU: {cpu_model()}, {os.cpu_count()} logical cores; load average before the run "
              f"{load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} (1 / 5 / 15 min)",
              f"- torch {torch.__version__}, onnxruntime {ort.__version__}, r2diff {_engine.__version__}, "
              f"bindings built with {_engine.simd_flags or 'the compiler default'} ({_engine.simd})",
              f"- {args.iterations} denoise steps, {args.predict_iterations} whole predictions per runtime, medians; "
              "GFLOP/s of the step against the same run's 512^3 torch matmul (the GEMM peak)"]
    print("\n".join(header))
    sections = []
    for path in args.models:
        cfg = load_model_file(path).model.cfg
        title = (f"### {Path(path).name}: preset {cfg.preset}, T = {cfg.motion_length}, d = {cfg.feature_dim}, "
                 f"{cfg.num_layers} layers, ff {cfg.ff_dim}, {cfg.image_size} px")
        lines = [title, ""] + table(compare(path, args.threads, args.iterations, args.predict_iterations))
        print("\n" + "\n".join(lines), flush=True)
        sections.append("\n".join(lines))
    if args.markdown is not None:
        command = "python benchmarks/compare.py " + " ".join(
            [*args.models, "--threads", *map(str, args.threads), "--iterations", str(args.iterations),
             "--predict-iterations", str(args.predict_iterations), "--markdown", str(args.markdown)])
        write_between_markers(args.markdown, "\n".join([f"`{command}`", "", *header, "", *sections]))
        print(f"wrote {args.markdown}")


BEGIN, END = "<!-- measured: written by benchmarks/compare.py -->", "<!-- end of measured -->"


def write_between_markers(path: Path, text: str) -> None:
    """Replaces what lies between the markers (the prose around them stays), or writes a new file."""
    old = path.read_text() if path.exists() else ""
    if BEGIN in old and END in old:
        before, rest = old.split(BEGIN, 1)
        after = rest.split(END, 1)[1]
    else:
        before, after = old + ("\n" if old and not old.endswith("\n") else ""), "\n"
    path.write_text(f"{before}{BEGIN}\n{text}\n{END}{after}")


if __name__ == "__main__":
    main()
