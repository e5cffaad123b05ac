#!/usr/bin/env python3
"""Markdown tables of dam_break.py result JSONs: one row per file, then medians over repeats
(files named NAME_rK.json are grouped by NAME)."""
import json, os, re, statistics, sys

cols = [("threads", "threads"), ("steps", "steps"),
        ("ms/step", "ms_per_step"), ("µs/(particle·step)", "us_per_particle_step"),
        ("µs wall/(sim s·particle)", "wall_per_sim_s_per_particle_us"), ("wall s", "wall_s"),
        ("x_f 0.25", "front_x_0.25"), ("x_f 0.5", "front_x_0.5"), ("x_f 0.75", "front_x_0.75"),
        ("p99 0.25", "front_p99_x_0.25"), ("p99 0.5", "front_p99_x_0.5"), ("p99 0.75", "front_p99_x_0.75"),
        ("ρ err avg %", "density_error_avg_pct"), ("ρ err max %", "density_error_max_pct"),
        ("max t>0 %", "density_error_max_pct_after_t0"),
        ("max step-mean %", "density_error_max_step_mean_pct"),
        ("max step-mean t>0 %", "density_error_max_step_mean_pct_after_t0"),
        ("max t≥0.05s %", "density_error_max_pct_after_0.05s"),
        ("max step-mean t≥0.05s %", "density_error_max_step_mean_pct_after_0.05s"),
        ("median step-max %", "density_error_step_max_median_pct"),
        ("p-iters", "pressure_iterations_mean"), ("other cores busy", "other_cores_busy")]


def val(r, k):
    if k == "other_cores_busy":
        return (r.get("cpu_contention") or {}).get(k)
    if k not in r and "series" in r and k.startswith("density_error_"):
        # older result files: derive from the per-step series
        s = r["series"]
        late = [i for i, t in enumerate(s["t"]) if t >= 0.05]
        if k == "density_error_max_pct_after_0.05s":
            return max(s["e_max_pct"][i] for i in late) if late else None
        if k == "density_error_max_step_mean_pct_after_0.05s":
            return max(s["e_mean_pct"][i] for i in late) if late else None
        if k == "density_error_step_max_median_pct":
            return statistics.median(s["e_max_pct"])
    return r.get(k)


def fmt(v):
    if isinstance(v, float):
        return ("%.4f" % v) if abs(v) < 10 else ("%.1f" % v)
    return str(v)


def table(rows):
    out = ["| run | " + " | ".join(c for c, _ in cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, r in rows:
        out.append("| %s | " % name + " | ".join(fmt(val(r, k)) for _, k in cols) + " |")
    return "\n".join(out)


runs = [(os.path.basename(p)[:-5], json.load(open(p))) for p in sys.argv[1:]]
print("### all runs\n")
print(table(runs))
groups = {}
for name, r in runs:
    groups.setdefault(re.sub(r"_r\d+$", "", name), []).append(r)
if any(len(g) > 1 for g in groups.values()):
    med = []
    for name, rs in groups.items():
        m = {}
        for _, k in cols:
            vs = [val(r, k) for r in rs if isinstance(val(r, k), (int, float))]
            m[k] = statistics.median(vs) if vs else None
        if m.get("cpu_contention") is None:
            m["cpu_contention"] = {"other_cores_busy": m.get("other_cores_busy")}
        med.append(("%s (median of %d)" % (name, len(rs)), m))
    print("\n### medians over repeats\n")
    print(table(med))
