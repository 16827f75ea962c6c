"""Write the non-graph files of a bundle, the manifest, and publish the folder atomically.

The bundle is assembled in a temporary folder next to its destination (same file system), verified
with the service's own loader (:class:`service.bundle.Bundle`), and only then renamed into place;
a failed export leaves nothing at the destination (and an existing bundle untouched).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from drape.template import BodyTemplate
from drape.bundle_format import FORMAT_VERSION, MANIFEST, ManifestError, grid_shape, parse_manifest, sha256_file

TEMPLATE_FILE, CODES_FILE, EXAMPLES_FILE = "template.npz", "garments.npz", "examples.npz"


def staging_dir(out: Path) -> Path:
    """A fresh temporary folder beside ``out`` (so the final move is a rename)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))


def _folder_mode() -> int:
    """The mode a plain ``mkdir`` gives under the process umask (mkdtemp's folders are 0700)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o777 & ~mask


def publish(staging: Path, out: Path, force: bool = False) -> Path:
    """Move a complete bundle folder into place; with ``force`` an existing ``out`` is replaced.

    The folder gets a plain folder's mode first: a bundle mounted into the image is read by its
    ``drape`` user (uid 10001), which the staging folder's 0700 (``tempfile.mkdtemp``) would keep out.
    """
    os.chmod(staging, _folder_mode())
    if out.exists():
        if not force:
            raise FileExistsError(f"{out} exists; pass --force to replace it")
        old = out.with_name(f".{out.name}.old-{os.getpid()}")
        os.replace(out, old)
        try:
            os.replace(staging, out)
        except BaseException:
            os.replace(old, out)
            raise
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(staging, out)
    return out


def write_template(tpl: BodyTemplate, folder: Path) -> dict:
    path = tpl.save(folder / TEMPLATE_FILE)
    return {"id": tpl.template_id, "file": TEMPLATE_FILE, "sha256": sha256_file(path), "num_verts": tpl.num_verts,
            "num_faces": tpl.num_faces, "num_points": tpl.num_points, "up_axis": tpl.up_axis,
            "front_axis": tpl.front_axis, "units": "m"}


def write_codes(code_global: np.ndarray, code_local: np.ndarray, cut_maps: np.ndarray, folder: Path) -> dict:
    path = folder / CODES_FILE
    np.savez(path, code_global=np.ascontiguousarray(code_global, np.float32),
             code_local=np.ascontiguousarray(code_local, np.float32), cut_maps=np.ascontiguousarray(cut_maps, np.uint8))
    return {"file": CODES_FILE, "sha256": sha256_file(path), "global_dim": int(code_global.shape[1]),
            "local_dim": int(code_local.shape[2])}


def write_examples(examples: dict[str, np.ndarray], folder: Path, source: str) -> dict:
    """examples: vertices (E,V,3), cano_verts (V,3), names (E,), rest_verts, vtransf, garments."""
    path = folder / EXAMPLES_FILE
    arrays = {k: np.asarray(v) for k, v in examples.items()}
    for k in ("vertices", "cano_verts", "rest_verts", "vtransf"):
        if k in arrays:
            arrays[k] = np.ascontiguousarray(arrays[k], np.float32)
    for k in ("names", "garments"):
        if k in arrays:
            arrays[k] = np.asarray([str(x) for x in arrays[k]])
    np.savez_compressed(path, **arrays)
    return {"file": EXAMPLES_FILE, "sha256": sha256_file(path), "count": int(len(arrays["vertices"])),
            "source": source, "frame": "world (the service normalises them like any request)"}


def garment_entries(garments: list[dict], num_patches: int) -> list[dict]:
    """Manifest garment records from checkpoint garments (name, num_generated, meta)."""
    out = []
    for i, g in enumerate(garments):
        meta = g.get("meta", {}) or {}
        ng = int(g["num_generated"])
        e = {"name": g["name"], "description": str(meta.get("description", g["name"])),
             "length": _num(meta.get("length")), "flare": _num(meta.get("flare")),
             "tightness": _num(meta.get("tightness")), "num_generated": ng, "index": i}
        if num_patches:
            m = max(1, ng // num_patches)
            e["points_per_patch"] = m
            e["grid"] = list(grid_shape(m))
        out.append(e)
    return out


def _num(v):
    return None if v is None else float(v)


def build_manifest(*, name: str, template: dict, garments: list[dict], codes: dict, generator: dict | None,
                   num_output_points: int, graphs: dict, variants: dict, opset: int, parity: dict, training: dict,
                   examples: dict, extra: dict | None = None) -> dict:
    """The manifest.json dict in docs/BUNDLE.md order."""
    import onnxruntime

    m = {"format_version": FORMAT_VERSION, "name": name, "template": template, "garments": garments, "codes": codes}
    if generator is not None:
        m["generator"] = generator
    m.update({"num_output_points": int(num_output_points), "graphs": graphs, "variants": variants,
              "opset": int(opset), "onnxruntime_version": onnxruntime.__version__, "parity": parity,
              "training": training, "examples": examples})
    if extra:
        m.update(extra)
    return m


def write_manifest(manifest: dict, folder: Path) -> Path:
    """Write manifest.json after checking it against :class:`drape.bundle_format.Manifest`, the
    model the service's loader validates with (so export cannot write what the service refuses)."""
    text = json.dumps(_jsonable(manifest), indent=1) + "\n"
    try:
        parse_manifest(json.loads(text))
    except ManifestError as e:
        raise ValueError(f"refusing to write an invalid {MANIFEST}: {e}") from None
    path = folder / MANIFEST
    path.write_text(text, encoding="utf-8")
    return path


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x
