"""The denoiser's layers against independent references: PyTorch's own modules, hand-computed values."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from r2diff.model.config import ModelConfig, preset
from r2diff.model.network import R2DiffNetwork, TransformerLayer, position_encoding, step_embedding
from r2diff.model.ste import grid_transform, sample_features


def test_transformer_layer_equals_torch_encoder_layer():
    torch.manual_seed(0)
    ours = TransformerLayer(32, 4, 64, 1e-5)
    ref = torch.nn.TransformerEncoderLayer(32, 4, 64, dropout=0.0, activation="gelu", batch_first=True, norm_first=False)
    missing, unexpected = ref.load_state_dict(ours.state_dict(), strict=True)
    assert not missing and not unexpected
    ref.eval()
    x = torch.randn(3, 11, 32)
    torch.testing.assert_close(ours(x), ref(x), atol=1e-5, rtol=1e-5)


def test_step_embedding_by_hand():
    dim = 8  # half = 4, w_i = exp(-i ln(5000) / 3)
    n = 7.0
    w = [math.exp(-i * math.log(5000.0) / 3) for i in range(4)]
    expected = [math.sin(n * wi) for wi in w] + [math.cos(n * wi) for wi in w]
    got = step_embedding(torch.tensor([7]), dim, 5000.0)[0]
    np.testing.assert_allclose(got.numpy(), expected, atol=1e-7)


def test_position_encoding_by_hand():
    pe = position_encoding(5, 6, 10000.0)
    p = 3
    v = [math.exp(-2 * i * math.log(10000.0) / 6) for i in range(3)]
    expected = [f(p * vi) for vi in v for f in (math.sin, math.cos)]  # interleaved sin, cos
    np.testing.assert_allclose(pe[p].numpy(), expected, atol=1e-7)
    np.testing.assert_allclose(pe[0].numpy(), [0, 1, 0, 1, 0, 1], atol=0)


def test_ste_samples_pixel_centres_and_midpoints():
    torch.manual_seed(1)
    fmap = torch.randn(1, 3, 5, 7)
    # column 2 of 7 -> gx = 2/6*2-1; row 4 of 5 -> gy = +1
    grid = torch.tensor([[[2 / 6 * 2 - 1, 1.0], [(2.5) / 6 * 2 - 1, (1.5) / 4 * 2 - 1]]])
    got = sample_features(fmap, grid)[0]
    torch.testing.assert_close(got[0], fmap[0, :, 4, 2])
    mid = (fmap[0, :, 1, 2] + fmap[0, :, 1, 3] + fmap[0, :, 2, 2] + fmap[0, :, 2, 3]) / 4
    torch.testing.assert_close(got[1], mid)


def test_ste_fades_to_zero_outside():
    fmap = torch.ones(1, 2, 4, 4)
    half_out = torch.tensor([[[1.0 + 2.0 / 3 / 2, 0.0]]])  # half a pixel beyond the last column centre
    torch.testing.assert_close(sample_features(fmap, half_out)[0, 0], torch.full((2,), 0.5))
    far = torch.tensor([[[3.0, 0.0]]])
    torch.testing.assert_close(sample_features(fmap, far)[0, 0], torch.zeros(2))


def test_grid_transform_tracks_box_downsampling():
    # A linear ramp over the stored columns stays a ramp when box-averaged; sampling the network image at the
    # grid of a stored pixel must give back that pixel's ramp value.
    stored, net = 32, 16
    ramp = torch.arange(stored, dtype=torch.float64).repeat(stored, 1)[None, None]  # value = column index u
    small = F.avg_pool2d(ramp, 2)
    uv_min, uv_max = np.array([3.0, 5.0]), np.array([27.0, 20.0])
    scale, offset = grid_transform(uv_min, uv_max, stored, net)
    u_pix = np.array([4.0, 10.5, 26.0])
    x_norm = 2 * (u_pix - uv_min[0]) / (uv_max[0] - uv_min[0]) - 1
    gx = scale[0] * x_norm + offset[0]
    grid = torch.tensor(np.stack([gx, np.zeros(3)], -1))[None]
    got = sample_features(small, grid)[0, :, 0].numpy()
    np.testing.assert_allclose(got, u_pix, atol=1e-9)
    with pytest.raises(ValueError, match="multiple"):
        grid_transform(uv_min, uv_max, 30, 16)


def _small_cfg(**kw) -> ModelConfig:
    base = dict(image_size=32, dims=(8, 16, 32, 64), enc_depths=(1, 1, 1, 1), dec_depths=(1, 1, 1), feature_dim=16,
                num_layers=2, num_heads=2, ff_dim=32, motion_length=6, drop_path_rate=0.0)
    base.update(kw)
    return preset("cpu", **base)


def test_denoiser_shapes_and_one_encoding_for_many_motions():
    torch.manual_seed(2)
    cfg = _small_cfg()
    model = R2DiffNetwork(cfg).eval()
    image = torch.randn(1, 4, 32, 32)
    motions = torch.rand(5, 6, 10) * 2 - 1
    steps = torch.tensor([1, 2, 3, 4, 5])
    with torch.no_grad():
        fmap = model.encode(image)
        assert fmap.shape == (1, 16, 32, 32)
        batched = model.model_output(fmap, motions, steps)
        single = torch.cat([model(image, motions[i : i + 1], steps[i : i + 1]) for i in range(5)])
    assert batched.shape == (5, 6, 10)
    torch.testing.assert_close(batched, single, atol=1e-5, rtol=1e-5)


def test_denoiser_rejects_wrong_shapes():
    model = R2DiffNetwork(_small_cfg())
    with pytest.raises(ValueError, match="expected images"):
        model.encode(torch.zeros(1, 3, 32, 32))
    with pytest.raises(ValueError, match="expected motions"):
        model(torch.zeros(1, 4, 32, 32), torch.zeros(1, 7, 10), torch.tensor([1]))


def test_noise_is_a_residual_of_the_motion():
    # With the last head layer zeroed (weights, bias, PReLU input 0 -> 0) the prediction is the input motion.
    model = R2DiffNetwork(_small_cfg()).eval()
    with torch.no_grad():
        for head in model.predictor.heads.values():
            head[4].linear.weight.zero_()
            head[4].linear.bias.zero_()
        motion = torch.randn(2, 6, 10)
        torch.testing.assert_close(model(torch.randn(2, 4, 32, 32), motion, torch.tensor([3, 9])), motion)


def test_paper_preset_has_the_authors_sizes():
    cfg = preset("paper")
    model = R2DiffNetwork(cfg)
    assert cfg.dims == (96, 192, 384, 768) and cfg.enc_depths == (3, 3, 9, 3) and cfg.dec_depths == (3, 3, 3)
    assert (cfg.feature_dim, cfg.num_layers, cfg.num_heads, cfg.ff_dim, cfg.image_size) == (128, 8, 4, 1024, 256)
    sd = model.state_dict()
    assert sd["dec.last_upsample.0.weight"].shape == (96, 128, 4, 4)
    assert sd["predictor.motion_embed.2.weight"].shape == (256, 128)
    assert sd["predictor.heads.rotation.4.linear.weight"].shape == (6, 64)
    assert sd["predictor.layers.7.linear1.weight"].shape == (1024, 128)
    assert len([k for k in sd if k.startswith("enc.stages.2.") and k.endswith("dwconv.weight")]) == 9


def test_config_json_round_trip_and_errors():
    cfg = preset("cpu", motion_length=50)
    assert ModelConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(ValueError, match="unknown keys"):
        ModelConfig.from_dict({**cfg.to_dict(), "bogus": 1})
    with pytest.raises(ValueError, match="multiple of 32"):
        preset("cpu", image_size=48)
    with pytest.raises(ValueError, match="unknown preset"):
        preset("gpu")


def test_patch_conv_transpose_equals_torch_conv_transpose():
    from r2diff.model.encoder import PatchConvTranspose2d

    torch.manual_seed(3)
    ours = PatchConvTranspose2d(5, 7, 4)
    ref = torch.nn.ConvTranspose2d(5, 7, 4, stride=4)
    ref.load_state_dict(ours.state_dict())
    x = torch.randn(2, 5, 3, 6)
    torch.testing.assert_close(ours(x), ref(x), atol=1e-5, rtol=1e-5)


def test_training_path_equals_dense_feature_map_path():
    # forward() samples the last transposed conv only at the STE points; model_output(encode()) builds all of F.
    torch.manual_seed(4)
    model = R2DiffNetwork(_small_cfg()).eval()
    model.set_grid_transform([1.1, 0.9], [0.05, -0.1])  # some points fall outside the image (zero padding)
    image = torch.randn(3, 4, 32, 32)
    motion = torch.rand(3, 6, 10) * 2.2 - 1.1
    steps = torch.tensor([1, 50, 999])
    with torch.no_grad():
        dense = model.model_output(model.encode(image), motion, steps)
        sparse = model(image, motion, steps)
    torch.testing.assert_close(sparse, dense, atol=1e-5, rtol=1e-5)
    from r2diff.model.ste import sample_patch_expanded

    coarse = model.dec.coarse(model.enc(image))
    last = model.dec.last_upsample[0]
    grid = motion[..., :2] * model.grid_scale + model.grid_offset
    with torch.no_grad():
        torch.testing.assert_close(sample_patch_expanded(coarse, last.weight, last.bias, grid),
                                   sample_features(last(coarse), grid), atol=1e-6, rtol=1e-5)


def test_centred_images_and_residual_of_each_prediction_type():
    from r2diff.model.scheduler import Scheduler
    from r2diff.schedule import linear_schedule

    torch.manual_seed(3)
    cfg = preset("cpu", image_size=32, dims=(8, 16, 32, 64), feature_dim=16, num_layers=1, num_heads=2, ff_dim=32,
                 motion_length=6)
    plain = R2DiffNetwork(cfg).eval()
    centred = R2DiffNetwork(cfg.replace(center_image=True))
    centred.load_state_dict({**centred.state_dict(), **plain.state_dict()})
    images = torch.rand(5, 4, 32, 32)
    centred.set_image_mean(images)
    torch.testing.assert_close(centred.image_mean, images.mean(dim=0))
    # A centred network sees image - mean: the mean image itself encodes as the plain network's zero image.
    with torch.no_grad():
        torch.testing.assert_close(centred.encode(images.mean(dim=0, keepdim=True)), plain.encode(torch.zeros(1, 4, 32, 32)))
    # r_n x_n + heads: the heads are the same weights, so outputs differ by exactly (r_n - 1) x_n.
    schedule = linear_schedule(20)
    x, steps = torch.randn(2, 6, 10), torch.tensor([3, 17])
    with torch.no_grad():
        fmap = plain.encode(images[:1])
        eps = plain.model_output(fmap, x, steps)
        for kind in ("sample", "v_prediction"):
            other = R2DiffNetwork(cfg.replace(prediction_type=kind)).use_scheduler(Scheduler(schedule, kind)).eval()
            other.load_state_dict(plain.state_dict())
            r = torch.from_numpy(Scheduler(schedule, kind).residual_scale_table()).to(torch.float32)[steps][:, None, None]
            torch.testing.assert_close(other.model_output(fmap, x, steps) - eps, (r - 1) * x, atol=1e-5, rtol=1e-5)
        with pytest.raises(RuntimeError, match="use_scheduler"):
            R2DiffNetwork(cfg.replace(prediction_type="sample")).model_output(fmap, x, steps)


def test_motion_convolution_adds_the_neighbouring_states_to_the_motion_tokens():
    torch.manual_seed(4)
    cfg = preset("cpu", image_size=32, dims=(8, 16, 32, 64), feature_dim=16, num_layers=1, num_heads=2, ff_dim=32,
                 motion_length=7, motion_basis=0)
    plain = R2DiffNetwork(cfg).eval()
    conv = R2DiffNetwork(cfg.replace(motion_conv_kernel=5)).eval()
    conv.load_state_dict({**conv.state_dict(), **plain.state_dict()})
    tokens = {}
    for name, net in (("plain", plain), ("conv", conv)):
        net.predictor.layers[0].register_forward_pre_hook(lambda m, i, name=name: tokens.__setitem__(name, i[0]))
    image, x, steps = torch.rand(1, 4, 32, 32), torch.randn(2, 7, 10), torch.tensor([2, 9])
    with torch.no_grad():
        fmap = plain.encode(image)
        plain.model_output(fmap, x, steps)
        conv.model_output(fmap, x, steps)
    # Written out tap by tap, zero beyond the motion's ends: token t gains b + sum_j W[:, :, j] x[t + j - 2].
    weight, bias = conv.predictor.motion_conv.weight.detach(), conv.predictor.motion_conv.bias.detach()
    added = torch.zeros(2, 7, 16)
    for t in range(7):
        added[:, t] = bias
        for j in range(5):
            if 0 <= t + j - 2 < 7:
                added[:, t] += x[:, t + j - 2] @ weight[:, :, j].T
    torch.testing.assert_close(tokens["conv"][:, :7] - tokens["plain"][:, :7], added, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(tokens["conv"][:, 7:], tokens["plain"][:, 7:])  # step and image tokens untouched
    with pytest.raises(ValueError, match="odd"):
        cfg.replace(motion_conv_kernel=4)


def test_mid_preset_is_the_cpu_preset_with_a_larger_transformer():
    cpu, mid = preset("cpu").to_dict(), preset("mid").to_dict()
    changed = {k for k in cpu if cpu[k] != mid[k]}
    assert changed == {"preset", "notes", "feature_dim", "num_layers", "ff_dim"}
    assert (mid["feature_dim"], mid["num_layers"], mid["ff_dim"]) == (64, 4, 256)
    net = R2DiffNetwork(preset("mid", motion_length=100)).eval()
    with torch.no_grad():
        out = net(torch.rand(2, 4, 64, 64), torch.rand(2, 100, 10), torch.tensor([1, 500]))
    assert out.shape == (2, 100, 10)
