"""Issue 9's two unmet targets on one picture: every served evaluation committed in docs/results
(``drape eval --bundle`` through the service's engine, the same 276 held-out frames), its generated
points' spacing CV over the scan's against its loose-region CD, with the two targets as lines.

    .venv/bin/python scripts/tradeoff_figure.py [--out docs/img/spacing_tradeoff.png] [--json OUT.json]

No variant sits in the corner both targets ask for (spacing <= 1.15x the scan's, loose CD 30 % below
deform-only's): the even ones (sampling plans, the repulsion term) are far from the scans on the
loose region, the close ones crowd their points (docs/RESULTS.md, "Even sampling plans" and
"Repulsion").  The loose-CD line is 0.7 x deform-only's loose CD over all the garments (the target is
per garment; docs/RESULTS.md has those figures).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"

#: file -> (label, family): the evaluations of docs/RESULTS.md that score one bundle each
VARIANTS = {
    "served_default.json": ("default (served)", "default"),
    "served_default_12600.json": ("12,600 steps", "default"),
    "served_pose_half_all.json": ("half pose encoder, all trained", "default"),
    "served_balance.json": ("patch balance term", "training term"),
    "served_spacing_w5_grid.json": ("repulsion, weight 5", "training term"),
    "served_spacing_grid.json": ("repulsion", "training term"),
    "served_spacing_far_grid.json": ("repulsion + far hinge", "training term"),
    "served_plan_mix5.json": ("plan, grid share 0.5", "sampling plan"),
    "served_plan_mix3.json": ("plan, grid share 0.3", "sampling plan"),
    "served_plan_even.json": ("plan, all even", "sampling plan"),
    "served_plan_trained_mix3.json": ("plan-trained, share 0.3", "sampling plan"),
    "served_spacing_plan3.json": ("repulsion on plan 0.3", "sampling plan"),
    "served_spacing_far_plan3.json": ("repulsion + hinge, plan 0.3", "sampling plan"),
}
DEFORM_ONLY = "served_deform_only_here.json"
SPACING_TARGET = 1.15
LOOSE_TARGET = 0.7  # x deform-only's loose CD


def points(results: Path = RESULTS) -> tuple[list[dict], float]:
    """[{file, label, family, spacing, loose_cd, cd, nml}] for each committed evaluation, and
    deform-only's loose CD (1e-4 m^2)."""
    rows = []
    for f, (label, family) in VARIANTS.items():
        p = results / f
        if not p.exists():
            continue
        o = json.loads(p.read_text())["overall"]
        rows.append({"file": f, "label": label, "family": family,
                     "spacing": o["gen_uniformity"] / o["gt_uniformity"], "loose_cd": o["loose_cd"],
                     "cd": o["cd"], "nml": o["nml"]})
    base = json.loads((results / DEFORM_ONLY).read_text())["overall"]["loose_cd"]
    return rows, base


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "img" / "spacing_tradeoff.png")
    ap.add_argument("--json", type=Path, default=None, help="also write the plotted figures here")
    a = ap.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, base = points()
    fig, ax = plt.subplots(figsize=(8.5, 6), dpi=120)
    marks = {"default": ("o", "tab:blue"), "training term": ("s", "tab:orange"), "sampling plan": ("^", "tab:green")}
    for fam, (m, c) in marks.items():
        sub = [r for r in rows if r["family"] == fam]
        ax.scatter([r["spacing"] for r in sub], [r["loose_cd"] for r in sub], marker=m, color=c, s=46, label=fam)
        for r in sub:
            ax.annotate(r["label"], (r["spacing"], r["loose_cd"]), textcoords="offset points", xytext=(5, 4),
                        fontsize=7)
    ax.axhline(base, color="grey", lw=1, ls=":")
    ax.annotate(f"deform-only {base:.2f}", (ax.get_xlim()[1], base), ha="right", va="bottom", fontsize=7,
                color="grey")
    ax.axhline(LOOSE_TARGET * base, color="tab:red", lw=1, ls="--")
    ax.axvline(SPACING_TARGET, color="tab:red", lw=1, ls="--")
    ax.fill_between([0, SPACING_TARGET], 0, LOOSE_TARGET * base, color="tab:red", alpha=0.08,
                    label="both targets (issue 9)")
    ax.set_xlim(0.8, max(r["spacing"] for r in rows) * 1.08)
    ax.set_ylim(LOOSE_TARGET * base * 0.9, max(r["loose_cd"] for r in rows) * 1.05)
    ax.set_xlabel("generated spacing CV / the scan's (target <= 1.15)")
    ax.set_ylabel("loose-region CD, 1e-4 m^2 (target: 0.7 x deform-only)")
    ax.set_title("Served bundles, 276 held-out frames: evenness against closeness on the loose region", fontsize=9)
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    a.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out)
    print(f"wrote {a.out} ({len(rows)} variants)")
    if a.json:
        a.json.write_text(json.dumps({"deform_only_loose_cd": base, "variants": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
