"""The markdown table of scripts/static-quality: OUT METHODS LOG... -> OUT/table.md (and stdout).

Per log: each method's own held-out scores and wall time, and once (from the first method's
eval.json) the baselines scored on the same held-out labels.
"""
import json
import os
import sys

out, methods, logs = sys.argv[1], sys.argv[2].split(), sys.argv[3:]
rows = [
    "| log | map | AUC | log loss | beam ends on p > 0.5 | beam ends in ROS occupied | passes in ROS occupied | time (s) | of which fit (s) |",
    "|---|---|---|---|---|---|---|---|---|",
]


def f(v, d):
    return "–" if v is None else f"{v:.{d}f}"


def fit_seconds(report):
    """The hyperparameter fit's seconds in a map's report.json (None: no fit)."""
    for key in ("calibrated", "grf"):
        fit = (report.get(key) or {}).get("fit")
        if fit:
            return fit["seconds"]
    return None


for log in logs:
    d = os.path.join(out, log)
    done = [m for m in methods if os.path.exists(os.path.join(d, m, "eval.json"))]
    for k, m in enumerate(done):
        maps = [(e["map"], e["metrics"]) for e in json.load(open(os.path.join(d, m, "eval.json")))["maps"]]
        t = float(open(os.path.join(d, m, "seconds.txt")).read().split()[-1])
        fit_s = fit_seconds(json.load(open(os.path.join(d, m, "report.json"))))
        # A run stopped (SIGSTOP) for a while to let a benchmark have the machine: paused_s.txt
        # has the pause's seconds, taken off both times, which are then approximate ("≈").
        approx = ""
        paused = os.path.join(d, m, "paused_s.txt")
        if os.path.exists(paused):
            p = float(open(paused).read())
            t, approx = t - p, "≈"
            # A pause longer than the fit's own clock cannot have been inside it: the fit is kept.
            if fit_s is not None and fit_s > p:
                fit_s -= p
        for j, (name, r) in enumerate(maps if k == 0 else maps[:1]):
            if j > 0 and name == maps[0][0]:
                continue  # ogm's own row is its baseline
            rows.append(
                f"| {log if k == 0 and j == 0 else ''} | {name} | {f(r['auc'], 4)} | "
                f"{f(r['log_loss'], 4)} | {f(r['hits_above_half'], 3)} | "
                f"{f(r['hits_marked_occupied'], 3)} | {f(r.get('passes_marked_occupied'), 4)} | {approx + f(t, 0) if j == 0 else ''} | "
                f"{approx + f(fit_s, 0) if j == 0 else ''} |"
            )
# The bar for the default mrf-predict and grf: held-out AUC >= the blur's, log loss <= the
# blur's, and the ROS export marking >= 0.8 x as many held-out hit endpoints occupied as ogm's.
checks = ["", "| log | map | AUC ≥ blur | log loss ≤ blur | ROS occupied ≥ 0.8 × ogm |", "|---|---|---|---|---|"]
for log in logs:
    d = os.path.join(out, log)
    for m in ("mrf-predict", "grf"):
        path = os.path.join(d, m, "eval.json")
        if not os.path.exists(path):
            continue
        maps = dict((e["map"], e["metrics"]) for e in json.load(open(path))["maps"])
        me, blur, ogm = maps[m], maps["blur"], maps["ogm"]
        mark = lambda ok, a, b: f"{'yes' if ok else '**no**'} ({a:.4f} vs {b:.4f})"
        checks.append(
            f"| {log} | {m} | {mark(me['auc'] >= blur['auc'], me['auc'], blur['auc'])} | "
            f"{mark(me['log_loss'] <= blur['log_loss'], me['log_loss'], blur['log_loss'])} | "
            f"{mark(me['hits_marked_occupied'] >= 0.8 * ogm['hits_marked_occupied'], me['hits_marked_occupied'], 0.8 * ogm['hits_marked_occupied'])} |"
        )
text = "\n".join(rows + checks) + "\n"
open(os.path.join(out, "table.md"), "w").write(text)
print(text, end="")
