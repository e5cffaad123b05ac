#!/usr/bin/env python3
"""Peer benchmark: SPlisHSPlasH DFSPH (PyPI `pysplishsplash` 2.x) on the rivulet dam break, headless.

Writes a SPlisHSPlasH JSON scene (plus a box OBJ for the tank) with absolute paths, runs it
through pysplishsplash without GUI, and measures from the per-step callback:
  * wall time of the stepping loop only (scene init, boundary sampling / volume-map
    construction and the first step are excluded, and so is the time spent in our callback),
  * fluid front x_f(t) = max x of the fluid particles (and the 99th percentile) at given times,
  * density error e_i = max(rho_i/rho0 - 1, 0) over all particles and steps.

Scene (world coordinates, y up, metres):
  tank   : SPlisHSPlasH wall box (isWall) x in [0,4], y in [0,3], z in [0,1.5]
           = unit box [-0.5,0.5]^3 scaled (4,3,1.5), translated (2,1.5,0.75)
  fluid  : FluidBlock start (0,0,0.15), end (1.6,1.2,1.35)  (denseMode 0, cubic lattice)
           -> particles at start + 2r + k*2r, k = 0 .. round(L/2r)-2 per axis
           -> 31 x 23 x 23 = 16,399 particles, x in [0.05,1.55], y in [0.05,1.15], z in [0.2,1.3]

The script must be started before pysplishsplash is imported: it re-executes itself with
OMP_NUM_THREADS=N, OMP_WAIT_POLICY=PASSIVE and LD_PRELOAD=<system libGLdispatch.so.0>
(importing the wheel without that preload segfaults: its bundled libGLdispatch clashes with
the system libGLX).

Usage:
  python3 dam_break.py --threads 1 --seconds 2 --boundary akinci \
      --viscosity-method standard --json results/run.json [--save-positions DIR]
  python3 dam_break.py --list-methods
"""
import argparse
import json
import os
import sys
import tempfile
import time

RHO0 = 1000.0
RADIUS = 0.025
TANK_MIN = (0.0, 0.0, 0.0)
TANK_MAX = (4.0, 3.0, 1.5)
BLOCK_START = (0.0, 0.0, 0.15)
BLOCK_END = (1.6, 1.2, 1.35)

# Viscosity method ids of SPlisHSPlasH 2.19 (FluidModel "viscosityMethod" enum); the names are
# checked at run time against Simulation.getViscosityMethods().
VISCOSITY_METHODS = {
    "none": (0, "None"),
    "standard": (1, "Standard viscosity"),
    "bender2017": (2, "Bender and Koschier 2017"),
    "peer2015": (3, "Peer et al. 2015"),
    "peer2016": (4, "Peer et al. 2016"),
    "takahashi2015": (5, "Takahashi et al. 2015 (improved)"),
    "weiler2018": (6, "Weiler et al. 2018"),
}
# boundaryHandlingMethod: 0 Akinci 2012 particles, 1 Koschier 2017 density maps,
# 2 Bender 2019 volume maps (SPlisHSPlasH's default in its example scenes).
BOUNDARY_METHODS = {"akinci": 0, "density-map": 1, "volume-map": 2}

