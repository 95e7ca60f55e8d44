"""Would int8 make the encoder fast enough, and how much would it change the latents? (issue
#11). The top-view backbone (EfficientNet-Lite0 to its stride-16 cut, 256², as the monitor
exports it) quantised statically by ONNX Runtime — QOperator, per-channel int8 weights, uint8
activations — under several calibration methods, calibrated on top views of six development
D_train episodes and compared with the float graph on two others: one-thread time a call and
the cosine of each patch's 128-channel latent to the float one's (after the projection and the
per-patch normalisation the monitor applies). Never run on an eval dataset.

    python docs/results/speed/int8_probe.py DEV_DATA
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort
from onnxruntime.quantization import (
    CalibrationDataReader,
    CalibrationMethod,
    QuantFormat,
    QuantType,
    quant_pre_process,
    quantize_static,
)

from monitor.encoders import make_monitor_encoder, preprocess_array
from monitor.onnxrt import session_options
from patchmon.dataset import Dataset
from patchmon.recording import RecordingReader


def main() -> int:
    data = Path(sys.argv[1])
    ds = Dataset.open(data)
    recs = [data / e["path"] for e in ds.entries("train")][:8]
    cal, test = [], []
    for i, r in enumerate(recs):
        for rf in RecordingReader(r).frames(every=25):
            (cal if i < 6 else test).append(rf.frame.top)
    enc = make_monitor_encoder("effnet")
    mod = enc.ort_backbone(size=enc.input_size)
    mod.session(1)
    work = Path(tempfile.mkdtemp())
    (work / "fp32.onnx").write_bytes(mod._bytes)
    quant_pre_process(str(work / "fp32.onnx"), str(work / "pre.onnx"))
    X = preprocess_array(test)

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.it = iter([{"image": preprocess_array([im])} for im in cal])

        def get_next(self):
            return next(self.it, None)

    def run(path: Path) -> tuple[float, np.ndarray]:
        s = ort.InferenceSession(str(path), session_options(1), providers=["CPUExecutionProvider"])
        for _ in range(3):
            s.run(None, {"image": X[:1]})
        t = time.perf_counter()
        for _ in range(20):
            s.run(None, {"image": X[:1]})
        ms = (time.perf_counter() - t) / 20 * 1e3
        return ms, np.concatenate([s.run(None, {"image": X[k : k + 1]})[0] for k in range(len(X))])

    ms0, raw0 = run(work / "fp32.onnx")
    z0 = enc.finish(raw0)
    print(f"{len(cal)} calibration / {len(test)} test top views; float32 {ms0:.1f} ms a call")
    for name, method in (
        ("minmax", CalibrationMethod.MinMax),
        ("percentile", CalibrationMethod.Percentile),
        ("entropy", CalibrationMethod.Entropy),
    ):
        out = work / f"{name}.onnx"
        quantize_static(
            str(work / "pre.onnx"),
            str(out),
            Reader(),
            quant_format=QuantFormat.QOperator,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            calibrate_method=method,
        )
        ms, raw = run(out)
        z = enc.finish(raw)
        cos = (z0 * z).sum(1) / np.linalg.norm(z0, axis=1) / np.linalg.norm(z, axis=1)
        rel = np.abs(raw - raw0).mean() / np.abs(raw0).mean()
        print(
            f"int8 {name:10s} {ms:5.1f} ms a call; raw features' mean relative error {rel:.3f}; "
            f"patch latents' cosine to float mean {cos.mean():.4f}, min {cos.min():.4f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
