"""Collect ``drape eval`` JSONs of the three variants into ``docs/results/synthetic.json`` and a
markdown table (the ablation of issue 3).

    python -m models.results --eval hybrid=runs/hybrid/eval.json --eval deform-only=... \
        --eval no-cutmap=... --json docs/results/synthetic.json --table docs/results/table.md
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

METRICS = ("cd", "nml", "loose_cd", "uniformity")


def collect(evals: dict[str, Path]) -> dict:
    """{variant: {garment | "overall": {cd, nml, loose_cd, uniformity}}}."""
    out = {}
    for variant, path in evals.items():
        res = json.loads(Path(path).read_text())
        rows = dict(res["garments"])
        rows["overall"] = res["overall"]
        out[variant] = {g: {m: float(r[m]) for m in METRICS if m in r} for g, r in rows.items()}
    return out


def improvement(res: dict, base: str = "deform-only", ours: str = "hybrid") -> dict:
    """Relative improvement (positive = better) of ``ours`` over ``base`` per garment and metric."""
    out = {}
    for g, r in res[ours].items():
        b = res[base].get(g, {})
        out[g] = {m: (b[m] - r[m]) / b[m] for m in METRICS if m in r and m in b and b[m]}
    return out


def table(res: dict) -> str:
    variants = list(res)
    garments = [g for g in next(iter(res.values())) if g != "overall"] + ["overall"]
    lines = ["| garment | variant | CD (1e-4 m²) | NML (1e-1) | loose CD (1e-4 m²) | loose uniformity (CV) |",
             "|---|---|---|---|---|---|"]
    for g in garments:
        for v in variants:
            r = res[v].get(g)
            if r:
                lines.append(f"| {g} | {v} | {r['cd']:.3f} | {r['nml']:.3f} | {r['loose_cd']:.3f} | "
                             f"{r['uniformity']:.3f} |")
    if "hybrid" in res and "deform-only" in res:
        imp = improvement(res)
        lines += ["", "Hybrid vs deform-only, relative improvement (positive = hybrid better):", "",
                  "| garment | CD | NML | loose CD | uniformity |", "|---|---|---|---|---|"]
        for g in garments:
            if g in imp:
                i = imp[g]
                lines.append(f"| {g} | " + " | ".join(f"{100 * i.get(m, float('nan')):+.1f}%" for m in METRICS) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m models.results", description=__doc__.splitlines()[0])
    p.add_argument("--eval", action="append", required=True, metavar="VARIANT=EVAL_JSON")
    p.add_argument("--json", required=True, type=Path)
    p.add_argument("--table", type=Path, help="also write the markdown table here")
    a = p.parse_args(argv)
    evals = dict(e.split("=", 1) for e in a.eval)
    res = collect({k: Path(v) for k, v in evals.items()})
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps(res, indent=2))
    md = table(res)
    if a.table:
        a.table.write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