CHILD_ENV = "RIVULET_SPH_CHILD"
GL_DISPATCH_CANDIDATES = [
    "/usr/lib/x86_64-linux-gnu/libGLdispatch.so.0",
    "/usr/lib/aarch64-linux-gnu/libGLdispatch.so.0",
    "/usr/lib64/libGLdispatch.so.0",
    "/usr/lib/libGLdispatch.so.0",
]


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, default=1, help="OpenMP threads (sets OMP_NUM_THREADS, OMP_WAIT_POLICY=PASSIVE)")
    p.add_argument("--seconds", type=float, default=2.0, help="simulated seconds (scene stopAt)")
    p.add_argument("--boundary", choices=sorted(BOUNDARY_METHODS), default="akinci")
    p.add_argument("--viscosity-method", default="standard",
                   help="one of %s or an integer id" % ", ".join(VISCOSITY_METHODS))
    p.add_argument("--viscosity", type=float, default=0.01, help="kinematic viscosity coefficient")
    p.add_argument("--cfl-factor", type=float, default=0.5)
    p.add_argument("--max-error", type=float, default=0.05, help="DFSPH density error tolerance, percent")
    p.add_argument("--max-error-v", type=float, default=0.1, help="DFSPH divergence error tolerance, percent")
    p.add_argument("--map-resolution", default="40,30,15",
                   help="volume/density map grid cells (SPlisHSPlasH's DamBreakModel uses 40,30,15)")
    p.add_argument("--front-times", default="0.25,0.5,0.75", help="comma separated times for front_x")
    p.add_argument("--out", default=None, help="directory for the scene, box OBJ and SPlisHSPlasH log (default: temp dir)")
    p.add_argument("--json", default=None, help="write the result JSON here")
    p.add_argument("--save-positions", default=None, metavar="DIR",
                   help="save fluid positions (sorted by particle id) at t=0 and the front times as .npy")
    p.add_argument("--save-boundary", default=None, metavar="FILE", help="save Akinci boundary particle positions (.npy)")
    p.add_argument("--no-series", action="store_true", help="omit the per-step time series from the JSON")
    p.add_argument("--gl-dispatch", default=None, help="path of the system libGLdispatch.so.0 to LD_PRELOAD")
    p.add_argument("--list-methods", action="store_true", help="print the viscosity/boundary method ids and exit")
    return p.parse_args(argv)


def find_gl_dispatch(explicit):
    if explicit:
        return explicit
    for c in GL_DISPATCH_CANDIDATES:
        if os.path.exists(c):
            return c
    return None


def reexec_if_needed(args):
    """Set the OpenMP and preload environment, then exec a fresh interpreter on this script."""
    if os.environ.get(CHILD_ENV) == "1":
        return
    env = dict(os.environ)
    env["OMP_NUM_THREADS"] = str(args.threads)
    env["OMP_WAIT_POLICY"] = "PASSIVE"
    gl = find_gl_dispatch(args.gl_dispatch)
    if gl is None:
        sys.exit("libGLdispatch.so.0 not found; install it: apt-get install -y libglvnd0 libgl1 libglx0 "
                 "(or pass --gl-dispatch PATH)")
    pre = env.get("LD_PRELOAD", "")
    if gl not in pre.split(":"):
        env["LD_PRELOAD"] = gl + (":" + pre if pre else "")
    env[CHILD_ENV] = "1"
    os.execve(sys.executable, [sys.executable, os.path.abspath(__file__)] + sys.argv[1:], env)


