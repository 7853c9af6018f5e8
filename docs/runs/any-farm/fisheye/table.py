"""The table of docs/results.md ("Fisheye cameras") from run.sh's records:
  python table.py DIR   (DIR holds eval-fisheye-*.json; default: this directory)"""
import json
import sys
from pathlib import Path

d = Path(sys.argv[1] if len(sys.argv) > 1 else Path(__file__).parent)


def pct(x):
    return "n/a" if x is None else f"{x:.1f}%"


print("| farm (models) | grower lens | seeding / grow rafts aligned | codes top-1 (1-vs-1) "
      "| seed-plant top-1 in the window | fused seeder top-1 | at margin 3: decided (right) "
      "| answers assigned one-to-one |")
print("|---|---|---|---|---|---|---|---|")
rows = [(farm, models, lens, f"eval-fisheye-{farm}-{lens}.json")
        for farm, models in (("paper-3401", "models"), ("heldout-3410", "models-wild"))
        for lens in ("pinhole", "fisheye")]  # fmt: skip
rows.append(("heldout-3410", "models-wild, alignment adapted on 45 labels of fisheye farm 3411", "fisheye",
             "eval-fisheye-heldout-3410-fisheye-adapted-50.json"))  # adapt.sh
for lens in ("fisheye", "pinhole"):  # wild.sh
    rows.append(("heldout-3410", "models-wild, alignment fine-tuned on 140 labels of wild farm 3420, half fisheye", lens,
                 f"eval-fisheye-heldout-3410-{lens}-wild-fisheye-160.json"))
for farm, models, lens, name in rows:
    e = json.loads((d / name).read_text())
    a = e["alignment"]
    w = e["seed_plant"]["in_window"]
    fs = w["fused_seeder"]
    dec = fs["decisions"]
    print(f"| {farm} ({models}) | {lens} | {pct(100 * a['seeding']['aligned_share'])} / "
          f"{pct(100 * a['growing']['aligned_share'])} | {pct(e['top1'])} ({pct(e['one_vs_one'])}) | "
          f"{pct(w['top1'])} | {pct(fs['top1'])} | {pct(dec['decided'])} ({pct(dec['right'])}) | "
          f"{pct(dec['assigned_answer_top1'])} |")
