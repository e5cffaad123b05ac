#!/usr/bin/env python3
"""Which solver setting makes rivulet's fast particles: re-simulate dataset records with
`[solver]` overrides and compare the fast-particle share (bench/fast_particles.py's measure,
threshold from the record's frame 0) across variants.

Usage:
  python3 bench/fast_causes.py --rivulet BIN RECORD.safetensors [RECORD ...]
      [--variant NAME:key=value,key=value ...] [--fps 50] [--json OUT] [--work DIR]
Default variants: the record's own settings ("as recorded"), CFL factor 0.25, explicit
viscosity, no surface tension, no divergence solver, and output at 25 and 100 fps (frame
landing: steps are shortened to hit frame times). Every variant runs `BIN simulate
--threads 1`; shares are taken on the 50 fps frames (t = k/50) of each run.
"""
import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from fast_particles import fast_stats, floor_of, free_fall, gravity_of, load_record  # noqa: E402
from front import read_ply  # noqa: E402

DEFAULT_VARIANTS = [
    "as recorded:",
    "cfl 0.25:cfl_factor=0.25",
    "cfl 1.0:cfl_factor=1.0",
    "explicit viscosity:viscosity_method=\"explicit\"",
    "no surface tension:surface_tension=0.0",
    "no divergence solver:divergence_solver=false",
    "output 25 fps:@fps=25",
    "output 100 fps:@fps=100",
]


def with_solver(toml_text, overrides):
    """The scene TOML with `key = value` lines of [solver] replaced (or added)."""
    lines = toml_text.splitlines()
    start = next(i for i, l in enumerate(lines) if l.strip() == "[solver]")
    end = next((i for i in range(start + 1, len(lines)) if lines[i].lstrip().startswith("[")), len(lines))
    for k, v in overrides.items():
        pat = re.compile(r"^\s*%s\s*=" % re.escape(k))
        hit = [i for i in range(start + 1, end) if pat.match(lines[i])]
        if hit:
            lines[hit[0]] = "%s = %s" % (k, v)
        else:
            lines.insert(end, "%s = %s" % (k, v))
            end += 1
    return "\n".join(lines) + "\n"


def parse_variant(spec):
    name, _, rest = spec.partition(":")
    solver, opts = {}, {}
    for kv in filter(None, rest.split(",")):
        k, _, v = kv.partition("=")
        (opts if k.startswith("@") else solver)[k.lstrip("@")] = v
    return name, solver, opts


def run_variant(binary, rec_path, name, solver, opts, work):
    arrays, meta, scene = load_record(rec_path)
    x0, v0 = arrays["positions"][0], arrays["velocities"][0]
    _, _, vff = free_fall(x0, v0, floor_of(scene), gravity_of(scene))
    thr = 2 * vff
    fps = float(opts.get("fps", meta.get("fps", 50)))
    slug = re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_") or "base"
    d = os.path.join(work, meta["name"], slug)
    os.makedirs(d, exist_ok=True)
    toml = os.path.join(d, "scene.toml")
    with open(toml, "w") as f:
        f.write(with_solver(meta["scene_toml"], solver))
    out = os.path.join(d, "run")
    cmd = [binary, "simulate", toml, "--out", out, "--threads", "1", "--fps", "%g" % fps, "--force"]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - t0
    res = {"scene": meta["name"], "variant": name, "solver": solver, "fps": fps, "threshold": thr,
           "wall_s": wall, "rc": r.returncode}
    if r.returncode != 0:
        res["error"] = r.stderr.strip()[-400:]
        return res
    summ = json.load(open(os.path.join(out, "summary.json")))
    res["steps"] = summ.get("steps")
    frames = sorted(f for f in os.listdir(out) if f.startswith("fluid_") and f.endswith(".ply"))
    step = fps / 50.0
    speeds, speeds_all = [], []
    for i, f in enumerate(frames):
        p = read_ply(os.path.join(out, f))
        s = np.sqrt(p["vx"] ** 2 + p["vy"] ** 2 + p["vz"] ** 2)
        speeds_all.append(s)
        if abs(i / step - round(i / step)) < 1e-6:
            speeds.append(s)
    s50 = fast_stats(np.array(speeds), thr)
    sall = fast_stats(np.array(speeds_all), thr)
    res.update({"per_1000": s50["per_1000"], "max_speed": s50["max_speed"],
                "per_1000_all_frames": sall["per_1000"], "frames_50fps": len(speeds)})
    if not solver and not opts:
        rec_sp = np.linalg.norm(arrays["velocities"], axis=2)
        res["same_as_record"] = bool(len(speeds) == len(rec_sp)
                                     and np.allclose(np.array(speeds), rec_sp, atol=1e-4))
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("records", nargs="+")
    ap.add_argument("--rivulet", default="/work/baseline/rivulet")
    ap.add_argument("--variant", action="append", default=None,
                    help='NAME:key=value,... ([solver] keys; @fps=N for the output rate)')
    ap.add_argument("--work", default=None)
    ap.add_argument("--json")
    a = ap.parse_args()
    work = a.work or tempfile.mkdtemp(prefix="fast_causes_")
    variants = [parse_variant(v) for v in (a.variant or DEFAULT_VARIANTS)]
    rows = []
    for rec in a.records:
        for name, solver, opts in variants:
            r = run_variant(a.rivulet, rec, name, solver, opts, work)
            rows.append(r)
            print("%s %-22s %s" % (r["scene"], name, "rc %d %s" % (r["rc"], r.get("error", "")) if r["rc"] else
                  "per 1,000 %.1f (all frames %.1f) max %.1f m/s, %s steps, %.1f s%s" % (
                      r["per_1000"], r["per_1000_all_frames"], r["max_speed"], r["steps"], r["wall_s"],
                      "" if "same_as_record" not in r else ", same as record: %s" % r["same_as_record"])),
                  file=sys.stderr, flush=True)
    names = [v[0] for v in variants]
    scenes = list(dict.fromkeys(r["scene"] for r in rows))
    print("| scene | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    for s in scenes:
        cells = []
        for n in names:
            r = next(x for x in rows if x["scene"] == s and x["variant"] == n)
            cells.append("fail" if r["rc"] else "%.1f (%.1f m/s)" % (r["per_1000"], r["max_speed"]))
        print("| %s | %s |" % (s, " | ".join(cells)))
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"rivulet": a.rivulet, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
