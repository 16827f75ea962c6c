"""Collect ``drape eval`` JSONs of the variants into ``docs/results/synthetic.json`` and a
markdown table (the ablation of issue 3).  Bundle evaluations (``drape eval --bundle``) add what
a user sees: the generated points' spacing CV beside the scan's, leg holes, points below the floor,
and a per-motion-class table.

    python -m models.results --eval hybrid=runs/hybrid/eval.json --eval deform-only=... \
        --eval no-cutmap=... --json docs/results/synthetic.json --table docs/results/table.md
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

METRICS = ("cd", "nml", "loose_cd", "uniformity")
#: what a bundle evaluation adds (drape.metrics)
SERVED = ("gen_uniformity", "gt_uniformity", "leg_holes", "leg_holes_max", "below_floor", "in_seat")


def collect(evals: dict[str, Path]) -> dict:
    """{variant: {garment | "overall": {cd, nml, loose_cd, uniformity[, SERVED ...]}}}; a bundle
    evaluation also gives ``{variant: {"motions": {motion: {...}}}}``."""
    out = {}
    for variant, path in evals.items():
        res = json.loads(Path(path).read_text())
        rows = dict(res["garments"])
        rows["overall"] = res["overall"]
        keys = METRICS + SERVED
        out[variant] = {g: {m: float(r[m]) for m in keys if r.get(m) is not None} for g, r in rows.items()}
        if "motions" in res:
            out[variant]["motions"] = {k: {m: float(r[m]) for m in keys if r.get(m) is not None}
                                       for k, r in res["motions"].items()}
    return out


def improvement(res: dict, base: str = "deform-only", ours: str = "hybrid") -> dict:
    """Relative improvement (positive = better) of ``ours`` over ``base`` per garment and metric."""
    out = {}
    for g, r in res[ours].items():
        if g == "motions":
            continue
        b = res[base].get(g, {})
        out[g] = {m: (b[m] - r[m]) / b[m] for m in METRICS if m in r and m in b and b[m]}
    return out


def table(res: dict) -> str:
    variants = list(res)
    garments = [g for g in next(iter(res.values())) if g not in ("overall", "motions")] + ["overall"]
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
    served = [v for v in variants if "leg_holes" in res[v].get("overall", {})]
    if served:
        lines += ["", "What a user sees (bundle evaluations): generated points' spacing CV next to the scan's, "
                  "leg holes (mean / worst frame), points below the floor:", "",
                  "| garment | variant | generated spacing CV | scan spacing CV | ratio | leg holes mean / max | "
                  "below floor |", "|---|---|---|---|---|---|---|"]
        for g in garments:
            for v in served:
                r = res[v].get(g)
                if r:
                    gen, gt = r.get("gen_uniformity"), r.get("gt_uniformity")
                    ratio = f"{gen / gt:.2f}x" if gen is not None and gt else "--"
                    lines.append(f"| {g} | {v} | {_f(gen)} | {_f(gt)} | {ratio} | {_pct(r.get('leg_holes'))} / "
                                 f"{_pct(r.get('leg_holes_max'))} | {_pct(r.get('below_floor'), 2)} |")
        for v in served:
            mot = res[v].get("motions") or {}
            if mot:
                lines += ["", f"{v}, per motion class:", "", "| motion | CD | NML | leg holes mean / max | below floor |",
                          "|---|---|---|---|---|"]
                for k, r in mot.items():
                    lines.append(f"| {k} | {_f(r.get('cd'))} | {_f(r.get('nml'))} | {_pct(r.get('leg_holes'))} / "
                                 f"{_pct(r.get('leg_holes_max'))} | {_pct(r.get('below_floor'), 2)} |")
    return "\n".join(lines) + "\n"


def _f(x, digits: int = 3) -> str:
    return "--" if x is None else f"{x:.{digits}f}"


def _pct(x, digits: int = 1) -> str:
    return "--" if x is None else f"{100 * x:.{digits}f}%"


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
