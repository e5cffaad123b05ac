#!/usr/bin/env python3
"""Ground truth for rivulet's viscosity-from-video fit from a simulator that is not ours:
SPlisHSPlasH DFSPH (PyPI `pysplishsplash` 2.19.0) with the implicit viscosity of Weiler et al.
2018 on rivulet's §4.4 scene `cube_obstacles`, at several kinematic viscosities.

For each nu it writes OUT_DIR/nu_<nu>/
    scene.toml             `rivulet scenes cube_obstacles` with the fluid's viscosity set to nu
    truth/fluid_00000.ply  ... fluid_00050.ply: frame k is the state at t = k/50 s exactly
                           (frame 0 = the initial lattice), converted from SPlisHSPlasH's own
                           partio export by `rivulet convert` (particles sorted by id)
    splishsplash/          the SPlisHSPlasH scene JSON, the obstacle/tank OBJs, partio/*.bgeo,
                           SPlisHSPlasH's log and run.json (settings, step and solver statistics,
                           wall time, the frame times, sanity numbers)
and, with --render, OUT_DIR/nu_<nu>/video/ (rivulet render, cameras/cube_obstacles.toml).

Usage (from anywhere; a plain python3, the script re-executes itself with OMP_NUM_THREADS,
OMP_WAIT_POLICY=PASSIVE and the LD_PRELOAD that pysplishsplash needs):
    nice -n 10 python3 bench/pipeline/splishsplash_viscosity/make_truth.py OUT_DIR [NU ...]
        [--render] [--threads 1] [--rivulet target/release/rivulet] [--visco-max-iter 1000]
        [--visco-max-error 1e-5]
NU defaults to 0.01 0.1 1.0 5.0 (m^2/s); the folder name uses the NU text as given.

Each nu runs in its own child process (SPlisHSPlasH keeps global singletons).
"""
import argparse
import json
import math
import os
import re
import shutil
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.abspath(os.path.join(HERE, "..", "..", ".."))
sys.path.insert(0, os.path.join(REPO, "bench", "splishsplash"))
# the project's own helpers for the parameter API and the unit box (outward faces)
from dam_break import BOX_OBJ, apply_params, check_params, dump_params, find_gl_dispatch  # noqa: E402

CHILD_ENV = "RIVULET_SPH_VISC_CHILD"
DEBUG = os.environ.get("RIVULET_SPH_VISC_DEBUG") == "1"  # print every step to stderr
DEFAULT_NUS = ["0.01", "0.1", "1.0", "5.0"]
WEILER2018_ID = 6  # FluidModel viscosityMethod enum in SPlisHSPlasH 2.19; checked by name at run time
WEILER2018_NAME = "Weiler et al. 2018"

# ---- the scene: rivulet's cube_obstacles (`rivulet scenes cube_obstacles`), y up, metres ------
RADIUS = 0.025
RHO0 = 1000.0
TANK_MIN, TANK_MAX = (0.0, 0.0, 0.0), (3.0, 2.5, 2.0)
CUBE_CENTRE, CUBE_SIZE, CUBE_VEL = (0.7, 1.9, 1.0), 0.7, (0.5, 0.0, 0.0)
RAMP = dict(size=(1.2, 0.1, 1.2), centre=(0.9, 0.9, 1.0), rot_z_deg=-25.0)
CYLINDER = dict(radius=0.18, height=0.9, centre=(2.0, 0.45, 0.7), segments=32)  # axis y
SPHERE = dict(radius=0.3, centre=(2.45, 0.3, 1.45), subdivisions=3)
SECONDS, FPS = 1.0, 50

# ---- SPlisHSPlasH settings --------------------------------------------------------------------
TIMESTEP_PARAMS = {  # DFSPH (TimeStep object)
    "minIterations": 2, "maxIterations": 100, "maxError": 0.01,      # density error, percent
    "maxIterationsV": 100, "maxErrorV": 0.1,                          # divergence error, percent
    "enableDivergenceSolver": True,
}
SIM_PARAMS = {  # Simulation object
    "cflMethod": 1, "cflFactor": 0.5, "cflMaxTimeStepSize": 0.005,
    # the frame clamp below may ask for steps shorter than SPlisHSPlasH's default minimum (1e-4 s)
    "cflMinTimeStepSize": 1e-6,
}


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out_dir")
    p.add_argument("nus", nargs="*", default=DEFAULT_NUS, help="kinematic viscosities, m^2/s")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rivulet", default=os.path.join(REPO, "target", "release", "rivulet"))
    p.add_argument("--visco-max-iter", type=int, default=1000,
                   help="Weiler 2018 CG max iterations (SPlisHSPlasH default 100)")
    p.add_argument("--visco-max-error", type=float, default=1e-5,
                   help="Weiler 2018 CG tolerance, relative residual |r|/|b| (SPlisHSPlasH default 0.01)")
    p.add_argument("--render", action="store_true", help="also run rivulet render into nu_<nu>/video")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)  # one nu, inside the child process
    return p.parse_args(argv)


