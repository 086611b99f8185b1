"""One denoise step of the same model file in PyTorch eager, ONNX Runtime and the r2diff engine, side by side.

  python benchmarks/compare.py MODEL.safetensors [--threads 1 2] [--batch 1] [--iterations 200]

Each runtime gets the same feature map, motion and step, the same thread count, and is timed over
`--iterations` calls after a warm-up; the table gives medians, p99 and the engine's ratio to each. The
engine is timed in C++ through its bindings (no Python in the loop); PyTorch in inference mode; ONNX
Runtime on the denoiser step exported with torch.onnx (TorchScript exporter, opset 17). A large matmul
in PyTorch gives the GEMM peak that the step's achieved GFLOP/s is compared with.
"""

from __future__ import annotations

import argparse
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", help="model file (docs/model-format.md)")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="thread counts to compare (default: 1 2)")
    parser.add_argument("--batch", type=int, default=1, help="motions per denoiser call (default: %(default)s)")
    parser.add_argument("--iterations", type=int, default=200, help="timed calls per runtime (default: %(default)s)")
    args = parser.parse_args()

    import onnxruntime as ort

    mf = load_model_file(args.model)
    cfg, model = mf.model.cfg, mf.model
    st = mf.selftest
    image = data_io.preprocess_images(st["rgb"][None], st["depth"][None], cfg.image_size)
    with torch.inference_mode():
        feature_map = model.encode(image)
    x = mf.index_motions[: args.batch].clone()
    if x.shape[0] < args.batch:
        x = x.repeat((args.batch + x.shape[0] - 1) // x.shape[0], 1, 1)[: args.batch]
    step = mf.refine_step
    steps = torch.full((args.batch,), step, dtype=torch.long)
    flops = denoise_flops(cfg, args.batch)

    onnx_path = Path(tempfile.mkdtemp()) / "denoise_step.onnx"
    torch.onnx.export(Step(model), (feature_map.expand(args.batch, -1, -1, -1), x, steps), str(onnx_path),
                      input_names=["feature_map", "x", "steps"], output_names=["epsilon"], opset_version=17,
                      dynamo=False)
    feeds = {"feature_map": feature_map.expand(args.batch, -1, -1, -1).contiguous().numpy(), "x": x.numpy(),
             "steps": steps.numpy()}

    print(f"denoise step, model {args.model} (preset {cfg.preset}, T = {cfg.motion_length}, d = {cfg.feature_dim}, "
          f"{cfg.num_layers} layers), batch {args.batch}, {args.iterations} calls")
    print(f"CPU: {cpu_model()}; torch {torch.__version__}, onnxruntime {ort.__version__}, r2diff {_engine.__version__}")
    header = f"{'threads':>7} {'runtime':<13} {'median ms':>10} {'p99 ms':>8} {'GFLOP/s':>8} {'engine / it':>12}"
    print(header)
    for threads in args.threads:
        torch.set_num_threads(threads)
        with torch.inference_mode():
            torch_s = time_calls(lambda: model.model_output(feature_map, x, steps), args.iterations)
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        session = ort.InferenceSession(str(onnx_path), options, providers=["CPUExecutionProvider"])
        onnx_s = time_calls(lambda: session.run(None, feeds), args.iterations)
        engine = _engine.Predictor(args.model, threads=threads, top_k=args.batch, self_test=False)
        engine.encode(st["rgb"], st["depth"])
        engine_s = engine.time_denoise_step(args.batch, step, args.iterations + 10)[10:]
        engine_median = np.median(engine_s)
        for name, seconds in (("pytorch eager", torch_s), ("onnxruntime", onnx_s), ("r2diff", engine_s)):
            median, p99 = summary(seconds)
            ratio = engine_median / np.median(seconds)
            print(f"{threads:>7} {name:<13} {median:>10.3f} {p99:>8.3f} {flops / np.median(seconds) * 1e-9:>8.2f} {ratio:>12.2f}")
        a = torch.randn(512, 512)
        with torch.inference_mode():
            peak = 2 * 512**3 / np.median(time_calls(lambda: a @ a, 50))
        print(f"{threads:>7} {'GEMM peak':<13} (torch 512^3 matmul) {peak * 1e-9:.1f} GFLOP/s; "
              f"r2diff step achieves {flops / engine_median / peak:.1%} of it")


if __name__ == "__main__":
    main()
