"""The engine through its Python bindings, against the PyTorch reference on the golden model."""

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file

from r2diff import _engine
from r2diff.model.golden import write_golden


@pytest.fixture(scope="module")
def golden(tmp_path_factory):
    directory = tmp_path_factory.mktemp("golden")
    write_golden(str(directory))
    return directory


def test_predict_returns_consistent_motions(golden):
    layers = load_file(str(golden / "layers_f32.safetensors"))
    predictor = _engine.Predictor(str(golden / "model.safetensors"), top_k=2, seed=3)
    out = predictor.predict(layers["input.rgb"], layers["input.depth"])
    T = predictor.motion_length
    assert out["normalised"].shape == (2, T, 10)
    assert out["position"].shape == (2, T, 3) and out["quaternion"].shape == (2, T, 4)
    assert out["retrieved"][0] == layers["e2e.retrieved"][0]
    np.testing.assert_allclose(np.linalg.norm(out["quaternion"], axis=-1), 1.0, atol=1e-12)
    again = predictor.predict(layers["input.rgb"], layers["input.depth"])
    np.testing.assert_array_equal(out["normalised"], again["normalised"])


def test_refine_with_injected_noise_equals_pytorch(golden):
    layers = load_file(str(golden / "layers_f32.safetensors"))
    predictor = _engine.Predictor(str(golden / "model.safetensors"))
    image = predictor.encode(layers["input.rgb"], layers["input.depth"])
    indices, distances = predictor.retrieve(image, 3)
    np.testing.assert_allclose(distances, np.sort(layers["e2e.distances"])[:3], rtol=1e-5)
    start = layers["e2e.index_motions"][indices[:1]]
    n = layers["e2e.noise"].shape[0] - 1
    motion = predictor.refine(image, start, layers["e2e.noise"][:, None], n)
    assert np.abs(motion[0] - layers["e2e.output"]).max() <= 1e-4


def test_each_stage_works_on_the_encoded_image_it_is_given(golden):
    """The caller owns each encoded image: encoding a second image changes nothing of the first's retrieval or
    refinement, and encode(out=) writes into an image it returned earlier."""
    layers = load_file(str(golden / "layers_f32.safetensors"))
    predictor = _engine.Predictor(str(golden / "model.safetensors"))
    first = predictor.encode(layers["input.rgb"], layers["input.depth"])
    assert first.feature_map.shape == (first.side, first.side, first.channels)
    start = layers["e2e.index_motions"][[int(layers["e2e.retrieved"][0])]]
    noise = layers["e2e.noise"][:, None]
    n = noise.shape[0] - 1
    before = (predictor.retrieve(first, 3), predictor.refine(first, start, noise, n))
    other = predictor.encode(np.ascontiguousarray(layers["input.rgb"][::-1]), np.ascontiguousarray(layers["input.depth"][::-1]))
    assert np.abs(other.feature_map - first.feature_map).max() > 1e-3  # really another image
    assert not np.array_equal(predictor.refine(other, start, noise, n), before[1])
    after = (predictor.retrieve(first, 3), predictor.refine(first, start, noise, n))
    np.testing.assert_array_equal(before[0][0], after[0][0])
    np.testing.assert_array_equal(before[0][1], after[0][1])
    np.testing.assert_array_equal(before[1], after[1])
    np.testing.assert_allclose(after[1][0], layers["e2e.output"], atol=1e-4)
    assert predictor.encode(layers["input.rgb"], layers["input.depth"], out=other) is other
    np.testing.assert_array_equal(other.feature_map, first.feature_map)


