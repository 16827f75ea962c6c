"""PyTorch -> ONNX export of a trained run into a model bundle (docs/BUNDLE.md).

* :mod:`export.graphs`        the modules that become the three graphs (BatchNorm folded, generator
                              patches fused into batched MatMuls) and their input/output specs;
* :mod:`export.onnx_export`   ``drape export RUN --out BUNDLE [--int8] [--fp16] [--data DIR]``;
* :mod:`export.parity`        PyTorch vs ONNX Runtime on held-out frames;
* :mod:`export.quantize`      the int8 (dynamic, MatMul/Gemm) and fp16 (GPU-only) variants;
* :mod:`export.bundle_writer` the bundle files, the manifest and the atomic move into place;
* :mod:`export.triton`        ``drape export-triton BUNDLE --out REPO``;
* :mod:`export.testing`       :func:`make_smoke_bundle` for tests.

This package imports torch and models/; the loader of the bundles (service/bundle.py) does not.
"""
