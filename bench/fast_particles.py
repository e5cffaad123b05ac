#!/usr/bin/env python3
"""Fast particles in rivulet datasets, side by side with SPlisHSPlasH on the same scenes.

Measure (per scene): v0 = fastest initial particle speed, H = highest initial particle above
the container floor, free-fall speed v_ff = sqrt(v0^2 + 2 g H); a particle is *fast* when its
speed ever exceeds 2 v_ff. The share is fast particles per 1,000 particles, over all recorded
50 fps frames (frame 0 included).

(a) For every record of each rivulet dataset folder: particles, v0, H, threshold, max speed,
    share per 1,000.
(b) For chosen records (--peer): the same scene in SPlisHSPlasH 2.19 (pysplishsplash, DFSPH):
    - the record's frame-0 positions and velocities as a partio BGEO particle file
      (FluidModels/particleFile; any extension but .obj is read by partio, `position` and
      `velocity`). After init the positions match the record exactly but every velocity is 0
      (SimulatorBase::initFluidData applies the model's `initialVelocity`, here 0, after
      reading the file), so the script sets the velocities per particle through the Python API
      and checks both (`initial_state_error` in the JSON);
    - the record's box container as a wall box (Akinci 2012 boundary particles);
    - the scene's density, viscosity and solver settings: maxError / maxErrorV / CFL factor /
      max step from the record's [solver] table (Liquid3D: 0.01 % / 0.1 % / 0.5 / 5 ms),
      Weiler 2018 implicit viscosity (viscoMaxIter / viscoMaxError from the record), Akinci
      2013 surface tension with the record's coefficient (0.2);
    - run headless on one thread; the same measure on 50 fps frames, where frame k is the
      state after the first step with t >= k/50 (as SPlisHSPlasH's own partio export), and
      also over every simulation step (from the step callback).
(c) A markdown table on stdout (and --md FILE) and JSON (--json FILE).

Usage:
  python3 bench/fast_particles.py DATASET [DATASET ...] [--peer all|N|NAME,NAME]
      [--json OUT.json] [--md OUT.md] [--rivulet BIN --generate]
  --generate: create missing dataset folders first with
      BIN dataset --out DIR --train 6 --val 2 --seconds 2 --seed 11 --threads 1
Needs numpy, safetensors and, for --peer, pysplishsplash 2.19.0 (bench/splishsplash/README.md).
"""
import argparse
import gzip
import json
import os
import struct
import subprocess
import sys
import tempfile
import time
import tomllib

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
CHILD_ENV = "RIVULET_FAST_PEER_CHILD"
GL_DISPATCH_CANDIDATES = [
    "/usr/lib/x86_64-linux-gnu/libGLdispatch.so.0",
    "/usr/lib/aarch64-linux-gnu/libGLdispatch.so.0",
    "/usr/lib64/libGLdispatch.so.0",
]

# ---------------------------------------------------------------------------------------------
# records and the measure


def load_record(path):
    from safetensors import safe_open
    from safetensors.numpy import load_file

    with safe_open(path, "np") as f:
        meta = json.loads(f.metadata()["rivulet"])
    arrays = load_file(path)
    scene = tomllib.loads(meta["scene_toml"])
    return arrays, meta, scene


def gravity_of(scene):
    g = scene.get("solver", {}).get("gravity", [0.0, -9.81, 0.0])
    return float(np.linalg.norm(g))


def floor_of(scene):
    c = scene.get("container", {})
    if c.get("shape") != "box":
        raise SystemExit("only box containers are supported, got %r" % c.get("shape"))
    return float(c["min"][1])


def free_fall(x0, v0, floor_y, g):
    """(v0, H, v_ff): fastest initial speed, highest initial particle above the floor."""
    vmax0 = float(np.linalg.norm(v0, axis=1).max())
    h = float(x0[:, 1].max() - floor_y)
    return vmax0, h, float(np.sqrt(vmax0 ** 2 + 2.0 * g * max(h, 0.0)))


