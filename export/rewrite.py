"""``python -m export.rewrite BUNDLE``: rewrite a bundle's shape decoder (fp32 and its variants)
to decode only the points it is asked for (:func:`drape.graph_rewrite.gather_points`) and update
the manifest's specs and checksums.  Used on the committed default bundle, whose checkpoint is not
committed (a fresh ``drape export`` can do the same after exporting).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from drape.graph_rewrite import POINT_IDX, fuse_softplus, gather_points  # noqa: F401


# ------------------------------------------------------------------------------------ the bundle
def rewrite_bundle(bundle: str | Path, log=print) -> dict:
    """Apply :func:`gather_points` to a bundle's shape decoder(s) and update the manifest.

    Returns {file: {"before_sha256", "after_sha256"}}.  A decoder that already takes
    ``point_idx`` is left alone.
    """
    import onnx

    from drape.bundle_format import sha256_file

    bundle = Path(bundle)
    mpath = bundle / "manifest.json"
    man = json.loads(mpath.read_text())
    done = {}
    entries = [man["graphs"]["shape_decoder"]]
    for v in man.get("variants", {}).values():
        if "shape_decoder" in v.get("graphs", {}):
            entries.append(v["graphs"]["shape_decoder"])
    for e in entries:
        path = bundle / e["file"]
        m = onnx.load(str(path))
        if any(i.name == POINT_IDX for i in m.graph.input):
            log(f"{e['file']}: already takes point_idx")
            continue
        before = e["sha256"]
        gather_points(m, int(man["template"]["num_points"]))
        onnx.save(m, str(path))
        e["sha256"] = sha256_file(path)
        e["bytes"] = path.stat().st_size
        done[e["file"]] = {"before_sha256": before, "after_sha256": e["sha256"]}
        log(f"{e['file']}: decodes point_idx rows only ({before[:12]} -> {e['sha256'][:12]})")
    dec = man["graphs"]["shape_decoder"]
    if not any(t["name"] == POINT_IDX for t in dec["inputs"]):
        dec["inputs"].append({"name": POINT_IDX, "shape": ["Q"], "dtype": "int64"})
    for t in dec["outputs"]:
        t["shape"] = [d if not (isinstance(d, int) and d == man["template"]["num_points"]) else "Q" for d in t["shape"]]
    man.setdefault("rewrites", {})["shape_decoder"] = {
        "function": "export.rewrite.gather_points",
        "what": "point_idx (Q,) selects the body points to decode before the MLP; outputs (B, Q, 3)",
        "files": done or man.get("rewrites", {}).get("shape_decoder", {}).get("files", {})}
    mpath.write_text(json.dumps(man, indent=1) + "\n")
    return done


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m export.rewrite", description=__doc__.splitlines()[0])
    p.add_argument("bundle")
    a = p.parse_args(argv)
    rewrite_bundle(a.bundle)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
