"""The markdown table of scripts/static-quality: OUT METHODS LOG... -> OUT/table.md (and stdout).

Per log: each method's own held-out scores and wall time, and once (from the first method's
eval.json) the baselines scored on the same held-out labels.
"""
import json
import os
import sys

out, methods, logs = sys.argv[1], sys.argv[2].split(), sys.argv[3:]
rows = [
    "| log | map | AUC | log loss | beam ends on p > 0.5 | beam ends in ROS occupied | time (s) |",
    "|---|---|---|---|---|---|---|",
]


def f(v, d):
    return "–" if v is None else f"{v:.{d}f}"


for log in logs:
    d = os.path.join(out, log)
    done = [m for m in methods if os.path.exists(os.path.join(d, m, "eval.json"))]
    for k, m in enumerate(done):
        maps = [(e["map"], e["metrics"]) for e in json.load(open(os.path.join(d, m, "eval.json")))["maps"]]
        t = float(open(os.path.join(d, m, "seconds.txt")).read().split()[-1])
        for j, (name, r) in enumerate(maps if k == 0 else maps[:1]):
            if j > 0 and name == maps[0][0]:
                continue  # ogm's own row is its baseline
            rows.append(
                f"| {log if k == 0 and j == 0 else ''} | {name} | {f(r['auc'], 4)} | "
                f"{f(r['log_loss'], 4)} | {f(r['hits_above_half'], 3)} | "
                f"{f(r['hits_marked_occupied'], 3)} | {f(t, 0) if j == 0 else ''} |"
            )
text = "\n".join(rows) + "\n"
open(os.path.join(out, "table.md"), "w").write(text)
print(text, end="")