def fast_stats(speeds, threshold):
    """speeds: (frames, n). Share per 1,000 of particles above threshold in any frame."""
    ever = (speeds > threshold).any(axis=0)
    return {
        "max_speed": float(speeds.max()),
        "fast_particles": int(ever.sum()),
        "per_1000": 1000.0 * float(ever.mean()),
        "fast_frames": int((speeds > threshold).any(axis=1).sum()),
        "first_fast_frame": int(np.argmax((speeds > threshold).any(axis=1))) if ever.any() else None,
    }


def measure_record(path):
    arrays, meta, scene = load_record(path)
    x = arrays["positions"]
    v = arrays["velocities"]
    g = gravity_of(scene)
    v0, h, vff = free_fall(x[0], v[0], floor_of(scene), g)
    speeds = np.linalg.norm(v, axis=2)
    st = fast_stats(speeds, 2.0 * vff)
    shapes = [f.get("shape") for f in scene.get("fluid", [])]
    row = {
        "file": os.path.abspath(path),
        "name": meta.get("name"),
        "shapes": shapes,
        "particles": int(x.shape[1]),
        "frames": int(x.shape[0]),
        "fps": float(meta.get("fps", 50)),
        "v0": v0,
        "H": h,
        "v_ff": vff,
        "threshold": 2.0 * vff,
        "density": float(arrays["rest_density"][0]),
        "viscosity": float(arrays["viscosity"][0]),
        "solver_stats": json.loads(meta.get("solver_stats", "{}")),
    }
    row.update(st)
    return row


def dataset_records(folder):
    man = os.path.join(folder, "manifest.json")
    if os.path.exists(man):
        with open(man) as f:
            m = json.load(f)
        return [os.path.join(folder, s["file"]) for s in m["scenes"]]
    out = []
    for root, _, files in os.walk(folder):
        out += [os.path.join(root, f) for f in files if f.endswith(".safetensors")]
    return sorted(out)


# ---------------------------------------------------------------------------------------------
# SPlisHSPlasH scene


BOX_OBJ = """# unit box [-0.5,0.5]^3, 12 triangles, outward normals
v -0.5 -0.5 -0.5
v 0.5 -0.5 -0.5
v 0.5 0.5 -0.5
v -0.5 0.5 -0.5
v -0.5 -0.5 0.5
v 0.5 -0.5 0.5
v 0.5 0.5 0.5
v -0.5 0.5 0.5
f 1 3 2
f 1 4 3
f 5 6 7
f 5 7 8
f 1 2 6
f 1 6 5
f 4 8 7
f 4 7 3
f 1 5 8
f 1 8 4
f 2 3 7
f 2 7 6
"""


def write_bgeo(path, x, v):
    """Houdini classic BGEO v5 as partio reads it (wdas/partio BGEO.cpp; the same layout as
    rivulet's crates/particles bgeo writer): big-endian header, point attributes `velocity`
    (vector 3) and `id` (int), records of x y z w + attributes, trailing 0x00 0xff; gzipped
    like SPlisHSPlasH's own partio output."""
    n = len(x)

    def attr(name, size, ty):
        return struct.pack(">H", len(name)) + name.encode() + struct.pack(">Hi", size, ty) + b"\0\0\0\0" * size

    head = b"Bgeo" + b"V" + struct.pack(">9i", 5, n, 0, 0, 0, 2, 0, 0, 0)
    head += attr("velocity", 3, 5) + attr("id", 1, 1)
    rec = np.zeros(n, dtype=[("p", ">f4", 4), ("v", ">f4", 3), ("id", ">i4")])
    rec["p"][:, :3] = x
    rec["p"][:, 3] = 1.0
    rec["v"] = v
    rec["id"] = np.arange(n)
    with gzip.open(path, "wb") as f:
        f.write(head + rec.tobytes() + b"\x00\xff")


def parse_overrides(items):
    out = {}
    for it in items or []:
        k, _, v = it.partition("=")
        out[k] = json.loads(v)
    return out


