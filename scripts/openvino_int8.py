"""Would OpenVINO's int8 kernels speed the shape decoder up on this CPU? (docs/PERFORMANCE.md, round 14)

The default bundle's shape decoder is quantized statically (ONNX Runtime's ``quantize_static``, QDQ:
per-channel int8 weights, uint8 activations, on its MatMuls) and compiled by OpenVINO next to the
fp32 graph; the two run interleaved on the same inputs and threads.  The inputs are random, seeded,
at the served shapes (13,718 vertices, ~17k decoded points): a MatMul's time does not depend on the
values, so this measures speed only, not accuracy (the calibration sees the same random inputs).
The runtime precision of the compiled FullyConnected layers is printed, to show the int8 kernels ran.

    .venv/bin/python scripts/openvino_int8.py --threads 2 --repeats 30
"""
from __future__ import annotations

import argparse
import collections
import json
import tempfile
import time
from pathlib import Path

import numpy as np


def inputs(rng: np.random.Generator, decoded: int) -> dict[str, np.ndarray]:
    v = 13718
    return {"pose_code": rng.standard_normal((1, v, 32)).astype(np.float32),
            "cano_verts": (0.3 * rng.standard_normal((1, v, 3))).astype(np.float32),
            "posed_verts": (0.3 * rng.standard_normal((1, v, 3))).astype(np.float32),
            "vtransf": np.tile(np.eye(3, dtype=np.float32), (1, v, 1, 1)),
            "code_global": (0.1 * rng.standard_normal((1, 32))).astype(np.float32),
            "code_local": (0.1 * rng.standard_normal((1, v, 16))).astype(np.float32),
            "point_idx": np.sort(rng.choice(47911, decoded, replace=False)).astype(np.int64)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", default="models/bundles/default")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--decoded", type=int, default=17113, help="body points decoded (the floor dress's)")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args()

    import openvino as ov
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    rng = np.random.default_rng(0)
    fp32 = Path(args.bundle) / "shape_decoder.onnx"

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.left = 4

        def get_next(self):
            self.left -= 1
            return inputs(rng, args.decoded) if self.left >= 0 else None

    with tempfile.TemporaryDirectory() as tmp:
        q8 = Path(tmp) / "shape_decoder_qdq.onnx"
        quantize_static(str(fp32), str(q8), Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, op_types_to_quantize=["MatMul"])
        core = ov.Core()
        cfg = {"INFERENCE_NUM_THREADS": str(args.threads), "INFERENCE_PRECISION_HINT": "f32"}
        compiled = {"fp32": core.compile_model(str(fp32), "CPU", cfg), "int8": core.compile_model(str(q8), "CPU", cfg)}
    feed = inputs(rng, args.decoded)
    reqs = {k: c.create_infer_request() for k, c in compiled.items()}
    for r in reqs.values():
        r.infer(feed)
    times = {k: [] for k in reqs}
    for _ in range(args.repeats):
        for k, r in reqs.items():
            t0 = time.perf_counter()
            r.infer(feed)
            times[k].append(1e3 * (time.perf_counter() - t0))
    precision = {}
    for k, c in compiled.items():
        n = collections.Counter(op.get_rt_info()["runtimePrecision"].astype(str) for op in c.get_runtime_model().get_ops()
                                if op.get_rt_info()["layerType"].astype(str) == "FullyConnected")
        precision[k] = dict(n)
    res = {"threads": args.threads, "repeats": args.repeats, "decoded": args.decoded,
           "median_ms": {k: round(float(np.median(v)), 2) for k, v in times.items()},
           "iqr_ms": {k: round(float(np.subtract(*np.percentile(v, [75, 25]))), 2) for k, v in times.items()},
           "fully_connected_precision": precision, "openvino": ov.__version__}
    res["int8_over_fp32"] = round(res["median_ms"]["int8"] / res["median_ms"]["fp32"], 3)
    print(json.dumps(res, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
