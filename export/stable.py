"""The bundle's stable subsets, chosen once at export (``stable.npz``, manifest ``stable``).

Stable selection serves, every frame, the same indices of a garment's merged cloud: a
farthest-point subset of the cloud the model gives on the body at rest.  A replica that chooses
that subset itself runs FPS on its own backend's rest cloud, and backends differ in the last bits
(ONNX Runtime vs OpenVINO fp32: ~4e-6 m; bf16: millimetres), which is enough to change FPS's
choices.  A fleet that mixes backends or precisions would then answer the same client with other
indices on every replica (a WebSocket client that reconnects elsewhere sees its points jump).

So export chooses the default body's subsets at the default point count on the reference path
(ONNX Runtime fp32, the service's own engine: :meth:`service.inference.Engine.served`) and ships
them; every engine serves those (other bodies and counts are still chosen per replica).

    python -m export.stable BUNDLE        # add them to a bundle exported before (rewrites its manifest)
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from drape.bundle_format import MANIFEST, sha256_file

STABLE_FILE = "stable.npz"


def choose_subsets(engine) -> tuple[dict[str, np.ndarray], int]:
    """({garment name: (n,) int32 ascending indices}, the default count) as ``engine`` chooses them
    for the default body (its own FPS on its rest clouds: build it on ORT fp32 without a stable file)."""
    out = {}
    for i, name in enumerate(engine.names):
        g = engine.garment(i)
        n = engine.check_num_points(-1, g)  # the default count, at most every merged point
        out[name] = np.asarray(engine.stable_subset(g, None, n)[1], np.int32)
    return out, int(engine.data.num_output_points)


def write_stable(folder: Path, engine) -> dict:
    """Write ``folder/stable.npz`` from ``engine``'s choices; returns the manifest entry."""
    subsets, n = choose_subsets(engine)
    path = Path(folder) / STABLE_FILE
    with open(path, "wb") as f:
        np.savez_compressed(f, **subsets)
    return {"file": STABLE_FILE, "sha256": sha256_file(path), "num_points": n, "body": "default",
            "chosen_by": "export.stable.choose_subsets: service.inference.Engine on ONNX Runtime fp32 (CPU), "
                         "drape.merge.select_fps of each garment's merged rest cloud",
            "counts": {k: int(len(v)) for k, v in subsets.items()}}


def add_to_bundle(bundle: str | Path, log=print) -> dict:
    """Choose and add the stable subsets to an exported bundle (its manifest rewritten); the entry."""
    from export.bundle_writer import write_manifest
    from service.backends import create_backend
    from service.bundle import Bundle
    from service.inference import Engine

    bundle = Path(bundle)
    man = json.loads((bundle / MANIFEST).read_text())
    man.pop("stable", None)
    write_manifest(man, bundle)  # without the old entry: the engine below chooses afresh
    engine = Engine(Bundle.load(bundle), create_backend("cpu"), precision="fp32")
    entry = write_stable(bundle, engine)
    man["stable"] = entry
    write_manifest(man, bundle)
    Bundle.load(bundle)  # what the service will check
    log(f"{bundle / STABLE_FILE}: {entry['counts']} of the default body at {entry['num_points']} points")
    return entry


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m export.stable", description=__doc__.splitlines()[0])
    p.add_argument("bundle")
    a = p.parse_args(argv)
    add_to_bundle(a.bundle)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