# ---- meshes -----------------------------------------------------------------------------------
def write_obj(path, verts, faces, comment):
    with open(path, "w") as f:
        f.write("# %s\n" % comment)
        for v in verts:
            f.write("v %.7f %.7f %.7f\n" % tuple(v))
        for t in faces:
            f.write("f %d %d %d\n" % (t[0] + 1, t[1] + 1, t[2] + 1))


def unit_box():
    verts, faces = [], []
    for line in BOX_OBJ.splitlines():
        s = line.split()
        if s and s[0] == "v":
            verts.append(tuple(float(a) for a in s[1:4]))
        elif s and s[0] == "f":
            faces.append(tuple(int(a) - 1 for a in s[1:4]))
    return verts, faces


def ramp_mesh():
    """The box ramp in world coordinates: unit box scaled, rotated about z, translated."""
    verts, faces = unit_box()
    a = math.radians(RAMP["rot_z_deg"])
    c, s = math.cos(a), math.sin(a)
    out = []
    for v in verts:
        x, y, z = (v[i] * RAMP["size"][i] for i in range(3))
        out.append((c * x - s * y + RAMP["centre"][0], s * x + c * y + RAMP["centre"][1], z + RAMP["centre"][2]))
    return out, faces


def cylinder_mesh():
    """Side and top cap of the post (axis y, outward faces). The bottom cap would lie on the
    floor (y = 0) and only double the floor's boundary particles there, so it is left out."""
    r, h, n = CYLINDER["radius"], CYLINDER["height"], CYLINDER["segments"]
    cx, cy, cz = CYLINDER["centre"]
    y0, y1 = cy - h / 2, cy + h / 2
    verts = []
    for k in range(n):
        a = 2 * math.pi * k / n
        verts.append((cx + r * math.cos(a), y0, cz + r * math.sin(a)))
    for k in range(n):
        a = 2 * math.pi * k / n
        verts.append((cx + r * math.cos(a), y1, cz + r * math.sin(a)))
    top = len(verts)
    verts.append((cx, y1, cz))
    faces = []
    for k in range(n):
        k1 = (k + 1) % n
        # side quad (b_k, b_k1, t_k1, t_k); with angle a in the xz plane measured x -> z, the
        # outward order seen from outside is b_k, t_k, t_k1
        faces.append((k, n + k, n + k1))
        faces.append((k, n + k1, k1))
        faces.append((top, n + k1, n + k))  # top cap, normal +y
    return verts, faces