BOX_OBJ = """# unit box [-0.5,0.5]^3, 8 vertices, 12 triangles, outward normals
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


def make_scene(args, visc_id, out_dir):
    box_path = os.path.join(out_dir, "tank_box.obj")
    with open(box_path, "w") as f:
        f.write(BOX_OBJ)
    scale = [TANK_MAX[i] - TANK_MIN[i] for i in range(3)]
    centre = [(TANK_MAX[i] + TANK_MIN[i]) / 2 for i in range(3)]
    scene = {
        "Configuration": {
            "particleRadius": RADIUS,
            "density0": RHO0,
            "simulationMethod": 4,  # DFSPH
            "gravitation": [0.0, -9.81, 0.0],
            "timeStepSize": 0.001,  # first step; CFL takes over afterwards
            "cflMethod": 1,
            "cflFactor": args.cfl_factor,
            "cflMaxTimeStepSize": 0.005,
            "maxIterations": 100,
            "maxError": args.max_error,
            "maxIterationsV": 100,
            "maxErrorV": args.max_error_v,
            "enableDivergenceSolver": True,
            "boundaryHandlingMethod": BOUNDARY_METHODS[args.boundary],
            "stopAt": args.seconds,  # the scene's stopAt wins over the command line
            "enablePartioExport": False,
            "enableVTKExport": False,
            "enableRigidBodyExport": False,
            "enableStateExport": False,
        },
        "Materials": [{
            "id": "Fluid",
            "density0": RHO0,
            "viscosity": args.viscosity,
            "viscosityMethod": visc_id,
            "surfaceTensionMethod": 0,  # off
            "vorticityMethod": 0,
            "dragMethod": 0,
            "elasticityMethod": 0,
        }],
        "RigidBodies": [{
            "geometryFile": box_path,
            "translation": centre,
            "rotationAxis": [1, 0, 0],
            "rotationAngle": 0,
            "scale": scale,
            "isDynamic": False,
            "isWall": True,
            "mapInvert": True,  # volume map: fluid lives inside the box
            "mapThickness": 0.0,
            "mapResolution": [int(v) for v in args.map_resolution.split(",")],
        }],
        "FluidBlocks": [{
            "id": "Fluid",
            "denseMode": 0,
            "start": list(BLOCK_START),
            "end": list(BLOCK_END),
            "translation": [0, 0, 0],
            "scale": [1, 1, 1],
        }],
    }
    scene_path = os.path.join(out_dir, "dam_break.json")
    with open(scene_path, "w") as f:
        json.dump(scene, f, indent=2)
    return scene_path, scene


def dump_params(obj):
    """All parameters of a SPlisHSPlasH ParameterObject as {name: value}."""
    import pysplishsplash as sph
    T = sph.ParameterObject.DataTypes
    out = {}
    if obj is None:
        return out
    for i in range(obj.numParameters()):
        name = obj.getName(i)
        t = obj.getType(i)
        try:
            if t == T.BOOL:
                v = bool(obj.getValueBool(i))
            elif t in (T.FLOAT, T.DOUBLE):
                v = float(obj.getValueFloat(i))
            elif t in (T.INT8, T.INT16, T.INT32, T.ENUM):
                v = int(obj.getValueInt(i))
            elif t in (T.UINT8, T.UINT16, T.UINT32):
                v = int(obj.getValueUInt(i))
            elif t in (T.VEC_FLOAT, T.VEC_DOUBLE):
                v = [float(a) for a in obj.getVec3ValueReal(i).ravel()]
            elif t == T.STRING:
                v = obj.getValueString(i)
            else:
                continue
        except Exception:  # some vector params are not 3-dimensional
            continue
        out[name] = v
    return out


def apply_params(obj, values):
    """Set parameters of a ParameterObject by name; returns {name: value} of those it has.

    Needed because pysplishsplash 2.19 headless ignores the scene's TimeStep (maxError,
    maxErrorV, ...) and viscosity (viscosity, ...) keys: they stay at their defaults."""
    import pysplishsplash as sph
    T = sph.ParameterObject.DataTypes
    applied = {}
    if obj is None:
        return applied
    names = {obj.getName(i): i for i in range(obj.numParameters())}
    for key, v in values.items():
        if key not in names:
            continue
        i = names[key]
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
        applied[key] = v
    return applied


def check_params(obj, values, what):
    got = dump_params(obj)
    bad = {k: (v, got.get(k)) for k, v in values.items()
           if k in got and not isinstance(v, list) and abs(float(got[k]) - float(v)) > 1e-6 * max(1.0, abs(float(v)))}
    if bad:
        raise SystemExit("%s parameters not applied (wanted, got): %r" % (what, bad))


def resolve_viscosity(arg):
    a = arg.strip().lower()
    if a in VISCOSITY_METHODS:
        return VISCOSITY_METHODS[a][0], a
    try:
        i = int(a)
    except ValueError:
        sys.exit("unknown viscosity method %r; choose from %s or an id" % (arg, ", ".join(VISCOSITY_METHODS)))
    for k, (vid, _) in VISCOSITY_METHODS.items():
        if vid == i:
            return i, k
    return i, "id%d" % i


def parse_log(path):
    """SPlisHSPlasH prints its own average timers/counters when the simulator is destroyed."""
    times, counts = {}, {}
    try:
        with open(path) as f:
            for line in f:
                if "Average time: " in line:
                    k, v = line.split("Average time: ", 1)[1].rsplit(":", 1)
                    times[k.strip()] = float(v.strip().split()[0])
                elif "Average number: " in line:
                    k, v = line.split("Average number: ", 1)[1].rsplit(":", 1)
                    counts[k.strip()] = float(v.strip())
    except (OSError, ValueError):
        pass
    return times, counts


def cpu_snapshot():
    """(machine busy jiffies summed over cores, machine total jiffies, our process cpu seconds)"""
    try:
        with open("/proc/stat") as f:
            vals = [int(v) for v in f.readline().split()[1:]]
        idle = vals[3] + (vals[4] if len(vals) > 4 else 0)
        total = sum(vals[:8])
        busy = total - idle
    except (OSError, ValueError, IndexError):
        busy = total = 0
    t = os.times()
    return busy, total, t.user + t.system


def main():
    args = parse_args(sys.argv[1:])
    reexec_if_needed(args)

    import numpy as np
    import pysplishsplash as sph

    visc_id, visc_key = resolve_viscosity(args.viscosity_method)
    front_times = [float(t) for t in args.front_times.split(",") if t.strip()]
    out_dir = os.path.abspath(args.out) if args.out else tempfile.mkdtemp(prefix="sph_dam_break_")
    os.makedirs(out_dir, exist_ok=True)
    scene_path, scene = make_scene(args, visc_id, out_dir)

    t_init0 = time.perf_counter()
    base = sph.Exec.SimulatorBase()
    base.init(sceneFile=scene_path, programName="rivulet-peer", useCache=False, outputDir=out_dir,
              initialPause=False, useGui=False, stopAt=args.seconds)
    base.setValueFloat(base.STOP_AT, args.seconds)
    base.initSimulation()
    sim = sph.Simulation.getCurrent()
    fm = sim.getFluidModel(0)
    tm = sph.TimeManager.getCurrent()
    ts = sim.getTimeStep()

    # the scene loader does not apply these in headless mode; set them directly and check
    conf = {k: v for k, v in scene["Configuration"].items() if not isinstance(v, list)}
    mat = {k: v for k, v in scene["Materials"][0].items() if k != "id"}
    applied = {
        "timestep": apply_params(ts, conf),
        "simulation": apply_params(sim, {k: v for k, v in conf.items() if k not in ("simulationMethod", "boundaryHandlingMethod")}),
        "viscosity": apply_params(fm.getViscosityBase(), mat),
    }
    check_params(ts, conf, "TimeStep")
    check_params(sim, conf, "Simulation")
    check_params(fm, mat, "FluidModel")
    check_params(fm.getViscosityBase(), mat, "viscosity")

    methods = [(m.id, m.name) for m in sim.getViscosityMethods()]
    if args.list_methods:
        print("viscosity methods (id, name):", methods)
        print("boundaryHandlingMethod:", {k: int(v) for k, v in sph.BoundaryHandlingMethods.__members__.items()})
        print("simulationMethod:", {k: int(v) for k, v in sph.SimulationMethods.__members__.items()})
        return
    method_names = dict(methods)
    if visc_key in VISCOSITY_METHODS and method_names.get(visc_id) != VISCOSITY_METHODS[visc_key][1]:
        print("warning: viscosity id %d is %r in this build, expected %r"
              % (visc_id, method_names.get(visc_id), VISCOSITY_METHODS[visc_key][1]), file=sys.stderr)

    n = fm.numActiveParticles()
    x_init = np.array(fm.getFieldBuffer("position"), copy=True)[:n].astype(np.float64)
    ids_init = np.array(fm.getFieldBuffer("id"), copy=True)[:n]
    init_info = {
        "min": x_init.min(0).round(6).tolist(),
        "max": x_init.max(0).round(6).tolist(),
        "counts_per_axis": [int(len(np.unique(np.round(x_init[:, a], 5)))) for a in range(3)],
    }
    if args.save_positions:
        os.makedirs(args.save_positions, exist_ok=True)
        np.save(os.path.join(args.save_positions, "pos_t0.000.npy"), x_init[np.argsort(ids_init)].astype(np.float32))

    # ---- per-step callback ---------------------------------------------------------------
    st = {
        "steps": 0, "cb_time": 0.0, "last_dur": 0.0, "t_first_exit": None, "t_last_entry": None, "sim_t_first": None,
        "e_sum": 0.0, "e_count": 0, "e_max": 0.0, "step_means": [], "step_maxs": [],
        "times": [], "dts": [], "xmax": [], "x99": [], "iters": [], "iters_v": [],
        "prev": None, "fronts": {}, "init_density": None,
        "fast_steps": np.zeros(n, bool), "fast_frames": np.zeros(n, bool), "next_frame": 1, "max_speed": 0.0,
    }
    # fast particles (bench/fast_particles.py's measure): speed above 2 sqrt(v0^2 + 2 g H), with v0 the
    # fastest initial speed and H the highest initial particle above the floor; over every step and
    # over 50 fps frames (frame k = the state after the first step with t >= k/50)
    v_init = np.array(fm.getFieldBuffer("velocity"), copy=True)[:n].astype(np.float64)
    fast_thr = 2.0 * float(np.sqrt(np.linalg.norm(v_init, axis=1).max() ** 2
                                   + 2 * 9.81 * (x_init[:, 1].max() - TANK_MIN[1])))
    pending = sorted(front_times)

    def pos_now():
        return np.array(fm.getFieldBuffer("position"), copy=False)[:n]

    def cb():
        t_in = time.perf_counter()
        st["t_last_entry"] = t_in
        st["cpu1"] = cpu_snapshot()
        st["steps"] += 1
        t = float(tm.getTime())
        rho = np.array(fm.getFieldBuffer("density"), copy=False)[:n].astype(np.float64)
        e = np.maximum(rho / RHO0 - 1.0, 0.0)
        em = float(e.mean())
        st["e_sum"] += float(e.sum())
        st["e_count"] += n
        st["e_max"] = max(st["e_max"], float(e.max()))
        st["step_means"].append(em)
        st["step_maxs"].append(float(e.max()))
        if st["steps"] == 1:
            check_params(ts, conf, "TimeStep (during run)")
            check_params(fm.getViscosityBase(), mat, "viscosity (during run)")
        if st["init_density"] is None:
            # the densities read after step 1 were computed at the start of step 1, i.e. at t = 0
            x0 = x_init
            near = (np.minimum.reduce([x0[:, 0] - TANK_MIN[0], x0[:, 1] - TANK_MIN[1], x0[:, 2] - TANK_MIN[2],
                                       TANK_MAX[2] - x0[:, 2]]) < 0.1 + 1e-6)
            ids = np.array(fm.getFieldBuffer("id"), copy=False)[:n]
            # density is per current index; particles may have been re-sorted, map through ids
            rho_by_id = np.empty(n); rho_by_id[ids] = rho
            rho0_sorted = rho_by_id[ids_init]
            imax = int(np.argmax(rho0_sorted))
            st["init_density"] = {
                "mean": float(rho.mean()), "min": float(rho.min()), "max": float(rho.max()),
                "max_at": x_init[imax].round(4).tolist(),
                "mean_near_wall_lt_0.1m": float(rho0_sorted[near].mean()),
                "max_near_wall": float(rho0_sorted[near].max()),
                "mean_interior": float(rho0_sorted[~near].mean()) if (~near).any() else None,
                "max_interior": float(rho0_sorted[~near].max()) if (~near).any() else None,
                "e_mean_pct": 100 * em, "e_max_pct": 100 * float(e.max()),
            }
        vel = np.array(fm.getFieldBuffer("velocity"), copy=False)[:n]
        sp = np.linalg.norm(vel.astype(np.float64), axis=1)
        ids_now = np.array(fm.getFieldBuffer("id"), copy=False)[:n]
        fast_now = np.zeros(n, bool)
        fast_now[ids_now] = sp > fast_thr
        st["fast_steps"] |= fast_now
        st["max_speed"] = max(st["max_speed"], float(sp.max()))
        while t >= st["next_frame"] / 50.0 - 1e-9:
            st["fast_frames"] |= fast_now
            st["next_frame"] += 1
        x = pos_now()
        xs = x[:, 0].astype(np.float64)
        xmax = float(xs.max())
        x99 = float(np.percentile(xs, 99))
        st["times"].append(t)
        st["dts"].append(float(tm.getTimeStepSize()))
        st["xmax"].append(xmax)
        st["x99"].append(x99)
        try:
            st["iters"].append(int(ts.getValueInt(ts.SOLVER_ITERATIONS)))
            st["iters_v"].append(int(ts.getValueInt(ts.SOLVER_ITERATIONS_V)))
        except Exception:
            pass
        while pending and t >= pending[0] - 1e-9:
            target = pending.pop(0)
            prev = st["prev"]
            rec = {"t_recorded": t, "front_x_at_recorded": xmax, "p99_x_at_recorded": x99}
            if prev is not None and t > prev[0]:
                w = (target - prev[0]) / (t - prev[0])
                rec["front_x"] = prev[1] + w * (xmax - prev[1])
                rec["p99_x"] = prev[2] + w * (x99 - prev[2])
            else:
                rec["front_x"], rec["p99_x"] = xmax, x99
            st["fronts"]["%g" % target] = rec
            if args.save_positions:
                ids = np.array(fm.getFieldBuffer("id"), copy=False)[:n]
                np.save(os.path.join(args.save_positions, "pos_t%.3f.npy" % target),
                        np.array(x, copy=True)[np.argsort(ids)].astype(np.float32))
        st["prev"] = (t, xmax, x99)
        t_out = time.perf_counter()
        if st["steps"] == 1:
            st["cpu0"] = cpu_snapshot()
            t_out = time.perf_counter()
            st["first_dur"] = t_out - t_in
            st["t_first_exit"] = t_out
            st["sim_t_first"] = t
        else:
            st["cb_time"] += t_out - t_in
            st["last_dur"] = t_out - t_in

    base.setTimeStepCB(cb)
    t_init1 = time.perf_counter()
    load0 = os.getloadavg()
    t_run0 = time.perf_counter()
    base.runSimulation()
    t_run1 = time.perf_counter()
    load1 = os.getloadavg()

    steps = st["steps"]
    # timed window: from the exit of step 1's callback to the entry of step N's callback, i.e. the
    # solver work of steps 2..N; our own callbacks 2..N-1 lie inside the window and are subtracted
    wall = (st["t_last_entry"] - st["t_first_exit"]) - (st["cb_time"] - st["last_dur"])
    timed_steps = steps - 1
    hz = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    ncpu = os.cpu_count() or 1
    (b0, tot0, c0), (b1, tot1, c1) = st["cpu0"], st["cpu1"]
    window = st["t_last_entry"] - st["t_first_exit"]
    our_cpu = c1 - c0
    machine_busy = (b1 - b0) / hz
    contention = {
        "our_cpu_s": our_cpu,
        "our_cores_busy": our_cpu / window if window > 0 else None,
        "our_cpu_ms_per_step": 1e3 * our_cpu / max(1, steps - 1),
        "other_cores_busy": max(0.0, machine_busy - our_cpu) / window if window > 0 else None,
        "machine_cores": ncpu,
        "note": "cores kept busy by this process / by everything else during the timed window "
                "(from /proc/stat and os.times); other_cores_busy > 0.1 means the timing was contended",
    }
    sim_s = st["times"][-1] - st["sim_t_first"]

    nb = None
    bnd_info = None
    if args.boundary == "akinci" and sim.numberOfBoundaryModels() > 0:
        bm = sim.getBoundaryModel(0)
        nb = int(bm.numberOfParticles())
        b = np.array([np.asarray(bm.getPosition(i), dtype=np.float64).ravel() for i in range(nb)])
        faces = {}
        for name, ax, val in [("x=0", 0, 0.0), ("x=4", 0, 4.0), ("y=0", 1, 0.0), ("y=3", 1, 3.0),
                              ("z=0", 2, 0.0), ("z=1.5", 2, 1.5)]:
            faces[name] = int((np.abs(b[:, ax] - val) < 1e-5).sum())
        vol = None
        try:
            vol = np.array([bm.getVolume(i) for i in range(nb)], dtype=np.float64)
        except Exception:
            pass
        bnd_info = {"count": nb, "min": b.min(0).round(6).tolist(), "max": b.max(0).round(6).tolist(),
                    "particles_on_face": faces,
                    "sampling": "RegularTriangle surface sampling, max spacing 1.5 r = 0.0375 m, one layer on the mesh"}
        if vol is not None:
            bnd_info["volume_mean"] = float(vol.mean())
            bnd_info["volume_min"] = float(vol.min())
            bnd_info["volume_max"] = float(vol.max())
        if args.save_boundary:
            np.save(args.save_boundary, b.astype(np.float32))

    settings = {
        "scene": scene,
        "viscosity_method": {"id": visc_id, "key": visc_key, "name": method_names.get(visc_id)},
        "viscosity_methods_available": methods,
        "boundary": args.boundary,
        "params_set_programmatically": applied,
        "effective_simulation_params": dump_params(sim),
        "effective_timestep_params": dump_params(ts),
        "effective_fluid_params": dump_params(fm),
        "effective_viscosity_params": dump_params(fm.getViscosityBase()),
        "pysplishsplash_version": getattr(sph, "__version__", None),
    }
    try:
        from importlib.metadata import version
        settings["pysplishsplash_version"] = version("pysplishsplash")
    except Exception:
        pass

    res = {
        "solver": "SPlisHSPlasH DFSPH via pysplishsplash",
        "threads": args.threads,
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        "boundary": args.boundary,
        "viscosity_method": visc_key,
        "fluid_particles": n,
        "boundary_particles": nb,
        "steps": steps,
        "simulated_s": st["times"][-1],
        "timed_steps": timed_steps,
        "timed_simulated_s": sim_s,
        "wall_s": wall,
        "ms_per_step": 1e3 * wall / timed_steps,
        "us_per_particle_step": 1e6 * wall / timed_steps / n,
        "wall_per_sim_s_per_particle_us": 1e6 * wall / sim_s / n,
        "wall_s_run_total": t_run1 - t_run0,
        "setup_s": st["t_first_exit"] - t_init0 - st["first_dur"],
        "setup_note": "scene load, fluid sampling, boundary sampling / volume-map construction (done inside "
                      "runSimulation) and step 1; not part of wall_s",
        "cpu_contention": contention,
        "callback_s_excluded": st["cb_time"] - st["last_dur"],
        "dt_mean": float(np.mean(st["dts"][:-1])) if steps > 1 else None,
        "dt_min": float(np.min(np.diff([0.0] + st["times"]))),
        "dt_max": float(np.max(np.diff([0.0] + st["times"]))),
        "pressure_iterations_mean": float(np.mean(st["iters"])) if st["iters"] else None,
        "divergence_iterations_mean": float(np.mean(st["iters_v"])) if st["iters_v"] else None,
        "front": st["fronts"],
        "front_definition": "front_x = max x of fluid particle centres (world x, left wall x=0), linearly "
                            "interpolated between the two steps bracketing t; p99_x = 99th percentile of x; "
                            "*_at_recorded = value after the first step with time >= t",
        "density_error_avg_pct": 100 * st["e_sum"] / st["e_count"],
        "density_error_max_pct": 100 * st["e_max"],
        "density_error_step_mean_avg_pct": 100 * float(np.mean(st["step_means"])),
        "density_error_max_step_mean_pct": 100 * float(np.max(st["step_means"])),
        "density_error_max_pct_after_t0": 100 * float(np.max(st["step_maxs"][1:])) if steps > 1 else None,
        "density_error_max_step_mean_pct_after_t0": 100 * float(np.max(st["step_means"][1:])) if steps > 1 else None,
        "density_error_max_pct_after_0.05s": 100 * float(max([m for t, m in zip(st["times"], st["step_maxs"]) if t >= 0.05] or [0.0])),
        "density_error_max_step_mean_pct_after_0.05s": 100 * float(max([m for t, m in zip(st["times"], st["step_means"]) if t >= 0.05] or [0.0])),
        "density_error_step_max_median_pct": 100 * float(np.median(st["step_maxs"])),
        "density_error_definition": "e_i = max(rho_i/1000 - 1, 0), rho_i read in the step callback (SPlisHSPlasH's "
                                    "density field, computed at the start of that step, i.e. at the previous "
                                    "step's positions, so step 1 reads the initial lattice at t=0); avg over all "
                                    "particles and all steps; *_after_t0 leave out that first reading; "
                                    "*_after_0.05s use only steps ending at t >= 0.05 s (past the start-up "
                                    "transient); step_max_median = median over steps of the per-step max",
        "initial_density": st["init_density"],
        "fast_threshold": fast_thr,
        "fast_per_1000_frames": 1000.0 * float(st["fast_frames"].mean()),
        "fast_per_1000_steps": 1000.0 * float(st["fast_steps"].mean()),
        "max_speed": st["max_speed"],
        "fast_definition": "per 1,000 particles whose speed exceeds 2 sqrt(v0^2 + 2 g H) (v0 fastest initial speed, "
                           "H highest initial particle above the floor) at any 50 fps frame (the state after the "
                           "first step with t >= k/50) or at any step",
        "initial_fluid_lattice": init_info,
        "boundary_info": bnd_info,
        "loadavg_before": load0,
        "loadavg_after": load1,
        "settings": settings,
    }
    for k in ("0.25", "0.5", "0.75"):
        if k in st["fronts"]:
            res["front_x_%s" % k] = st["fronts"][k]["front_x"]
            res["front_p99_x_%s" % k] = st["fronts"][k]["p99_x"]
    if not args.no_series:
        res["series"] = {
            "t": [round(v, 6) for v in st["times"]],
            "front_x": [round(v, 5) for v in st["xmax"]],
            "p99_x": [round(v, 5) for v in st["x99"]],
            "e_mean_pct": [round(100 * v, 5) for v in st["step_means"]],
            "e_max_pct": [round(100 * v, 4) for v in st["step_maxs"]],
            "pressure_iterations": st["iters"],
            "divergence_iterations": st["iters_v"],
        }

    # SPlisHSPlasH's own timers are printed to the log when the simulator is destroyed
    base.cleanup()
    del base
    import gc
    gc.collect()
    times, counts = parse_log(os.path.join(out_dir, "log", "SPH_log.txt"))
    res["splishsplash_avg_times_ms"] = times
    res["splishsplash_avg_counts"] = counts

    summary = {k: res[k] for k in ("threads", "boundary", "viscosity_method", "fluid_particles", "boundary_particles",
                                   "steps", "simulated_s", "wall_s", "ms_per_step", "us_per_particle_step",
                                   "wall_per_sim_s_per_particle_us", "density_error_avg_pct",
                                   "density_error_max_pct", "density_error_max_step_mean_pct")}
    summary["front"] = {k: round(v["front_x"], 4) for k, v in st["fronts"].items()}
    print(json.dumps(summary, indent=1))
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
