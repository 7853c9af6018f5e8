"""The sweep's table and plot from its eval records (sweep.sh), the 50-label row from the
three-batch set's own record: python table.py RUNS_DIR OUT_DIR."""

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

runs, out = Path(sys.argv[1]), Path(sys.argv[2])
files = {0: "eval-sweep-0-heldout-3100.json", 10: "eval-sweep-10-heldout-3100.json",
         25: "eval-sweep-25-heldout-3100.json", 50: "eval-guesses-heldout-3100.json",
         100: "eval-sweep-100-heldout-3100.json"}  # fmt: skip
rows = []
for n, f in files.items():
    r = json.loads((runs / f).read_text())
    w = r["seed_plant"]["in_window"]
    fs = w["fused_seeder"]
    rows.append({
        "labels": n, "record": f,
        "seeding_aligned": 100 * r["alignment"]["seeding"]["aligned_share"],
        "growing_aligned": 100 * r["alignment"]["growing"]["aligned_share"],
        "codes_in_window": w["fused"]["codes_top1"], "codes_all": r["table2"]["F128"]["multi"]["top1"],
        "seed_plant_in_window": w["top1"], "fused_top1": fs["top1"],
        "decided": fs["decisions"]["decided"], "right": fs["decisions"]["right"],
        "answers_guessed": fs["decisions"]["assigned_answer_top1"],
    })  # fmt: skip
na = lambda x: "n/a" if x is None else f"{x:.1f}"  # noqa: E731
lines = ["| labelled images (seeding + bench) | seeding / grow rafts aligned | codes top-1 in the window (over all) | "
         "seed-plant top-1 in the window | fused seeder top-1 | decided at margin 3 (right) | "
         "answers, undecided guessed | record |",
         "|---|---|---|---|---|---|---|---|"]  # fmt: skip
for r in rows:
    lines.append(f"| {r['labels']} | {na(r['seeding_aligned'])}% / {na(r['growing_aligned'])}% | "
                 f"{na(r['codes_in_window'])}% ({na(r['codes_all'])}%) | {na(r['seed_plant_in_window'])}% | "
                 f"{na(r['fused_top1'])}% | {na(r['decided'])}% ({na(r['right'])}%) | {na(r['answers_guessed'])}% | "
                 f"`{r['record']}` |")  # fmt: skip
(out / "sweep.md").write_text("\n".join(lines) + "\n")
(out / "sweep.json").write_text(json.dumps(rows, indent=1) + "\n")
fig, ax = plt.subplots(figsize=(5.5, 3.4))
xs = [r["labels"] for r in rows]
for key, style, label in [("answers_guessed", "o-", "fused seeder: answers, undecided guessed"),
                          ("fused_top1", "v-", "fused seeder top-1"),
                          ("codes_in_window", "^-", "codes top-1 in the window (F=128)"),
                          ("growing_aligned", "s--", "grow rafts aligned"),
                          ("seeding_aligned", "d--", "seeding rafts aligned")]:  # fmt: skip
    ax.plot(xs, [r[key] for r in rows], style, label=label)
ax.axhline(95, color="grey", lw=0.8, ls=":")
ax.set_xlabel("labelled images, farm 3104 (0 hand-matched pairs)")
ax.set_ylabel("% on heldout farm 3100")
ax.set_ylim(80, 100)
ax.grid(alpha=0.3)
ax.legend(loc="lower right", fontsize=7)
fig.tight_layout()
fig.savefig(out / "sweep.png", dpi=120)
print("\n".join(lines))
