# drape serving image (docs/DEPLOY.md).  Build from the repository root:
#
#   docker build -f docker/Dockerfile -t drape .                          # CPU: ONNX Runtime, + OpenVINO on x86
#   docker build -f docker/Dockerfile --build-arg OPENVINO=0 -t drape .   # ONNX Runtime only (~230 MB smaller)
#   docker build -f docker/Dockerfile --target gpu -t drape:gpu .         # onnxruntime-gpu (CUDA 12 / cuDNN 9 wheels)
#
# BASE_IMAGE must provide Python 3.11 with `venv` (the official slim image does; `make docker-test`
# passes a Debian bookworm base made locally with mmdebstrap, because no image registry is reachable there).
# Serving install only: `pip install -c constraints.txt .` pulls no torch (pyproject's base set).
ARG BASE_IMAGE=python:3.11-slim

# ---------------------------------------------------------------------------------------------- build
FROM ${BASE_IMAGE} AS build
# OPENVINO: auto (default) installs the openvino extra on x86_64, where DRAPE_BACKEND=auto then picks it
# (bf16 on AMX / AVX512-BF16 CPUs: ~2x the frames a second of ONNX Runtime fp32, docs/PERFORMANCE.md);
# 1 always, 0 never (ONNX Runtime, the portable path).
ARG OPENVINO=auto
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONDONTWRITEBYTECODE=1
# fpsample 1.0.2 is an sdist only (a C++ extension): a compiler, and Python's headers where the base
# lacks them (Debian's python3 without -dev).  They stay in this stage; the runtime gets the venv only.
RUN apt-get update -q \
 && pkgs=g++ \
 && if ! python3 -c "import sysconfig, os, sys; sys.exit(not os.path.exists(sysconfig.get_paths()['include'] + '/Python.h'))"; then pkgs="$pkgs python3-dev"; fi \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends $pkgs \
 && rm -rf /var/lib/apt/lists/*
RUN python3 -m venv /opt/venv
WORKDIR /src
COPY pyproject.toml constraints.txt README.md ./
COPY drape/ drape/
COPY service/ service/
# Only drape/ and service/ are copied, so the wheel holds the serving code and nothing of models/ or export/.
# websockets: uvicorn serves the /v1/stream WebSocket only with a WebSocket library installed, and
# the base set of pyproject.toml has none (pinned by constraints.txt like the rest).
RUN extra=''; if [ "$OPENVINO" = "1" ] || { [ "$OPENVINO" = "auto" ] && [ "$(uname -m)" = "x86_64" ]; }; then extra='[openvino]'; fi \
 && /opt/venv/bin/pip install -c constraints.txt ".${extra}" websockets \
 && /opt/venv/bin/python -c "import websockets" \
 && /opt/venv/bin/python -c "import sys, service.app; assert 'torch' not in sys.modules" \
 && if /opt/venv/bin/python -c "import torch" 2>/dev/null; then echo "torch must not be in the serving image" >&2; exit 1; fi

# -------------------------------------------------------------------------------------------- runtime
FROM ${BASE_IMAGE} AS runtime
# A fixed numeric uid so Kubernetes' runAsNonRoot can check it.
RUN useradd --system --uid 10001 --user-group --create-home --home-dir /home/drape --shell /usr/sbin/nologin drape
COPY --from=build /opt/venv /opt/venv
# The default bundle, baked in; replace it with a volume: -v /my/bundle:/bundle:ro -e DRAPE_BUNDLE=/bundle
COPY models/bundles/default/ /opt/drape/bundles/default/
COPY docker/healthcheck.py /opt/drape/healthcheck.py
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    DRAPE_BUNDLE=/opt/drape/bundles/default \
    DRAPE_LOG_FORMAT=json \
    DRAPE_DRAIN_S=5
USER drape
WORKDIR /home/drape
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 CMD ["python3", "/opt/drape/healthcheck.py"]
# Exec form: the server is PID 1 and gets SIGTERM itself (not-ready for DRAPE_DRAIN_S, then it
# finishes the requests in flight).  Later flags win, so `docker run drape --port 9000` works.
ENTRYPOINT ["drape", "serve", "--host", "0.0.0.0", "--port", "8000"]

# GPU variant of the venv: onnxruntime-gpu in place of onnxruntime, CUDA 12 and cuDNN 9 from their wheels.
FROM build AS build-gpu
ARG ORT_GPU_VERSION=1.32.0
RUN /opt/venv/bin/pip uninstall -y onnxruntime \
 && /opt/venv/bin/pip install -c constraints.txt "onnxruntime-gpu[cuda,cudnn]==${ORT_GPU_VERSION}" \
 && /opt/venv/bin/python -c "import onnxruntime as o; p = o.get_available_providers(); print(p); assert 'CUDAExecutionProvider' in p"

# ------------------------------------------------------------------------------------------------ gpu
# Needs the NVIDIA container toolkit at run time (it mounts the driver); docker/compose.gpu.yaml.
FROM runtime AS gpu
USER root
RUN rm -rf /opt/venv
COPY --from=build-gpu /opt/venv /opt/venv
ENV SITE=/opt/venv/lib/python3.11/site-packages/nvidia
ENV LD_LIBRARY_PATH=$SITE/cublas/lib:$SITE/cudnn/lib:$SITE/cuda_runtime/lib:$SITE/cufft/lib:$SITE/curand/lib:$SITE/cuda_nvrtc/lib \
    DRAPE_BACKEND=cuda
USER drape

# The CPU image is the default target (the last stage is what a plain `docker build` makes).
FROM runtime
