"""The ONNX Runtime backend of the EfficientNet-Lite0 encoder (monitor/encoders.py,
monitor/onnxrt.py): the same features as the torch module on real rendered frames, the runtime
outside the spec, threads from torch's setting, and clear errors when the runtime is missing."""

from __future__ import annotations

import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

from drivers.sim.episode import EpisodeConfig, run_episode
from monitor import DEFAULT_CHECKPOINT
from monitor.encoders import (
    EfficientNetLite0Encoder,
    EncoderError,
    encode_shared,
    encoder_from_spec,
    make_encoder,
    preprocess,
    preprocess_array,
)
from monitor.onnxrt import OnnxRuntimeError, check_runtime
from monitor.patch import PatchMonitor
from patchmon.contracts import ARMS
from patchmon.errors import ConfigError
from patchmon.settings import get_settings

LATENT_TOL = 1e-4
"""Latents (after projection and channel norm, std 1 per patch) agree to this."""
RAW_TOL = 1e-5
"""Raw backbone features agree to this fraction of their largest magnitude."""


@pytest.fixture(scope="module")
def images():
    """Real renders of the simulated cell (a C4 episode: arms, cloth, an obstacle): the top view
    (640×480) and both wrist views (320×240) of three frames."""
    out = []
    run_episode(EpisodeConfig(scenario="C4", seed=3, seconds=0.3), lambda f, t: out.append(f))
    picked = out[:: max(1, len(out) // 3)][:3]
    return [f.top for f in picked] + [f.wrist[a] for f in picked for a in ARMS]


@pytest.fixture(scope="module")
def pair():
    """The default encoder on each runtime (the same weights and projection)."""
    return make_encoder("effnet"), EfficientNetLite0Encoder("s16", runtime="torch")


def test_default_runtime_is_onnx(pair):
    onnx_enc, torch_enc = pair
    assert get_settings().encoder_runtime == "onnx"
    assert onnx_enc.runtime == "onnx" and torch_enc.runtime == "torch"


def test_onnx_features_equal_torch_on_rendered_frames(pair, images):
    onnx_enc, torch_enc = pair
    raw_o, raw_t = onnx_enc.raw_features(images), torch_enc.raw_features(images)
    assert raw_o.shape == raw_t.shape == (len(images), 112, 16, 16)
    scale = float(np.abs(raw_t).max())
    assert scale > 1.0  # real activations, not a degenerate image
    np.testing.assert_allclose(raw_o, raw_t, rtol=0, atol=RAW_TOL * scale)
    z_o, z_t = onnx_enc.encode(images), torch_enc.encode(images)
    np.testing.assert_allclose(z_o, z_t, rtol=0, atol=LATENT_TOL)
    # the runtimes differ where they should not be compared exactly: not bit-identical graphs
    assert not np.array_equal(raw_o, raw_t)
    # different views still give different latents on the ONNX path (top against a wrist)
    assert np.abs(z_o[0] - z_o[3]).mean() > 0.1


def test_shallow_cut_and_shared_pass_equal_torch(images):
    deep_o, shallow_o = make_encoder("effnet"), make_encoder("effnet-shallow")
    deep_t = EfficientNetLite0Encoder("s16", runtime="torch")
    shallow_t = EfficientNetLite0Encoder("s8-shallow", runtime="torch")
    np.testing.assert_allclose(
        shallow_o.encode(images), shallow_t.encode(images), rtol=0, atol=LATENT_TOL
    )
    shared_o = encode_shared([deep_o, shallow_o], images)
    shared_t = encode_shared([deep_t, shallow_t], images)
    for o, t in zip(shared_o, shared_t, strict=True):
        np.testing.assert_allclose(o, t, rtol=0, atol=LATENT_TOL)
    # one pass for both cuts gives what each encoder gives alone
    np.testing.assert_allclose(shared_o[0], deep_o.encode(images), rtol=0, atol=1e-6)
    np.testing.assert_allclose(shared_o[1], shallow_o.encode(images), rtol=0, atol=1e-6)


def test_runtime_is_not_part_of_the_spec(pair, images):
    onnx_enc, torch_enc = pair
    assert onnx_enc.spec() == torch_enc.spec()
    assert onnx_enc.spec().digest() == torch_enc.spec().digest()
    # the shipped checkpoint's encoder is rebuilt on the ONNX runtime with its recorded spec
    mon = PatchMonitor.from_checkpoint(DEFAULT_CHECKPOINT)
    assert mon.encoder.runtime == "onnx"
    # (the same encoder but for the wrist views' side, which the checkpoint records: 128²)
    assert mon.encoder.spec() == replace(torch_enc.spec(), wrist_size=mon.encoder.wrist_size)
    rebuilt = encoder_from_spec(mon.encoder.spec().to_dict())
    rebuilt.runtime = "torch"
    np.testing.assert_allclose(
        mon.encoder.encode(images[:2]), rebuilt.encode(images[:2]), rtol=0, atol=LATENT_TOL
    )


def test_switching_runtime_on_an_encoder(images):
    enc = make_encoder("effnet")
    z_onnx = enc.encode(images[:1])
    enc.runtime = "torch"
    z_torch = enc.encode(images[:1])
    np.testing.assert_allclose(z_onnx, z_torch, rtol=0, atol=LATENT_TOL)
    with pytest.raises(EncoderError, match="unknown runtime 'tensorrt'"):
        enc.runtime = "tensorrt"
    assert enc.runtime == "torch"  # a refused value leaves the encoder as it was


def test_threads_follow_torchs_setting(pair, images):
    onnx_enc, _ = pair
    before = torch.get_num_threads()
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            onnx_enc.encode(images[:1])
            opts = onnx_enc.ort_backbone().session().get_session_options()
            assert opts.intra_op_num_threads == n
            assert opts.inter_op_num_threads == 1
            assert str(opts.execution_mode).endswith("ORT_SEQUENTIAL")
            assert opts.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    finally:
        torch.set_num_threads(before)


def test_preprocess_array_is_the_imagenet_normalisation(images):
    import cv2

    x = preprocess_array(images[:2])
    assert x.shape == (2, 3, 256, 256) and x.dtype == np.float32 and x.flags.c_contiguous
    ref = cv2.resize(images[0], (256, 256), interpolation=cv2.INTER_AREA).astype(np.float32)
    ref = (ref / 255.0 - [0.485, 0.456, 0.406]) / [0.229, 0.224, 0.225]
    np.testing.assert_allclose(x[0], ref.transpose(2, 0, 1), rtol=0, atol=2e-6)
    np.testing.assert_array_equal(preprocess(images[:2]).numpy(), x)


def test_missing_onnxruntime_is_a_clear_error(monkeypatch, images):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # `import onnxruntime` now fails
    with pytest.raises(EncoderError, match=r"pip install onnxruntime==1\.32\.0"):
        EfficientNetLite0Encoder("s16", runtime="onnx")
    with pytest.raises(OnnxRuntimeError, match="PATCHMON_ENCODER_RUNTIME=torch"):
        check_runtime("onnx")
    # the torch path only when asked for, and it still works
    enc = EfficientNetLite0Encoder("s16", runtime="torch")
    assert np.isfinite(enc.encode(images[:1])).all()


def test_missing_onnx_exporter_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "onnx", None)
    with pytest.raises(EncoderError, match=r"pip install onnx==1\.23\.2"):
        EfficientNetLite0Encoder("s16", runtime="onnx")


def test_the_setting_picks_the_runtime(monkeypatch):
    monkeypatch.setenv("PATCHMON_ENCODER_RUNTIME", "torch")
    get_settings.cache_clear()
    try:
        assert make_encoder("effnet").runtime == "torch"
        monkeypatch.setenv("PATCHMON_ENCODER_RUNTIME", "tensorrt")
        get_settings.cache_clear()
        with pytest.raises(ConfigError, match="encoder_runtime"):
            make_encoder("effnet")
    finally:
        monkeypatch.delenv("PATCHMON_ENCODER_RUNTIME")
        get_settings.cache_clear()
    assert make_encoder("effnet").runtime == "onnx"
