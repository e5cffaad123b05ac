#!/usr/bin/env python3
"""Runs a small SPlisHSPlasH scene (a 0.4 m block of water falling in a 1 m box, r = 0.025,
0.4 s) with its own partio (.bgeo) and VTK exporters on, so that rivulet's readers and
importer can be checked on files SPlisHSPlasH really wrote.

Usage: python3 bench/splishsplash/export_frames.py OUT_DIR
Then:  rivulet import-splishsplash OUT_DIR/partio --fps 25 --boundary OUT_DIR/box_inward.obj --out x.safetensors
       rivulet convert OUT_DIR/vtk/ParticleData_Fluid_5.vtk frame5.ply"""
import json, os, sys

CHILD = "RIVULET_EXPORT_CHILD"
GL = "/usr/lib/x86_64-linux-gnu/libGLdispatch.so.0"

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from dam_break import BOX_OBJ as BOX  # noqa: E402  (the same unit box, outward faces)


def main():
    out = os.path.abspath(sys.argv[1])
    if os.environ.get(CHILD) != "1":
        env = dict(os.environ, OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE", LD_PRELOAD=GL, **{CHILD: "1"})
        os.execve(sys.executable, [sys.executable, os.path.abspath(__file__), out], env)
    import pysplishsplash as sph
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "unit_box.obj"), "w") as f:
        f.write(BOX)
    # The same box in world coordinates with inward faces (normals into the fluid), for rivulet.
    lines = BOX.replace("-0.5", "0.0").replace("0.5", "1.0").splitlines()
    flipped = [(" ".join(["f", l.split()[1], l.split()[3], l.split()[2]]) if l.startswith("f") else l) for l in lines]
    with open(os.path.join(out, "box_inward.obj"), "w") as f:
        f.write("\n".join(flipped) + "\n")
    scene = {
        "Configuration": {"particleRadius": 0.025, "simulationMethod": 4, "timeStepSize": 0.001,
                          "cflMethod": 1, "cflFactor": 0.5, "cflMaxTimeStepSize": 0.005, "stopAt": 0.4,
                          "boundaryHandlingMethod": 0, "enablePartioExport": True, "enableVTKExport": True,
                          "dataExportFPS": 25, "particleAttributes": "velocity;density"},
        "Materials": [{"id": "Fluid", "density0": 1000, "viscosity": 0.01, "viscosityMethod": 1}],
        "RigidBodies": [{"geometryFile": os.path.join(out, "unit_box.obj"), "translation": [0.5, 0.5, 0.5],
                         "rotationAxis": [1, 0, 0], "rotationAngle": 0, "scale": [1, 1, 1],
                         "isDynamic": False, "isWall": True, "mapInvert": True}],
        "FluidBlocks": [{"id": "Fluid", "denseMode": 0, "start": [0.3, 0.4, 0.3], "end": [0.7, 0.8, 0.7]}],
    }
    path = os.path.join(out, "scene.json")
    with open(path, "w") as f:
        json.dump(scene, f, indent=1)
    base = sph.Exec.SimulatorBase()
    base.init(sceneFile=path, programName="rivulet-export", useCache=False, outputDir=out,
              initialPause=False, useGui=False, stopAt=0.4)
    base.run()
    for d in ("partio", "vtk"):
        p = os.path.join(out, d)
        print(d, sorted(os.listdir(p))[:3] if os.path.isdir(p) else "missing")


if __name__ == "__main__":
    main()
