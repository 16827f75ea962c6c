"""models.results: the variants' table from `drape eval` JSONs, run or bundle evaluations."""

from __future__ import annotations

import json

from models.results import collect, improvement, main, table


def _row(cd, served=False):
    r = {"cd": cd, "nml": 1.0, "loose_cd": 2 * cd, "uniformity": 0.7, "frames": 3}
    if served:
        r.update(gen_uniformity=0.6, gt_uniformity=0.5, leg_holes=0.01, leg_holes_max=0.04, below_floor=0.0,
                 in_seat=0.0)
    return r


def test_run_and_bundle_evaluations_make_one_table(tmp_path):
    run = {"garments": {"skirt": _row(4.0)}, "overall": _row(4.0)}
    bundle = {"garments": {"skirt": _row(3.0, True)}, "overall": _row(3.0, True),
              "motions": {"squat": _row(5.0, True), "walk": _row(2.0, True)}}
    (tmp_path / "d.json").write_text(json.dumps(run))
    (tmp_path / "h.json").write_text(json.dumps(bundle))
    res = collect({"hybrid": tmp_path / "h.json", "deform-only": tmp_path / "d.json"})
    assert set(res["hybrid"]) == {"skirt", "overall", "motions"} and "motions" not in res["deform-only"]
    assert abs(improvement(res)["skirt"]["cd"] - 0.25) < 1e-9 and "motions" not in improvement(res)
    md = table(res)
    assert "| skirt | hybrid | 3.000 |" in md and "| skirt | deform-only | 4.000 |" in md
    assert "| skirt | hybrid | 0.600 | 0.500 | 1.20x | 1.0% / 4.0% | 0.00% |" in md  # the served figures
    assert "| squat | 5.000 |" in md and "hybrid, per motion class" in md
    assert main(["--eval", f"hybrid={tmp_path / 'h.json'}", "--json", str(tmp_path / "o.json"),
                 "--table", str(tmp_path / "t.md")]) == 0
    assert json.loads((tmp_path / "o.json").read_text())["hybrid"]["motions"]["walk"]["cd"] == 2.0
