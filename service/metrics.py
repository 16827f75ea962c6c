"""Prometheus metrics of one app instance (its own registry, so several apps can live in one process).

=========================================== ========= =============================================
name                                        type      labels / meaning
=========================================== ========= =============================================
drape_http_requests_total                   counter   route, method, status
drape_http_request_duration_seconds         histogram route, method
drape_inference_duration_seconds            histogram stage: pose_encoder | shape_decoder | generator
                                                      (ONNX graphs), vtransf, select
drape_inference_frames_total                counter   frames clothed
drape_batch_frames                          histogram frames per inference call
drape_inflight_requests                     gauge     admitted requests (running + waiting for a lane)
drape_rejected_requests_total               counter   reason: busy | too_large | unauthorized |
                                                      connections (a TCP stream over DRAPE_TCP_MAX_CONNECTIONS)
drape_stream_connections                    gauge     open WebSocket streams
drape_tcp_stream_connections                gauge     open TCP streams (DRAPE_TCP_PORT, service/tcp.py)
drape_stream_frames_dropped_total           counter   stream frames replaced by a newer one
drape_stable_subsets_computed_total         counter   stable selections computed (cache misses)
drape_session_load_seconds                  gauge     graph: ONNX session creation time
drape_ready                                 gauge     1 when /readyz is 200
=========================================== ========= =============================================

With several uvicorn workers each process has its own numbers (scale with replicas of one worker,
or scrape each worker).
"""

from __future__ import annotations

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest

LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 0.75, 1.0, 1.5, 2.5, 5.0, 10.0, 30.0)
STAGE_BUCKETS = (0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0)
GRAPH_STAGES = ("pose_encoder", "shape_decoder", "generator", "vtransf", "select")


class Metrics:
    def __init__(self):
        r = self.registry = CollectorRegistry(auto_describe=True)
        self.requests = Counter("drape_http_requests_total", "HTTP requests", ["route", "method", "status"], registry=r)
        self.latency = Histogram("drape_http_request_duration_seconds", "HTTP request latency", ["route", "method"],
                                 buckets=LATENCY_BUCKETS, registry=r)
        self.stage = Histogram("drape_inference_duration_seconds", "time per inference stage (ONNX graph or numpy step)",
                               ["stage"], buckets=STAGE_BUCKETS, registry=r)
        self.frames = Counter("drape_inference_frames_total", "frames clothed", registry=r)
        self.batch = Histogram("drape_batch_frames", "frames per inference call", buckets=(1, 2, 4, 8, 16, 32, 64),
                               registry=r)
        self.inflight = Gauge("drape_inflight_requests", "admitted requests (running or waiting for a lane)", registry=r)
        self.rejected = Counter("drape_rejected_requests_total", "requests refused before inference", ["reason"],
                                registry=r)
        self.streams = Gauge("drape_stream_connections", "open WebSocket streams", registry=r)
        self.tcp_streams = Gauge("drape_tcp_stream_connections", "open TCP streams", registry=r)
        self.dropped = Counter("drape_stream_frames_dropped_total", "stream frames replaced by a newer frame", registry=r)
        self.stable = Counter("drape_stable_subsets_computed_total", "stable point subsets computed", registry=r)
        self.session_load = Gauge("drape_session_load_seconds", "ONNX session creation time", ["graph"], registry=r)
        self.ready = Gauge("drape_ready", "1 when ready", registry=r)
        for s in GRAPH_STAGES:
            self.stage.labels(s)
        for reason in ("busy", "too_large", "unauthorized", "connections"):
            self.rejected.labels(reason)

    def observe_stage(self, stage: str, seconds: float) -> None:
        if stage in GRAPH_STAGES:
            self.stage.labels(stage).observe(seconds)

    def render(self) -> tuple[bytes, str]:
        return generate_latest(self.registry), CONTENT_TYPE_LATEST
