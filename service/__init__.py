"""The drape HTTP service (FastAPI + ONNX Runtime; never torch or models/): see service/app.py."""

#: the HTTP API's version (OpenAPI ``info.version``, OIP server metadata, /v1/model)
API_VERSION = "1.0.0"
