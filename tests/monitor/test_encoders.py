"""Frozen dense encoders (monitor/encoders.py): shapes, determinism, the projection + channel
normalisation, the real pretrained EfficientNet-Lite0 weights, and the DINOv3 loader."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from monitor.encoders import (
    GRID,
    LATENT_CHANNELS,
    DinoV3Encoder,
    EncoderError,
    EncoderSpec,
    channel_normalize,
    encoder_from_spec,
    make_encoder,
    preprocess,
    random_projection,
)

torch.set_num_threads(2)


def scene(h: int, w: int, seed: int) -> np.ndarray:
    """A structured RGB test image: textured table, a few coloured boxes and discs."""
    rng = np.random.default_rng(seed)
    img = np.full((h, w, 3), (150, 130, 110), np.uint8)
    img = cv2.add(img, rng.integers(0, 25, (h, w, 3), dtype=np.uint8))
    for _ in range(6):
        x0, y0 = int(rng.integers(0, w - 40)), int(rng.integers(0, h - 40))
        x1, y1 = x0 + int(rng.integers(20, w // 3)), y0 + int(rng.integers(20, h // 3))
        color = tuple(int(c) for c in rng.integers(0, 255, 3))
        if rng.random() < 0.5:
            cv2.rectangle(img, (x0, y0), (x1, y1), color, -1)
        else:
            cv2.circle(img, (x0, y0), int(rng.integers(10, h // 6)), color, -1)
    return img


@pytest.fixture(scope="module")
def effnet():
    return make_encoder("effnet")


@pytest.fixture(scope="module")
def images():
    return {
        "top": np.stack([scene(480, 640, 0), scene(480, 640, 1)]),
        "wrist": np.stack([scene(240, 320, 2), scene(240, 320, 3)]),
    }


def test_shapes_and_finite_for_top_and_wrist_sizes(effnet, images):
    for key in ("top", "wrist"):
        z = effnet.encode(images[key])
        assert z.shape == (2, LATENT_CHANNELS, GRID, GRID)
        assert z.dtype == np.float32
        assert np.isfinite(z).all()
    mixed = effnet.encode([images["top"][0], images["wrist"][0]])
    assert mixed.shape == (2, LATENT_CHANNELS, GRID, GRID)
    np.testing.assert_allclose(mixed[0], effnet.encode(images["top"][:1])[0], atol=1e-5)


def test_effnet_is_the_truncated_stride16_network(effnet):
    assert effnet.name == "efficientnet-lite0/s16"
    assert effnet.raw_channels == 112
    assert len(effnet.blocks) == 11
    raw = effnet.raw_features(np.stack([scene(256, 256, 5)]))
    assert raw.shape == (1, 112, GRID, GRID)
    assert np.isfinite(raw).all() and raw.std() > 0.1


def test_deterministic_and_seeded_projection(effnet, images):
    a = effnet.encode(images["top"])
    b = effnet.encode(images["top"])
    np.testing.assert_array_equal(a, b)
    other = make_encoder("effnet", seed=0)
    np.testing.assert_array_equal(other.projection.numpy(), effnet.projection.numpy())
    np.testing.assert_array_equal(other.encode(images["top"]), a)
    reseeded = make_encoder("effnet", seed=1)
    assert not np.allclose(reseeded.projection.numpy(), effnet.projection.numpy())
    assert reseeded.spec().digest() != effnet.spec().digest()
    np.testing.assert_array_equal(random_projection(112, 128, 0), effnet.projection.numpy())
    p = random_projection(768, 128, 3)
    assert p.shape == (128, 768)
    assert abs(float((p**2).sum(axis=1).mean()) - 1.0) < 0.1  # N(0,1)/sqrt(raw): unit-norm rows


def test_per_patch_channel_normalisation(effnet, images):
    z = effnet.encode(images["wrist"])
    np.testing.assert_allclose(z.mean(axis=1), 0.0, atol=1e-4)
    np.testing.assert_allclose(z.std(axis=1), 1.0, atol=1e-3)
    x = torch.randn(3, 128, 4, 4) * 7 + 2
    y = channel_normalize(x)
    assert torch.allclose(y.mean(1), torch.zeros(3, 4, 4), atol=1e-5)
    assert torch.allclose(y.std(1, unbiased=False), torch.ones(3, 4, 4), atol=1e-4)


def test_pretrained_weights_are_loaded_not_init(effnet, images):
    """The fused inference form (BatchNorm folded into the convolutions) computes what the
    library network computes with the released weights — and not what a fresh one does."""
    from efficientnet_lite_pytorch import EfficientNet

    from monitor.encoders import effnet_weights_path, preprocess

    spec = effnet.spec()
    assert spec.weights_id.startswith("sha256:57934424")  # the released lite0 file
    assert not any(p.requires_grad for p in effnet.module.parameters())
    x = preprocess(images["top"][:1])

    def reference(net):
        net.eval()
        with torch.inference_mode():
            r = net._swish(net._bn0(net._conv_stem(x)))
            for block in net._blocks[:11]:
                r = block(r)
        return r

    released = EfficientNet.from_name("efficientnet-lite0", image_size=256)
    released.load_state_dict(
        torch.load(effnet_weights_path(), map_location="cpu", weights_only=True)
    )
    torch.manual_seed(0)
    fresh = EfficientNet.from_name("efficientnet-lite0", image_size=256)
    with torch.inference_mode():
        ours = effnet._features(x)
    want = reference(released)
    assert torch.allclose(ours, want, atol=1e-3 * float(want.abs().max()))
    assert not torch.allclose(ours, reference(fresh), atol=0.1)


def test_different_images_give_different_latents(effnet, images):
    z = effnet.encode(images["top"])
    diff = np.abs(z[0] - z[1]).mean()
    assert diff > 0.1
    # a local change moves the patches where it happened more than the others
    a = scene(480, 640, 7)
    b = a.copy()
    cv2.rectangle(b, (0, 0), (159, 119), (20, 200, 20), -1)  # top-left 1/4 × 1/4 of the image
    za, zb = effnet.encode(np.stack([a, b]))
    per_patch = np.abs(za - zb).mean(axis=0)
    assert per_patch[:4, :4].mean() > 3 * per_patch[8:, 8:].mean()


def test_effnet_shallow_shape(images):
    enc = make_encoder("effnet-shallow")
    assert enc.name == "efficientnet-lite0/s8-shallow"
    assert enc.raw_channels == 40
    z = enc.encode(images["top"])
    assert z.shape == (2, LATENT_CHANNELS, GRID, GRID)
    assert np.isfinite(z).all()
    np.testing.assert_allclose(z.std(axis=1), 1.0, atol=1e-3)


def test_spec_round_trip_rebuilds_identically(effnet, images):
    spec = effnet.spec()
    d = json.loads(json.dumps(spec.to_dict()))
    assert EncoderSpec.from_dict(d) == spec
    rebuilt = encoder_from_spec(d)
    np.testing.assert_array_equal(rebuilt.encode(images["wrist"]), effnet.encode(images["wrist"]))
    # a checkpoint's saved matrix wins over the seed (guards against another numpy's stream)
    saved = random_projection(112, 128, seed=9)
    forced = encoder_from_spec(d, projection=saved)
    np.testing.assert_array_equal(forced.projection.numpy(), saved)
    with pytest.raises(EncoderError, match="does not fit"):
        encoder_from_spec(d, projection=np.zeros((128, 40), np.float32))


def test_bad_inputs_and_names_fail_clearly(effnet):
    with pytest.raises(EncoderError, match="None"):
        effnet.encode([scene(240, 320, 0), None])
    with pytest.raises(EncoderError, match="batch"):
        effnet.encode(scene(240, 320, 0))
    with pytest.raises(EncoderError, match="uint8"):
        effnet.encode(np.zeros((1, 32, 32, 3), np.float32))
    with pytest.raises(EncoderError, match="unknown encoder"):
        make_encoder("resnet18")
    with pytest.raises(EncoderError, match="weights="):
        make_encoder("dinov3")
    x = preprocess([scene(240, 320, 0)])
    assert x.shape == (1, 3, 256, 256) and x.dtype == torch.float32


# --------------------------------------------------------------------------- DINOv3


def _tiny_dinov3(folder, registers: int = 4) -> None:
    from transformers import DINOv3ViTConfig, DINOv3ViTModel

    torch.manual_seed(0)
    cfg = DINOv3ViTConfig(
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
        patch_size=16,
        image_size=256,
        num_register_tokens=registers,
    )
    DINOv3ViTModel(cfg).save_pretrained(folder)


def test_dinov3_tiny_random_round_trip(tmp_path, images):
    folder = tmp_path / "dinov3-tiny"
    _tiny_dinov3(folder)
    enc = DinoV3Encoder(folder, seed=0)
    assert enc.raw_channels == 32
    assert enc.kind == "dinov3"
    assert enc.name.startswith("dinov3-")
    z = enc.encode(images["top"])
    assert z.shape == (2, LATENT_CHANNELS, GRID, GRID)
    assert np.isfinite(z).all()
    np.testing.assert_allclose(z.std(axis=1), 1.0, atol=1e-3)
    raw = enc.raw_features(images["top"][:1])
    assert raw.shape == (1, 32, GRID, GRID)
    # the patch tokens, not the CLS/register tokens, make the grid
    with torch.inference_mode():
        hidden = enc.model(pixel_values=preprocess(images["top"][:1])).last_hidden_state
    assert hidden.shape[1] == 1 + 4 + GRID * GRID
    np.testing.assert_allclose(raw[0, :, 0, 0], hidden[0, 5].numpy(), atol=1e-5)
    via_registry = make_encoder("dinov3", weights=folder)
    # (another instance of the same weights may differ in the last float bit: SDPA kernels)
    np.testing.assert_allclose(via_registry.encode(images["top"]), z, atol=1e-5)
    rebuilt = encoder_from_spec(enc.spec().to_dict())
    assert rebuilt.spec() == enc.spec()
    np.testing.assert_allclose(rebuilt.encode(images["top"]), z, atol=1e-5)


def test_dinov3_missing_or_wrong_folder_fails_clearly(tmp_path):
    missing = tmp_path / "no-such-dinov3"
    with pytest.raises(EncoderError, match="no-such-dinov3.*does not exist"):
        DinoV3Encoder(missing)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(EncoderError, match="config.json"):
        DinoV3Encoder(empty)
    other = tmp_path / "bert"
    other.mkdir()
    (other / "config.json").write_text(json.dumps({"model_type": "bert"}))
    with pytest.raises(EncoderError, match="not DINOv3"):
        DinoV3Encoder(other)


# --------------------------------------------------------------------------- wrist views at 128²


def test_wrist_views_at_128_are_their_8x8_grid_repeated(effnet, images):
    """``wrist_size=128``: the backbone sees the wrist view squashed to 128² (an 8×8 grid of
    stride-16 features), projected and normalised per patch like any latent, each patch then
    repeated 2×2 onto the 16×16 lattice F_θ reads. The top view keeps 256²."""
    small = make_encoder("effnet", wrist_size=128)
    z = small.encode_wrist(images["wrist"])
    assert z.shape == (2, LATENT_CHANNELS, GRID, GRID) and np.isfinite(z).all()
    for dy in (0, 1):
        for dx in (0, 1):
            np.testing.assert_array_equal(z[:, :, dy::2, dx::2], z[:, :, 0::2, 0::2])
    # the same as the torch backbone on the 128² images, projected, normalised, repeated
    with torch.inference_mode():
        f = small._features(preprocess(images["wrist"], 128))
        assert tuple(f.shape[1:]) == (112, 8, 8)
        ref = channel_normalize(torch.einsum("oc,bchw->bohw", small.projection, f)).numpy()
    ref = ref.repeat(2, axis=2).repeat(2, axis=3)
    np.testing.assert_allclose(z, ref, atol=1e-4)
    # the top view and an encoder at 256 are untouched; 128 is another (coarser) feature
    np.testing.assert_array_equal(small.encode(images["top"]), effnet.encode(images["top"]))
    np.testing.assert_array_equal(
        effnet.encode_wrist(images["wrist"]), effnet.encode(images["wrist"])
    )
    full = effnet.encode(images["wrist"])
    cos = (z * full).sum(axis=1) / (np.linalg.norm(z, axis=1) * np.linalg.norm(full, axis=1))
    assert 0.2 < float(cos.mean()) < 0.99


def test_wrist_size_is_part_of_the_spec_only_where_it_differs(effnet, images):
    d256 = effnet.spec().to_dict()
    assert "wrist_size" not in d256  # specs (and cache keys) written before it existed hold
    assert EncoderSpec.from_dict(d256).wrist_input == 256
    small = make_encoder("effnet", wrist_size=128)
    d = json.loads(json.dumps(small.spec().to_dict()))
    assert d["wrist_size"] == 128 and EncoderSpec.from_dict(d).wrist_input == 128
    assert small.spec().digest() != effnet.spec().digest()
    rebuilt = encoder_from_spec(d)
    assert rebuilt.wrist_size == 128
    np.testing.assert_array_equal(
        rebuilt.encode_wrist(images["wrist"]), small.encode_wrist(images["wrist"])
    )
    assert encoder_from_spec(d256).wrist_size == 256


def test_a_wrist_size_that_cannot_work_fails_clearly(tmp_path):
    for bad in (100, 512, 0):
        with pytest.raises(EncoderError, match="wrist_size"):
            make_encoder("effnet", wrist_size=bad)
    with pytest.raises(EncoderError, match="wrist_size 128"):
        DinoV3Encoder(tmp_path / "none", wrist_size=128)