def sphere_mesh():
    """Icosphere (subdivided icosahedron, vertices on the sphere), outward faces."""
    t = (1 + 5 ** 0.5) / 2
    v = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t), (0, -1, -t), (0, 1, -t),
         (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    f = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
         (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5), (2, 4, 11),
         (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    unit = [tuple(a / math.sqrt(sum(b * b for b in p)) for a in p) for p in v]
    for _ in range(SPHERE["subdivisions"]):
        mid = {}

        def midpoint(i, j):
            key = (min(i, j), max(i, j))
            if key not in mid:
                p = [(unit[i][a] + unit[j][a]) / 2 for a in range(3)]
                n = math.sqrt(sum(b * b for b in p))
                unit.append(tuple(b / n for b in p))
                mid[key] = len(unit) - 1
            return mid[key]

        nf = []
        for a, b, c in f:
            ab, bc, ca = midpoint(a, b), midpoint(b, c), midpoint(c, a)
            nf += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        f = nf
    r, (cx, cy, cz) = SPHERE["radius"], SPHERE["centre"]
    return [(cx + r * p[0], cy + r * p[1], cz + r * p[2]) for p in unit], f


def check_outward(verts, faces, centre_inside, what):
    """Every face's normal points away from a point inside the (star-shaped) solid."""
    bad = 0
    for a, b, c in faces:
        pa, pb, pc = verts[a], verts[b], verts[c]
        u = [pb[i] - pa[i] for i in range(3)]
        w = [pc[i] - pa[i] for i in range(3)]
        n = (u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2], u[0] * w[1] - u[1] * w[0])
        g = [(pa[i] + pb[i] + pc[i]) / 3 - centre_inside[i] for i in range(3)]
        if sum(n[i] * g[i] for i in range(3)) <= 0:
            bad += 1
    if bad:
        raise SystemExit("%s mesh: %d faces point inwards" % (what, bad))


# ---- scene JSON ---------------------------------------------------------------------------------
def make_scene(nu, args, sdir):
    meshes = {
        "ramp": (ramp_mesh(), RAMP["centre"]),
        "cylinder": (cylinder_mesh(), CYLINDER["centre"]),
        "sphere": (sphere_mesh(), SPHERE["centre"]),
    }
    bodies = []
    tank = os.path.join(sdir, "tank_unit_box.obj")
    with open(tank, "w") as f:
        f.write(BOX_OBJ)
    bodies.append({
        "geometryFile": tank,
        "translation": [(TANK_MIN[i] + TANK_MAX[i]) / 2 for i in range(3)],
        "scale": [TANK_MAX[i] - TANK_MIN[i] for i in range(3)],
        "rotationAxis": [1, 0, 0], "rotationAngle": 0,
        "isDynamic": False, "isWall": True, "mapInvert": True, "samplingMode": 1,
    })
    info = {}
    for name, ((verts, faces), centre) in meshes.items():
        check_outward(verts, faces, centre, name)
        path = os.path.join(sdir, "obstacle_%s.obj" % name)
        write_obj(path, verts, faces, "rivulet cube_obstacles %s, world coordinates, outward faces" % name)
        info[name] = {"file": path, "vertices": len(verts), "triangles": len(faces)}
        bodies.append({
            "geometryFile": path, "translation": [0, 0, 0], "scale": [1, 1, 1],
            "rotationAxis": [1, 0, 0], "rotationAngle": 0,
            "isDynamic": False, "isWall": False, "mapInvert": False, "samplingMode": 1,
        })
    # FluidBlock denseMode 0 puts particles at start + 2r + k*2r, k < round(L/2r) - 1: a block
    # grown by r on every side gives 14^3 particles at cube_min + r + k*2r, i.e. rivulet's own
    # lattice for the 0.7 m cube (cell centres of a 2r lattice from the cube's minimum corner).
    lo = [CUBE_CENTRE[i] - CUBE_SIZE / 2 - RADIUS for i in range(3)]
    hi = [CUBE_CENTRE[i] + CUBE_SIZE / 2 + RADIUS for i in range(3)]
    visco = {"viscosity": float(nu), "viscosityBoundary": 0.0,
             "viscoMaxIter": args.visco_max_iter, "viscoMaxError": args.visco_max_error}
    scene = {
        "Configuration": dict({
            "particleRadius": RADIUS, "simulationMethod": 4, "gravitation": [0.0, -9.81, 0.0],
            "timeStepSize": 0.001, "boundaryHandlingMethod": 0, "stopAt": SECONDS + 0.5,
            "enableZSort": True,
            "enablePartioExport": False, "enableVTKExport": False, "enableRigidBodyExport": False,
            "enableStateExport": False, "enableAsyncExport": False, "particleAttributes": "velocity;density",
            "dataExportFPS": FPS,
            "DFSPH": dict(TIMESTEP_PARAMS),  # 2.16+ namespaces solver keys; also set through the API
        }, **SIM_PARAMS, **TIMESTEP_PARAMS),
        "Materials": [dict({
            "id": "Fluid", "density0": RHO0, "viscosityMethod": WEILER2018_ID,
            "surfaceTensionMethod": 0, "vorticityMethod": 0, "dragMethod": 0, "elasticityMethod": 0,
            WEILER2018_NAME: dict(visco),
        }, **visco)],
        "RigidBodies": bodies,
        "FluidBlocks": [{"id": "Fluid", "denseMode": 0, "start": lo, "end": hi,
                         "translation": [0, 0, 0], "scale": [1, 1, 1], "initialVelocity": list(CUBE_VEL)}],
    }
    path = os.path.join(sdir, "cube_obstacles.json")
    with open(path, "w") as f:
        json.dump(scene, f, indent=1)
    return path, scene, visco, info


# ---- one nu, inside the child process -------------------------------------------------------
def run_one(nu, args):
    import numpy as np
    import pysplishsplash as sph

    ndir = os.path.join(os.path.abspath(args.out_dir), "nu_%s" % nu)
    sdir = os.path.join(ndir, "splishsplash")
    if os.path.isdir(sdir):
        shutil.rmtree(sdir)
    os.makedirs(sdir)
    scene_path, scene, visco, mesh_info = make_scene(nu, args, sdir)

    t0 = time.perf_counter()
    base = sph.Exec.SimulatorBase()
    base.init(sceneFile=scene_path, programName="rivulet-visc-truth", useCache=False, outputDir=sdir,
              initialPause=False, useGui=False, stopAt=SECONDS + 0.5)
    base.initSimulation()
    sim = sph.Simulation.getCurrent()
    fm = sim.getFluidModel(0)
    tm = sph.TimeManager.getCurrent()
    ts = sim.getTimeStep()

    methods = {m.id: m.name for m in sim.getViscosityMethods()}
    if methods.get(WEILER2018_ID) != WEILER2018_NAME:
        raise SystemExit("viscosity method %d is %r here, not %r" % (WEILER2018_ID, methods.get(WEILER2018_ID),
                                                                     WEILER2018_NAME))
    if dump_params(fm).get("viscosityMethod") != WEILER2018_ID:
        raise SystemExit("the fluid's viscosityMethod is %r, not %d" % (dump_params(fm).get("viscosityMethod"),
                                                                     WEILER2018_ID))
    vb = fm.getViscosityBase()
    # headless pysplishsplash reads neither the TimeStep nor the viscosity keys of the scene
    # (SimulatorBase::deferredInit reads them only with a GUI): set them here, check them in step 1
    applied = {"timestep": apply_params(ts, TIMESTEP_PARAMS), "simulation": apply_params(sim, SIM_PARAMS),
               "viscosity": apply_params(vb, visco)}
    for what, obj, want in (("TimeStep", ts, TIMESTEP_PARAMS), ("Simulation", sim, SIM_PARAMS),
                            ("viscosity", vb, visco)):
        missing = set(want) - set(applied[what.lower()])
        if missing:
            raise SystemExit("%s has no parameters %s" % (what, sorted(missing)))
        check_params(obj, want, what)
    vnames = {vb.getName(i): i for i in range(vb.numParameters())}
    visco_iter_idx = vnames["viscoIterations"]
    T = sph.ParameterObject.DataTypes
    read_uint = vb.getType(visco_iter_idx) in (T.UINT8, T.UINT16, T.UINT32)

    def visco_iterations():
        return int(vb.getValueUInt(visco_iter_idx) if read_uint else vb.getValueInt(visco_iter_idx))

    n = fm.numActiveParticles()
    x0 = np.array(fm.getFieldBuffer("position"), copy=True)[:n].astype(np.float64)
    v0 = np.array(fm.getFieldBuffer("velocity"), copy=True)[:n].astype(np.float64)
    init = {"count": int(n), "min": x0.min(0).round(6).tolist(), "max": x0.max(0).round(6).tolist(),
            "per_axis": [int(len(np.unique(np.round(x0[:, a], 5)))) for a in range(3)],
            "velocity_mean": v0.mean(0).round(6).tolist()}
    if n != 14 ** 3 or abs(init["min"][0] - 0.375) > 1e-6 or abs(init["max"][1] - 2.225) > 1e-6:
        raise SystemExit("unexpected initial lattice %r" % init)

    exporters = [e for e in base.getParticleExporters() if "artio" in e.name]
    if len(exporters) != 1:
        raise SystemExit("no single partio exporter: %r" % [e.name for e in base.getParticleExporters()])
    partio = exporters[0].exporter

    def export(frame):
        partio.setActive(True)
        partio.step(frame)
        partio.setActive(False)

    export(0)  # the initial state, t = 0

    st = {"steps": 0, "frame": 1, "frame_t": [0.0], "dts": [], "iters": [], "iters_v": [], "visco_iters": [],
          "clamped": 0, "t_first": None, "t_last": None, "checked": False}
    # SPlisHSPlasH's Real is float32 in this wheel: the simulated time has a resolution of about
    # 6e-8 s near t = 1 s, so a frame counts as reached within 1 microsecond of its time
    eps = 1e-6

    def cb():
        st["steps"] += 1
        t = float(tm.getTime())
        st["dts"].append(float(t - (st["t_prev"] if "t_prev" in st else 0.0)))
        st["t_prev"] = t
        if not st["checked"]:
            check_params(ts, TIMESTEP_PARAMS, "TimeStep (step 1)")
            check_params(sim, SIM_PARAMS, "Simulation (step 1)")
            check_params(vb, visco, "viscosity (step 1)")
            st["checked"] = True
            st["t_first"] = time.perf_counter()
        st["t_last"] = time.perf_counter()
        st["iters"].append(int(ts.getValueInt(ts.SOLVER_ITERATIONS)))
        st["iters_v"].append(int(ts.getValueInt(ts.SOLVER_ITERATIONS_V)))
        st["visco_iters"].append(visco_iterations())
        if DEBUG:
            print("step %d t %.9f dt_next %.3g iters %d/%d visco %d" % (
                st["steps"], t, tm.getTimeStepSize(), st["iters"][-1], st["iters_v"][-1], st["visco_iters"][-1]),
                file=sys.stderr, flush=True)
        target = st["frame"] / FPS
        if st["frame"] <= round(SECONDS * FPS) and t >= target - eps:
            export(st["frame"])
            st["frame_t"].append(t)
            st["frame"] += 1
            target = st["frame"] / FPS
        if st["frame"] > round(SECONDS * FPS):
            base.setValueFloat(base.STOP_AT, t - 1e-6)  # ends the loop at the next check
            return
        # the next step (which uses tm's step size, chosen by this step's CFL) must not overshoot
        # the next frame time: land on it, or split the rest in two when less than 2 steps remain
        rem = target - t
        h = float(tm.getTimeStepSize())
        if h >= rem - eps:
            tm.setTimeStepSize(rem)
            st["clamped"] += 1
        elif h > rem / 2:
            tm.setTimeStepSize(rem / 2)
            st["clamped"] += 1

    base.setTimeStepCB(cb)
    t_run0 = time.perf_counter()
    base.runSimulation()
    t_run1 = time.perf_counter()

    nb, bnd = 0, []
    for i in range(sim.numberOfBoundaryModels()):
        bm = sim.getBoundaryModel(i)
        k = int(bm.numberOfParticles())
        nb += k
        bnd.append(k)
    frames = len(st["frame_t"])
    if frames != round(SECONDS * FPS) + 1:
        raise SystemExit("exported %d frames, expected %d" % (frames, round(SECONDS * FPS) + 1))
    frame_err = max(abs(t - k / FPS) for k, t in enumerate(st["frame_t"]))
    vi = np.array(st["visco_iters"])
    res = {
        "solver": "SPlisHSPlasH DFSPH via pysplishsplash (headless)",
        "nu": float(nu),
        "threads": os.environ.get("OMP_NUM_THREADS"),
        "fluid_particles": int(n),
        "boundary_particles": nb, "boundary_particles_per_body": dict(zip(["tank", "ramp", "cylinder", "sphere"], bnd)),
        "steps": st["steps"],
        "simulated_s": st["frame_t"][-1],
        "frame_time_max_error_s": frame_err,
        "steps_clamped_for_frames": st["clamped"],
        "dt_mean": float(np.mean(st["dts"])), "dt_min": float(np.min(st["dts"])), "dt_max": float(np.max(st["dts"])),
        "pressure_iterations_mean": float(np.mean(st["iters"])), "pressure_iterations_max": int(max(st["iters"])),
        "divergence_iterations_mean": float(np.mean(st["iters_v"])), "divergence_iterations_max": int(max(st["iters_v"])),
        "visco_iterations_mean": float(vi.mean()), "visco_iterations_max": int(vi.max()),
        "visco_steps_at_max_iter": int((vi >= args.visco_max_iter).sum()),
        "visco_steps_over_100_iter": int((vi > 100).sum()),
        "wall_s_run_total": t_run1 - t_run0,
        "wall_s_steps_2_to_end": (st["t_last"] - st["t_first"]) if st["t_first"] else None,
        "wall_s_including_setup": t_run1 - t0,
        "initial_lattice": init,
        "meshes": mesh_info,
        "settings": {
            "scene": scene,
            "viscosity_method": {"id": WEILER2018_ID, "name": methods.get(WEILER2018_ID)},
            "viscosity_methods_available": methods,
            "params_set_programmatically": applied,
            "effective_simulation_params": dump_params(sim),
            "effective_timestep_params": dump_params(ts),
            "effective_fluid_params": dump_params(fm),
            "effective_viscosity_params": dump_params(vb),
        },
        "series": {"frame_t": st["frame_t"], "visco_iterations": st["visco_iters"],
                   "pressure_iterations": st["iters"], "dt": [round(d, 8) for d in st["dts"]]},
    }
    try:
        from importlib.metadata import version
        res["pysplishsplash_version"] = version("pysplishsplash")
    except Exception:
        pass
    with open(os.path.join(sdir, "run.json"), "w") as f:
        json.dump(res, f, indent=1)
    print("nu %s: %d fluid + %d boundary particles, %d steps, dt %.2g..%.2g, visco CG iters mean %.1f max %d, "
          "pressure iters %.2f, %.1f s wall" % (nu, n, nb, st["steps"], res["dt_min"], res["dt_max"],
                                                 res["visco_iterations_mean"], res["visco_iterations_max"],
                                                 res["pressure_iterations_mean"], res["wall_s_run_total"]), flush=True)
    base.cleanup()


# ---- driver (parent process) --------------------------------------------------------------------
def rivulet_cmd(binary, argv, **kw):
    """Runs the rivulet binary; waits while it is missing (another engineer may be rebuilding it)."""
    for _ in range(15):
        if os.path.exists(binary):
            r = subprocess.run([binary] + argv, capture_output=True, text=True, **kw)
            if r.returncode != 0:
                raise SystemExit("%s %s failed (rc %d):\n%s" % (binary, " ".join(argv), r.returncode, r.stderr))
            return r
        time.sleep(60)
    raise SystemExit("%s is missing" % binary)


def read_ply_xyz(path):
    import numpy as np
    with open(path, "rb") as f:
        header = b""
        while not header.endswith(b"end_header\n"):
            header += f.readline()
        lines = header.decode().splitlines()
        if "format binary_little_endian 1.0" not in lines:
            raise SystemExit("%s: not binary little-endian PLY" % path)
        n = int([l for l in lines if l.startswith("element vertex")][0].split()[2])
        props = [l.split() for l in lines if l.startswith("property")]
        types = {"float": "<f4", "double": "<f8", "int": "<i4", "uint": "<u4", "uchar": "u1", "char": "i1",
                 "short": "<i2", "ushort": "<u2", "float32": "<f4", "float64": "<f8", "int32": "<i4", "uint32": "<u4"}
        dt = np.dtype([(p[2], types[p[1]]) for p in props])
        data = np.frombuffer(f.read(n * dt.itemsize), dtype=dt, count=n)
    return np.stack([data["x"], data["y"], data["z"]], axis=1).astype(np.float64)


def finish_one(nu, args):
    import numpy as np
    ndir = os.path.join(os.path.abspath(args.out_dir), "nu_%s" % nu)
    sdir, tdir = os.path.join(ndir, "splishsplash"), os.path.join(ndir, "truth")
    # scene.toml: rivulet's scene with the fluid's viscosity set to nu
    text = rivulet_cmd(args.rivulet, ["scenes", "cube_obstacles"]).stdout
    new, count = re.subn(r"(?m)^viscosity = [0-9.eE+-]+$", "viscosity = %s" % nu, text)
    if count != 1:
        raise SystemExit("expected one 'viscosity = ' line in the cube_obstacles scene, found %d" % count)
    with open(os.path.join(ndir, "scene.toml"), "w") as f:
        f.write(new)
    if os.path.isdir(tdir):
        shutil.rmtree(tdir)
    os.makedirs(tdir)
    nframes = round(SECONDS * FPS) + 1
    for k in range(nframes):
        src = os.path.join(sdir, "partio", "ParticleData_Fluid_%d.bgeo" % k)
        rivulet_cmd(args.rivulet, ["--threads", "1", "convert", src, os.path.join(tdir, "fluid_%05d.ply" % k)])
    # checks: count, inside the box, frame 0 = the lattice, the fluid falls
    xs = [read_ply_xyz(os.path.join(tdir, "fluid_%05d.ply" % k)) for k in range(nframes)]
    lo, hi = np.array(TANK_MIN), np.array(TANK_MAX)
    for k, x in enumerate(xs):
        if len(x) != 14 ** 3:
            raise SystemExit("frame %d has %d particles" % (k, len(x)))
        if (x < lo - 1e-3).any() or (x > hi + 1e-3).any():
            raise SystemExit("frame %d: particles outside the box: min %s max %s" % (k, x.min(0), x.max(0)))
    if abs(xs[0][:, 0].min() - 0.375) > 1e-5 or abs(xs[0][:, 1].max() - 2.225) > 1e-5:
        raise SystemExit("frame 0 is not the initial lattice")
    if not xs[10][:, 1].mean() < xs[0][:, 1].mean() - 0.1:
        raise SystemExit("the fluid does not fall")
    sanity = {}
    for t in (0.0, 0.5, 1.0):
        x = xs[round(t * FPS)]
        sanity["%.1f" % t] = {"mean_y": float(x[:, 1].mean()), "mean_x": float(x[:, 0].mean()),
                              "min_y": float(x[:, 1].min()), "max_x": float(x[:, 0].max()),
                              "spread_xz_std": float(np.sqrt(x[:, 0].var() + x[:, 2].var()))}
    run = json.load(open(os.path.join(sdir, "run.json")))
    run["sanity"] = sanity
    with open(os.path.join(sdir, "run.json"), "w") as f:
        json.dump(run, f, indent=1)
    if args.render:
        vdir = os.path.join(ndir, "video")
        rivulet_cmd(args.rivulet, ["--threads", str(args.threads), "render", tdir, "--scene",
                                   os.path.join(ndir, "scene.toml"), "--camera",
                                   os.path.join(REPO, "cameras", "cube_obstacles.toml"), "--out", vdir, "--force"])
    return run


def main():
    args = parse_args(sys.argv[1:])
    if os.environ.get(CHILD_ENV) != "1":
        gl = find_gl_dispatch(None)
        if gl is None:
            sys.exit("libGLdispatch.so.0 not found: apt-get install -y libglvnd0 libgl1 libglx0")
        env = dict(os.environ, OMP_NUM_THREADS=str(args.threads), OMP_WAIT_POLICY="PASSIVE", **{CHILD_ENV: "1"})
        pre = env.get("LD_PRELOAD", "")
        if gl not in pre.split(":"):
            env["LD_PRELOAD"] = gl + (":" + pre if pre else "")
        os.execve(sys.executable, [sys.executable, os.path.abspath(__file__)] + sys.argv[1:], env)
    if args.child is not None:
        run_one(args.child, args)
        return
    os.makedirs(args.out_dir, exist_ok=True)
    rows = []
    for nu in args.nus:
        float(nu)
        log = os.path.join(os.path.abspath(args.out_dir), "nu_%s.log" % nu)
        cmd = [sys.executable, os.path.abspath(__file__), args.out_dir, "--child", nu, "--threads", str(args.threads),
               "--visco-max-iter", str(args.visco_max_iter), "--visco-max-error", str(args.visco_max_error)]
        with open(log, "w") as f:
            r = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT)
        with open(log) as f:
            tail = [l.rstrip() for l in f if l.startswith("nu ")]
        if r.returncode != 0:
            sys.exit("nu %s: SPlisHSPlasH run failed (rc %d), see %s" % (nu, r.returncode, log))
        print("\n".join(tail), flush=True)
        run = finish_one(nu, args)
        rows.append((nu, run))
    print("\n| ν (m²/s) | steps | visco CG iters mean / max | wall s | mean y 0.5 s | mean x 0.5 s | mean y 1.0 s | mean x 1.0 s |")
    print("|---|---|---|---|---|---|---|---|")
    for nu, run in rows:
        s = run["sanity"]
        print("| %s | %d | %.1f / %d | %.1f | %.3f | %.3f | %.3f | %.3f |" % (
            nu, run["steps"], run["visco_iterations_mean"], run["visco_iterations_max"], run["wall_s_run_total"],
            s["0.5"]["mean_y"], s["0.5"]["mean_x"], s["1.0"]["mean_y"], s["1.0"]["mean_x"]))


if __name__ == "__main__":
    main()