def peer_scene(rec_path, out_dir, fps, overrides=None):
    arrays, meta, scene = load_record(rec_path)
    s = scene["solver"]
    c = scene["container"]
    if c.get("shape") != "box":
        raise SystemExit("%s: only box containers can be rebuilt, got %r" % (rec_path, c.get("shape")))
    if scene.get("obstacle") or scene.get("boundary"):
        raise SystemExit("%s: obstacles / extra boundaries are not rebuilt" % rec_path)
    dens = arrays["rest_density"]
    visc = arrays["viscosity"]
    if np.ptp(dens) > 1e-3 or np.ptp(visc) > 1e-9:
        raise SystemExit("%s: per-particle density/viscosity differ; one SPlisHSPlasH material only" % rec_path)
    x0 = arrays["positions"][0].astype(np.float64)
    v0 = arrays["velocities"][0].astype(np.float64)
    pfile = os.path.join(out_dir, "fluid_frame0.bgeo")
    write_bgeo(pfile, x0, v0)
    box = os.path.join(out_dir, "box.obj")
    with open(box, "w") as f:
        f.write(BOX_OBJ)
    lo, hi = np.array(c["min"], float), np.array(c["max"], float)
    cfg = {
        "particleRadius": float(s["particle_radius"]),
        "simulationMethod": 4,  # DFSPH
        "gravitation": [float(g) for g in s["gravity"]],
        "timeStepSize": 0.001,
        "cflMethod": 1,
        "cflFactor": float(s["cfl_factor"]),
        "cflMaxTimeStepSize": float(s["max_time_step"]),
        "cflMinTimeStepSize": float(s["min_time_step"]),
        "maxIterations": int(s["max_iterations"]),
        "maxError": float(s["max_error_pct"]),
        "maxIterationsV": int(s["max_iterations_v"]),
        "maxErrorV": float(s["max_error_v_pct"]),
        "enableDivergenceSolver": bool(s["divergence_solver"]),
        "boundaryHandlingMethod": 0,  # Akinci 2012
        "stopAt": float(scene["duration"]),
        "enablePartioExport": False,
        "enableVTKExport": False,
        "enableRigidBodyExport": False,
        "enableStateExport": False,
    }
    visc_method = {"implicit": 6, "explicit": 1}[s["viscosity_method"]]  # Weiler 2018 / Standard
    mat = {
        "id": "Fluid",
        "density0": float(dens[0]),
        "viscosity": float(visc[0]),
        "viscosityMethod": visc_method,
        "viscoMaxIter": int(s["viscosity_max_iterations"]),
        "viscoMaxError": float(s["viscosity_tolerance"]),
        "viscosityBoundary": 0.0,
        "surfaceTensionMethod": 2 if float(s.get("surface_tension", 0)) > 0 else 0,  # Akinci 2013
        "surfaceTension": float(s.get("surface_tension", 0)),
        "surfaceTensionBoundary": 0.0,
        "vorticityMethod": 0,
        "dragMethod": 0,
        "elasticityMethod": 0,
    }
    for k, v in (overrides or {}).items():
        if k in mat:
            mat[k] = v
        elif k in cfg:
            cfg[k] = v
        else:
            raise SystemExit("--peer-set %s: not a Configuration or material key of this scene" % k)
    sc = {
        "Configuration": cfg,
        "Materials": [mat],
        "RigidBodies": [{
            "geometryFile": box,
            "translation": ((lo + hi) / 2).tolist(),
            "rotationAxis": [1, 0, 0],
            "rotationAngle": 0,
            "scale": (hi - lo).tolist(),
            "isDynamic": False,
            "isWall": True,
            "mapInvert": True,
            "mapThickness": 0.0,
            "mapResolution": [20, 20, 20],
        }],
        "FluidModels": [{
            "id": "Fluid",
            "particleFile": pfile,
            "translation": [0, 0, 0],
            "rotationAxis": [1, 0, 0],
            "rotationAngle": 0,
            "scale": [1, 1, 1],
            "initialVelocity": [0, 0, 0],
        }],
    }
    path = os.path.join(out_dir, "scene.json")
    with open(path, "w") as f:
        json.dump(sc, f, indent=1)
    return path, sc, x0, v0, scene


