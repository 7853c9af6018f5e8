"""The table of docs/results.md ("A farm from another renderer") from run.sh's and adapt.sh's
records:  python table.py DIR   (DIR holds eval-*-outside-*.json; default: this directory)"""
import json
import sys
from pathlib import Path

d = Path(sys.argv[1] if len(sys.argv) > 1 else Path(__file__).parent)


def pct(x):
    return "n/a" if x is None else f"{x:.1f}%"


print("| scored on | models | seeding / grow rafts aligned | fitted vertices within 0.1 cell (seeding / grow) "
      "| codes top-1 in the window | seed-plant top-1 in the window | fused seeder top-1 "
      "| at margin 3: decided (right) | answers assigned one-to-one |")
print("|---|---|---|---|---|---|---|---|---|")
rows = [(f"outside-{s}", m, f"eval-{m}-outside-{s}.json") for m in ("models-wild", "models") for s in (5000, 5100)]
rows.append(("outside-5000", "models-wild adapted on farm 5001: 50 labels, 6 self-training rounds",
             "eval-outside-50-r6-outside-5000.json"))  # adapt.sh
rows.append(("outside-5100", "models-wild adapted on farm 5101: 50 labels (seeds on 5), no self-training",
             "eval-outside-5101-50-s5-outside-5100.json"))  # seeds.sh
for farm, models, name in rows:
    if not (d / name).exists():
        continue
    e = json.loads((d / name).read_text())
    a = e["alignment"]
    w = e["seed_plant"]["in_window"]
    fs = w["fused_seeder"]
    dec = fs["decisions"]
    print(f"| {farm} | {models} | {pct(100 * a['seeding']['aligned_share'])} / "
          f"{pct(100 * a['growing']['aligned_share'])} | {pct(a['seeding']['fitted_vertex_accuracy'])} / "
          f"{pct(a['growing']['fitted_vertex_accuracy'])} | {pct(w['fused']['codes_top1'])} | {pct(w['top1'])} | "
          f"{pct(fs['top1'])} | {pct(dec['decided'])} ({pct(dec['right'])}) | {pct(dec['assigned_answer_top1'])} |")