def test_bad_input_raises_value_error(golden):
    layers = load_file(str(golden / "layers_f32.safetensors"))
    predictor = _engine.Predictor(str(golden / "model.safetensors"))
    depth = layers["input.depth"].copy()
    depth[3, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        predictor.predict(layers["input.rgb"], depth)
    with pytest.raises(ValueError, match="size"):
        predictor.predict(layers["input.rgb"][:-1], layers["input.depth"][:-1])


def test_corrupt_model_file_raises_engine_error(tmp_path):
    path = tmp_path / "broken.safetensors"
    path.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all")
    with pytest.raises(_engine.EngineError, match="not valid JSON"):
        _engine.Predictor(str(path))


def test_float16_index_keeps_the_separated_top1(golden):
    layers = load_file(str(golden / "layers_f32.safetensors"))
    full = _engine.Predictor(str(golden / "model.safetensors"))
    half = _engine.Predictor(str(golden / "model.safetensors"), index_precision=_engine.IndexPrecision.float16)
    out32 = full.predict(layers["input.rgb"], layers["input.depth"])
    out16 = half.predict(layers["input.rgb"], layers["input.depth"])
    assert out16["retrieved"][0] == out32["retrieved"][0] == layers["e2e.retrieved"][0]
    assert out16["distances"][0] != out32["distances"][0]  # the features really were rounded
    np.testing.assert_allclose(out16["distances"], out32["distances"], rtol=1e-2)
    with pytest.raises(TypeError):
        _engine.Predictor(str(golden / "model.safetensors"), index_precision="float16")


@pytest.mark.parametrize("sampler", ["ddpm", "ddim"])
def test_eval_refinement_of_both_engines_agrees(golden, sampler):
    """`r2diff eval`'s refine through the bindings and through PyTorch, same start, noise and sampler."""
    from r2diff.evaluation.methods import Query, open_diffusion_model

    layers = load_file(str(golden / "layers_f32.safetensors"))
    engines = {name: open_diffusion_model(str(golden / "model.safetensors"), name) for name in ("cpp", "torch")}
    start = torch.from_numpy(layers["e2e.index_motions"][0])
    query = Query(layers["input.rgb"], layers["input.depth"], np.zeros(start.shape), seed=0)
    n = engines["cpp"].refine_step
    noise = torch.randn((n + 1, 1, *start.shape), generator=torch.Generator().manual_seed(5))
    motions = {}
    for name, model in engines.items():
        motions[name] = model.refine(model.encode(query), start, n, noise, sampler, ddim_steps=4)
    assert np.abs(motions["cpp"] - motions["torch"]).max() <= 1e-4
    assert np.abs(motions["cpp"] - start.numpy()).max() > 1e-3  # the start really was refined
    with pytest.raises(ValueError, match="exceeds the start step"):
        engines["cpp"].refine(engines["cpp"].encode(query), start, 2, noise[:3], "ddim", ddim_steps=4)


def test_stage_calls_run_on_the_predictors_threads_and_agree_with_one(golden):
    """encode / retrieve / refine install the predictor's pool (as predict does): two threads give the
    one-thread results bit for bit."""
    layers = load_file(str(golden / "layers_f32.safetensors"))
    results = []
    for threads in (1, 2):
        predictor = _engine.Predictor(str(golden / "model.safetensors"), threads=threads, top_k=2)
        image = predictor.encode(layers["input.rgb"], layers["input.depth"])
        indices, distances = predictor.retrieve(image, 2)
        start = layers["e2e.index_motions"][indices]
        noise = np.repeat(layers["e2e.noise"][:, None], 2, axis=1)
        motion = predictor.refine(image, start, noise, layers["e2e.noise"].shape[0] - 1)
        steps = predictor.time_denoise_step(image, 2, 3, 2)
        assert steps.shape == (2,) and np.all(steps > 0)
        results.append((indices, distances, motion))
    for one, two in zip(*results):
        np.testing.assert_array_equal(one, two)


def cpu_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo") as f:
            return next((set(line.split(":", 1)[1].split()) for line in f if line.startswith("flags")), set())
    except OSError:
        return set()


@pytest.mark.skipif("-march=native" not in _engine.simd_flags, reason="bindings built without -march=native")
def test_native_bindings_use_the_cpus_vector_units():
    # A native build is compiled for every vector extension this CPU has (the kernel's own report), and
    # reports it: a portable build would lack them, an AVX2 build that said "AVX" would hide them.
    flags = cpu_flags()
    if not flags:
        pytest.skip("no /proc/cpuinfo flags on this system")
    expected = [name for flag, name in (("avx512f", "AVX512F"), ("fma", "FMA"), ("avx2", "AVX2"), ("avx", "AVX"))
                if flag in flags]
    reported = _engine.simd.split(", ")
    assert all(name in reported for name in expected), f"CPU has {expected}, bindings report {_engine.simd}"


@pytest.mark.parametrize("rgb_dtype, depth_dtype, error, message", [
    (np.float64, np.float32, TypeError, "rgb must be a numpy uint8 array"),  # an image in [0, 1]
    (np.bool_, np.float32, TypeError, "rgb must be a numpy uint8 array"),
    (np.int16, np.float32, TypeError, "rgb must be a numpy uint8 array"),
    (np.uint8, np.int32, TypeError, "depth (metres) must be a numpy float32 or float64 array"),
    (np.uint8, np.uint16, TypeError, "depth (metres) must be a numpy float32 or float64 array"),
])
def test_bindings_refuse_other_dtypes_instead_of_casting_them(golden, rgb_dtype, depth_dtype, error, message):
    layers = load_file(str(golden / "layers_f32.safetensors"))
    predictor = _engine.Predictor(str(golden / "model.safetensors"))
    rgb = layers["input.rgb"].astype(rgb_dtype) / (255 if rgb_dtype is np.float64 else 1)
    depth = layers["input.depth"].astype(depth_dtype)
    for call in (predictor.predict, predictor.encode):
        with pytest.raises(error, match=message.replace("(", r"\(").replace(")", r"\)")):
            call(rgb.astype(rgb_dtype), depth)
    with pytest.raises(TypeError, match="rgb must be a numpy uint8 array"):
        predictor.predict(layers["input.rgb"].tolist(), layers["input.depth"])


def test_float64_depth_in_metres_gives_the_float32_prediction(golden):
    layers = load_file(str(golden / "layers_f32.safetensors"))
    predictor = _engine.Predictor(str(golden / "model.safetensors"))
    a = predictor.predict(layers["input.rgb"], layers["input.depth"])
    b = predictor.predict(layers["input.rgb"], layers["input.depth"].astype(np.float64))
    np.testing.assert_array_equal(a["normalised"], b["normalised"])


def test_top_k_is_checked_before_anything_is_allocated(golden):
    with pytest.raises(_engine.EngineError, match=r"outside 1\.\.J"):
        _engine.Predictor(str(golden / "model.safetensors"), top_k=10**9)


def test_refine_refuses_integer_noise(golden):
    layers = load_file(str(golden / "layers_f32.safetensors"))
    predictor = _engine.Predictor(str(golden / "model.safetensors"))
    image = predictor.encode(layers["input.rgb"], layers["input.depth"])
    noise = layers["e2e.noise"][:, None]
    with pytest.raises(TypeError, match="noise must be a numpy float32 or float64 array"):
        predictor.refine(image, None, noise.astype(np.int32), predictor.steps)


def test_any_array_is_predicted_or_refused_with_a_named_error(golden):
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st
    from hypothesis.extra import numpy as hnp

    layers = load_file(str(golden / "layers_f32.safetensors"))
    predictor = _engine.Predictor(str(golden / "model.safetensors"))
    size = layers["input.rgb"].shape[0]
    dtypes = st.sampled_from([np.uint8, np.int8, np.int32, np.uint16, np.float32, np.float64, np.bool_])
    shapes = st.sampled_from([(size, size, 3), (size, size), (size, size, 4), (size - 1, size, 3), (3,), ()])

    @settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(rgb=hnp.arrays(dtypes, shapes), depth=hnp.arrays(dtypes, shapes))
    def check(rgb, depth):
        try:
            out = predictor.predict(rgb, depth)
        except (TypeError, ValueError) as err:
            assert str(err), "an error without a message"
            return
        # Accepted only as documented: uint8 colour and float metres of the model's size, all finite and in range.
        assert rgb.dtype == np.uint8 and rgb.shape == (size, size, 3)
        assert depth.dtype in (np.float32, np.float64) and depth.shape == (size, size)
        assert np.isfinite(out["normalised"]).all()

    check()