def find_gl_dispatch():
    for c in GL_DISPATCH_CANDIDATES:
        if os.path.exists(c):
            return c
    return None


def run_peer(rec_path, out_json, work, threads, overrides=()):
    """Run the peer in a child interpreter with the environment pysplishsplash needs."""
    env = dict(os.environ)
    env["OMP_NUM_THREADS"] = str(threads)
    env["OMP_WAIT_POLICY"] = "PASSIVE"
    gl = find_gl_dispatch()
    if gl is None:
        raise SystemExit("libGLdispatch.so.0 not found (apt-get install -y libglvnd0 libgl1 libglx0)")
    env["LD_PRELOAD"] = gl + (":" + env["LD_PRELOAD"] if env.get("LD_PRELOAD") else "")
    env[CHILD_ENV] = "1"
    cmd = [sys.executable, os.path.abspath(__file__), "--peer-child", rec_path, "--json", out_json, "--work", work]
    for o in overrides:
        cmd += ["--peer-set", o]
    with open(os.path.join(work, "child.log"), "w") as log:
        r = subprocess.run(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
    if r.returncode != 0:
        raise SystemExit("peer run failed for %s (rc %d); see %s/child.log" % (rec_path, r.returncode, work))
    with open(out_json) as f:
        return json.load(f)


def set_params(obj, values):
    """Set ParameterObject values by name (headless pysplishsplash 2.19 ignores the scene's
    TimeStep and material keys, see bench/splishsplash/README.md); returns those applied."""
    import pysplishsplash as sph

    T = sph.ParameterObject.DataTypes
    names = {obj.getName(i): i for i in range(obj.numParameters())}
    applied = {}
    for k, v in values.items():
        if k not in names or isinstance(v, (list, str)):
            continue
        i = names[k]
        t = obj.getType(i)
        if t == T.BOOL:
            obj.setValueBool(i, bool(v))
        elif t in (T.FLOAT, T.DOUBLE):
            obj.setValueFloat(i, float(v))
        elif t in (T.INT8, T.INT16, T.INT32, T.ENUM):
            obj.setValueInt(i, int(v))
        elif t in (T.UINT8, T.UINT16, T.UINT32):
            obj.setValueUInt(i, int(v))
        else:
            continue
        applied[k] = v
    return applied


def get_params(obj, keys):
    import pysplishsplash as sph

    T = sph.ParameterObject.DataTypes
    out = {}
    for i in range(obj.numParameters()):
        k = obj.getName(i)
        if k not in keys:
            continue
        t = obj.getType(i)
        if t == T.BOOL:
            out[k] = bool(obj.getValueBool(i))
        elif t in (T.FLOAT, T.DOUBLE):
            out[k] = float(obj.getValueFloat(i))
        elif t in (T.INT8, T.INT16, T.INT32, T.ENUM):
            out[k] = int(obj.getValueInt(i))
        elif t in (T.UINT8, T.UINT16, T.UINT32):
            out[k] = int(obj.getValueUInt(i))
    return out


def peer_child(rec_path, out_json, work, overrides):
    import pysplishsplash as sph

    os.makedirs(work, exist_ok=True)
    arrays_meta = measure_record(rec_path)
    fps = arrays_meta["fps"]
    scene_path, sc, x0, v0, rscene = peer_scene(rec_path, work, fps, overrides)
    cfg, mat = sc["Configuration"], sc["Materials"][0]
    base = sph.Exec.SimulatorBase()
    base.init(sceneFile=scene_path, programName="rivulet-fast-peer", useCache=False, outputDir=work,
              initialPause=False, useGui=False, stopAt=cfg["stopAt"])
    base.setValueFloat(base.STOP_AT, cfg["stopAt"])
    base.initSimulation()
    sim = sph.Simulation.getCurrent()
    fm = sim.getFluidModel(0)
    tm = sph.TimeManager.getCurrent()
    ts = sim.getTimeStep()
    st_names = {m.id: m.name for m in sim.getSurfaceTensionMethods()}
    vi_names = {m.id: m.name for m in sim.getViscosityMethods()}
    if mat["surfaceTensionMethod"] and "Akinci" not in st_names.get(mat["surfaceTensionMethod"], ""):
        raise SystemExit("surface tension id %d is %r" % (mat["surfaceTensionMethod"], st_names))
    conf = {k: v for k, v in cfg.items() if not isinstance(v, list)}
    applied = {"timestep": set_params(ts, conf),
               "simulation": set_params(sim, {k: v for k, v in conf.items()
                                              if k not in ("simulationMethod", "boundaryHandlingMethod")}),
               "fluid": set_params(fm, {k: mat[k] for k in ("density0",)})}
    applied["viscosity"] = set_params(fm.getViscosityBase(), mat)
    if fm.getSurfaceTensionBase() is not None:
        applied["surface_tension"] = set_params(fm.getSurfaceTensionBase(), mat)
    n = fm.numActiveParticles()
    if n != len(x0):
        raise SystemExit("SPlisHSPlasH loaded %d particles, the record has %d" % (n, len(x0)))
    ids = np.array(fm.getFieldBuffer("id"), copy=True)[:n]
    xb = np.array(fm.getFieldBuffer("position"), copy=True)[:n]
    pos_err = float(np.abs(xb - x0[ids]).max())
    v_file = np.array(fm.getFieldBuffer("velocity"), copy=True)[:n]
    vel_err_file = float(np.abs(v_file - v0[ids]).max())
    vel_max_file = float(np.abs(v_file).max())
    # SPlisHSPlasH adds the model's initialVelocity to the file's velocities; set them exactly
    for i in range(n):
        fm.setVelocity(i, v0[ids[i]])
        fm.setVelocity0(i, v0[ids[i]])
    vb = np.array(fm.getFieldBuffer("velocity"), copy=True)[:n]
    vel_err = float(np.abs(vb - v0[ids]).max())
    if pos_err > 1e-5 or vel_err > 1e-5:
        raise SystemExit("initial state differs from the record: position %.3g, velocity %.3g" % (pos_err, vel_err))

    thr = arrays_meta["threshold"]
    dt_frame = 1.0 / fps
    nframes = arrays_meta["frames"]
    st = {"steps": 0, "next_frame": 1, "frames": [np.linalg.norm(v0, axis=1)], "frame_t": [0.0],
          "ever_step": np.zeros(n, bool), "max_step": float(np.linalg.norm(v0, axis=1).max()),
          "dts": [], "iters": [], "iters_v": [], "e_sum": 0.0, "e_cnt": 0, "e_max": 0.0,
          "fast_step_log": [], "nan_t": None, "nan_step": None, "nan_particles": 0}
    rho0 = mat["density0"]

    def cb():
        st["steps"] += 1
        t = float(tm.getTime())
        idx = np.array(fm.getFieldBuffer("id"), copy=False)[:n]
        vel = np.array(fm.getFieldBuffer("velocity"), copy=False)[:n]
        sp = np.full(n, np.nan)
        sp[idx] = np.linalg.norm(vel, axis=1)
        if st["nan_t"] is None and not np.isfinite(sp).all():
            # SPlisHSPlasH blew up (NaN velocities); later states do not count
            st["nan_t"] = t
            st["nan_step"] = st["steps"]
            st["nan_particles"] = int((~np.isfinite(sp)).sum())
        if st["nan_t"] is not None:
            return
        fast = sp > thr
        if fast.any() and len(st["fast_step_log"]) < 200:
            st["fast_step_log"].append([t, int(fast.sum()), float(sp.max())])
        st["ever_step"] |= fast
        st["max_step"] = max(st["max_step"], float(sp.max()))
        rho = np.array(fm.getFieldBuffer("density"), copy=False)[:n]
        e = np.maximum(rho / rho0 - 1.0, 0.0)
        st["e_sum"] += float(e.sum())
        st["e_cnt"] += n
        st["e_max"] = max(st["e_max"], float(e.max()))
        st["dts"].append(float(tm.getTimeStepSize()))
        try:
            st["iters"].append(int(ts.getValueInt(ts.SOLVER_ITERATIONS)))
            st["iters_v"].append(int(ts.getValueInt(ts.SOLVER_ITERATIONS_V)))
        except Exception:
            pass
        # frame k is the state after the first step with t >= k/fps (SPlisHSPlasH's export rule)
        while st["next_frame"] < nframes and t >= st["next_frame"] * dt_frame - 1e-9:
            st["frames"].append(sp.copy())
            st["frame_t"].append(t)
            st["next_frame"] += 1

    base.setTimeStepCB(cb)
    t0 = time.perf_counter()
    base.runSimulation()
    wall = time.perf_counter() - t0
    effective = {"timestep": get_params(ts, conf), "viscosity": get_params(fm.getViscosityBase(), mat),
                 "fluid": get_params(fm, mat)}
    if fm.getSurfaceTensionBase() is not None:
        effective["surface_tension"] = get_params(fm.getSurfaceTensionBase(), mat)
    speeds = np.array(st["frames"])
    fr = fast_stats(speeds, thr)
    res = {
        "name": arrays_meta["name"],
        "particles": n,
        "threshold": thr,
        "frames": int(len(speeds)),
        "frame_times_last": st["frame_t"][-1],
        "frames_stats": fr,
        "steps_stats": {"max_speed": st["max_step"], "fast_particles": int(st["ever_step"].sum()),
                        "per_1000": 1000.0 * float(st["ever_step"].mean())},
        "steps": st["steps"],
        "blew_up_at_t": st["nan_t"],
        "blew_up_at_step": st["nan_step"],
        "nan_particles_first": st["nan_particles"],
        "dt_mean": float(np.mean(st["dts"])) if st["dts"] else None,
        "dt_min": float(np.min(st["dts"])) if st["dts"] else None,
        "pressure_iterations_mean": float(np.mean(st["iters"])) if st["iters"] else None,
        "divergence_iterations_mean": float(np.mean(st["iters_v"])) if st["iters_v"] else None,
        "density_error_avg_pct": 100 * st["e_sum"] / max(1, st["e_cnt"]),
        "density_error_max_pct": 100 * st["e_max"],
        "wall_s": wall,
        "initial_state_error": {"position": pos_err, "velocity": vel_err,
                                "velocity_as_read_from_file": vel_err_file,
                                "max_abs_velocity_as_read_from_file": vel_max_file},
        "fast_step_log": st["fast_step_log"],
        "scene": sc,
        "params_set": applied,
        "params_effective": effective,
        "methods": {"viscosity": vi_names.get(mat["viscosityMethod"]),
                    "surface_tension": st_names.get(mat["surfaceTensionMethod"])},
    }
    np.save(os.path.join(work, "peer_frame_speeds.npy"), speeds.astype(np.float32))
    if sim.numberOfBoundaryModels() > 0:
        # SPlisHSPlasH's Akinci boundary particles (RegularTriangle sampling), for comparisons
        bm = sim.getBoundaryModel(0)
        b = np.array([np.asarray(bm.getPosition(i), dtype=np.float64).ravel()
                      for i in range(int(bm.numberOfParticles()))])
        np.save(os.path.join(work, "peer_boundary.npy"), b.astype(np.float32))
        res["boundary_particles"] = int(len(b))
    base.cleanup()
    with open(out_json, "w") as f:
        json.dump(res, f, indent=1)


# ---------------------------------------------------------------------------------------------
# tables


def fmt(v, d=2):
    return "-" if v is None else ("%.*f" % (d, v))


def dataset_table(label, rows):
    out = ["### %s" % label, "",
           "| scene | shapes | particles | v0 m/s | H m | threshold 2√(v0²+2gH) m/s | max speed m/s | fast particles | per 1,000 |",
           "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append("| %s | %s | %d | %.2f | %.2f | %.2f | %.2f | %d | %.1f |" % (
            r["name"], "+".join(r["shapes"]), r["particles"], r["v0"], r["H"], r["threshold"],
            r["max_speed"], r["fast_particles"], r["per_1000"]))
    s = [r["per_1000"] for r in rows]
    out.append("")
    out.append("Scenes with any fast particle: %d of %d; per 1,000: median %.1f, max %.1f." % (
        sum(1 for r in rows if r["fast_particles"]), len(rows), float(np.median(s)), max(s)))
    return "\n".join(out)


def side_table(pairs):
    out = ["| scene | particles | threshold m/s | rivulet max speed | rivulet per 1,000 (frames) "
           "| peer max speed (frames / steps) | peer per 1,000 (frames) | peer per 1,000 (steps) "
           "| ratio rivulet/peer (frames) | ≤ 1.5× peer | ≤ 7 | peer steps | peer ρ err avg / max % | peer NaN at t |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for label, r, p in pairs:
        pf, ps = p["frames_stats"], p["steps_stats"]
        ratio = ("%.2f" % (r["per_1000"] / pf["per_1000"])) if pf["per_1000"] > 0 else (
            "-" if r["per_1000"] == 0 else "∞")
        nan = p.get("blew_up_at_t") is not None
        goal = ("yes" if r["per_1000"] <= 1.5 * pf["per_1000"] + 1e-9 else "no") + (" (peer NaN)" if nan else "")
        goal += " | " + ("yes" if r["per_1000"] <= 7.0 else "no")
        out.append("| %s %s | %d | %.2f | %.2f | %.1f | %.2f / %.2f | %.1f | %.1f | %s | %s | %d | %.4f / %.2f | %s |" % (
            label, r["name"], r["particles"], r["threshold"], r["max_speed"], r["per_1000"],
            pf["max_speed"], ps["max_speed"], pf["per_1000"], ps["per_1000"], ratio, goal, p["steps"],
            p["density_error_avg_pct"], p["density_error_max_pct"],
            "-" if p.get("blew_up_at_t") is None else "%.3f s" % p["blew_up_at_t"]))
    return "\n".join(out)


def render(result):
    md = ["## Fast particles", "", "Made by `%s`." % result.get("command", "bench/fast_particles.py"), "",
          "Measure: " + result["definition"] + ".", ""]
    for label, d in result["datasets"].items():
        md += [dataset_table("%s (`%s`)" % (label, d["folder"]), d["scenes"]), ""]
    if result["peer"]:
        pairs = []
        for e in result["peer"]:
            pairs.append((e["dataset"], e["rivulet"], e["peer"]))
            # the other datasets' record of the same scene, against the same peer run
            for label, d in result["datasets"].items():
                if label == e["dataset"]:
                    continue
                pairs += [(label, r2, e["peer"]) for r2 in d["scenes"] if r2["name"] == e["rivulet"]["name"]]
        md += ["### Side by side with SPlisHSPlasH 2.19 (same initial particles, container and settings)", "",
               "Peer frames: the state after the first step with t ≥ k/50; peer steps: every simulation "
               "step (step callback). A peer run that turned NaN counts only the states before it." +
               (" Peer overrides: %s." % ", ".join("`%s`" % o for o in result["peer_set"])
                if result.get("peer_set") else ""), "",
               side_table(pairs), ""]
    return "\n".join(md)


def choose_peer(rows, spec):
    if not spec:
        return []
    if spec == "all":
        return rows
    if spec.isdigit():
        return rows[:int(spec)]
    names = spec.split(",")
    return [r for r in rows if r["name"] in names or os.path.basename(r["file"]) in names]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("datasets", nargs="*", help="rivulet dataset folders (label=DIR to name one)")
    ap.add_argument("--peer", default=None,
                    help="records of the FIRST dataset to rebuild in SPlisHSPlasH: all, N (first N), or names")
    ap.add_argument("--peer-threads", type=int, default=1)
    ap.add_argument("--rivulet", default="/work/baseline/rivulet", help="rivulet binary for --generate")
    ap.add_argument("--generate", action="store_true", help="generate missing dataset folders (seed 11, 6+2, 2 s)")
    ap.add_argument("--work", default=None, help="folder for peer scenes and logs (default: temp)")
    ap.add_argument("--json")
    ap.add_argument("--md")
    ap.add_argument("--peer-set", action="append", default=[], metavar="KEY=JSON",
                    help="override a SPlisHSPlasH Configuration/material key, e.g. viscosityMethod=1")
    ap.add_argument("--from-json", default=None, metavar="FILE",
                    help="only re-render the tables of a result JSON written by --json")
    ap.add_argument("--peer-child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()

    if a.peer_child:
        if os.environ.get(CHILD_ENV) != "1":
            raise SystemExit("--peer-child is internal")
        peer_child(a.peer_child, a.json, a.work, parse_overrides(a.peer_set))
        return

    if a.from_json:
        with open(a.from_json) as f:
            result = json.load(f)
        text = render(result)
        print(text)
        if a.md:
            with open(a.md, "w") as f:
                f.write(text + "\n")
        return

    labelled = []
    for d in a.datasets:
        label, _, path = d.rpartition("=")
        labelled.append((label or os.path.basename(os.path.normpath(path)), path))
    if not labelled:
        ap.error("give at least one dataset folder")
    for label, d in labelled:
        if a.generate and not os.path.exists(os.path.join(d, "manifest.json")):
            cmd = [a.rivulet, "dataset", "--out", d, "--train", "6", "--val", "2", "--seconds", "2",
                   "--seed", "11", "--threads", "1"]
            print("+", " ".join(cmd), file=sys.stderr)
            subprocess.run(cmd, check=True)
    result = {"command": "python3 bench/fast_particles.py " + " ".join(sys.argv[1:]),
              "definition": "v0 = fastest initial speed, H = highest initial particle above the container floor, "
                            "threshold = 2*sqrt(v0^2 + 2 g H); per_1000 = 1000 * share of particles whose speed "
                            "exceeds the threshold in any recorded frame (frame 0 included)",
              "datasets": {}, "peer": [], "peer_set": a.peer_set}
    for label, d in labelled:
        rows = [measure_record(p) for p in dataset_records(d)]
        result["datasets"][label] = {"folder": os.path.abspath(d), "scenes": rows}

    first_label, first = labelled[0][0], result["datasets"][labelled[0][0]]["scenes"]
    chosen = choose_peer(first, a.peer)
    if chosen:
        work = a.work or tempfile.mkdtemp(prefix="fast_peer_")
        for r in chosen:
            wd = os.path.join(work, r["name"])
            os.makedirs(wd, exist_ok=True)
            t0 = time.perf_counter()
            p = run_peer(r["file"], os.path.join(wd, "peer.json"), wd, a.peer_threads, a.peer_set)
            print("peer %s: %d particles, %d steps, %.1f s; per 1,000 frames %.1f steps %.1f (rivulet %.1f)"
                  % (r["name"], r["particles"], p["steps"], time.perf_counter() - t0,
                     p["frames_stats"]["per_1000"], p["steps_stats"]["per_1000"], r["per_1000"]), file=sys.stderr)
            result["peer"].append({"dataset": first_label, "rivulet": r, "peer": p})
    text = render(result)
    print(text)
    if a.md:
        with open(a.md, "w") as f:
            f.write(text + "\n")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
