#!/usr/bin/env python3
"""Path-traced test footage for rivulet's video -> particles stage.

Each clip is a scene simulated by rivulet's reference solver (`rivulet simulate`), its
liquid surface meshed from the particles by splashsurf (`pysplashsurf`, smoothing length 2r,
cubes of 0.75r, iso level 0.6, weighted Laplacian smoothing), and filmed by Blender's Cycles
path tracer on the CPU (the `bpy` package): refractive clear or tinted water, or an opaque
honey-coloured liquid, over textured floors and walls, with hard or soft lighting and shadows,
from cameras at several elevations.

A clip folder has the layout `rivulet render` writes, so every rivulet command reads it as it
is:

    frame_NNNNN.png            the path-traced frames (8-bit RGB)
    background/background.png  the clean plate: the same render without the liquid
    masks/mask_NNNNN.png       true fluid masks: pixels whose first surface is the liquid
    depth/depth_NNNNN.png      true planar depth of the first surface, 16-bit millimetres
    truth/fluid_NNNNN.ply      the simulated particles of each frame
    camera.toml, scene.toml    rivulet's camera and scene
    clip.json                  material, background, light, split, render settings and cost

Masks and depth are ray cast against the same meshes Cycles renders (mathutils' BVH), with
rivulet's pinhole model: pixel (i, j) looks through its centre (i + 0.5, j + 0.5).

    pip install bpy==5.0.1 pysplashsurf==0.14.1.0     # Python 3.11
    cargo build --release
    python3 bench/pathtraced/make_clips.py --out bench/pathtraced/clips [--only NAME ...]
    python3 bench/pathtraced/make_clips.py --renderer rivulet --out out/own_clips

A rerun skips the frames already written, so an interrupted run resumes. CI never runs this:
the clips it makes are committed.
"""

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import time
import tomllib

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))

# A ball of water thrown at the far wall: it splashes and breaks up into spray.
THROWN_BALL = """
name = "{name}"
duration = {duration}
fps = 50

[solver]
particle_radius = 0.025

[container]
shape = "box"
min = [0.0, 0.0, 0.0]
max = [2.4, 1.6, 1.6]

[[fluid]]
shape = "sphere"
radius = 0.3
position = [0.55, {height}, 0.8]
velocity = [{speed}, 0.8, {sideways}]
viscosity = {viscosity}
"""

# The clips. "split": "tune" clips may be looked at while choosing methods and settings;
# "heldout" clips are kept out of all tuning and serve only the final tables.
CLIPS = [
    dict(name="clear_block", scene="falling_block", material="clear", background="checker",
         light="sun_hard", elevation=18.0, azimuth=0.0, start=8, count=20, split="tune"),
    dict(name="tinted_hemisphere", scene="falling_hemisphere", material="tinted",
         background="wood", light="sun_low", elevation=30.0, azimuth=-20.0, start=8, count=20,
         split="tune"),
    dict(name="opaque_wedge", scene="falling_wedge", material="honey", background="tiles",
         light="sun_hard", elevation=14.0, azimuth=15.0, start=8, count=20, split="tune"),
    dict(name="clear_hemisphere", scene="falling_hemisphere", material="clear",
         background="marble", light="area_soft", elevation=24.0, azimuth=12.0, start=8,
         count=20, split="tune"),
    dict(name="clear_throw", scene=("thrown_ball_c", dict(height=0.8, speed=3.8, sideways=-0.4,
         viscosity=0.005)), material="clear", background="tiles", light="sun_low",
         elevation=16.0, azimuth=-10.0, start=14, count=20, split="tune"),
    # Added to train the learned segmenter on more than five clips (tune split; no scene,
    # floor or light setting of a held-out clip that the tune clips above lack).
    dict(name="clear_donut", scene="falling_donut", material="clear", background="checker",
         light="sun_low", elevation=28.0, azimuth=15.0, start=8, count=20, split="tune"),
    dict(name="clear_wedge", scene="falling_wedge", material="clear", background="wood",
         light="sun_hard", elevation=20.0, azimuth=-12.0, start=8, count=20, split="tune"),
    dict(name="clear_lob", scene=("thrown_ball_d", dict(height=1.0, speed=3.2, sideways=0.5,
         viscosity=0.005)), material="clear", background="marble", light="area_soft",
         elevation=30.0, azimuth=18.0, start=14, count=20, split="tune"),
    dict(name="tinted_throw", scene=("thrown_ball_e", dict(height=0.75, speed=4.2,
         sideways=-0.1, viscosity=0.005)), material="tinted", background="tiles",
         light="sun_hard", elevation=22.0, azimuth=-5.0, start=14, count=20, split="tune"),
    dict(name="opaque_block", scene="falling_block", material="honey", background="wood",
         light="area_soft", elevation=26.0, azimuth=-18.0, start=8, count=20, split="tune"),
    # The second round for the learned segmenter (tune split; the same rule: no scene, floor
    # or light that only a held-out clip has): new cameras, later phases of the falls (liquid
    # spreading over the floor), other throws, and each material over more floors.
    dict(name="clear_block_late", scene="falling_block", material="clear", background="tiles",
         light="area_soft", elevation=32.0, azimuth=20.0, start=30, count=20, split="tune"),
    dict(name="clear_hemisphere_low", scene="falling_hemisphere", material="clear",
         background="wood", light="sun_low", elevation=12.0, azimuth=-25.0, start=14,
         count=20, split="tune"),
    dict(name="clear_toss", scene=("thrown_ball_f", dict(height=0.6, speed=4.6, sideways=0.1,
         viscosity=0.005)), material="clear", background="checker", light="sun_hard",
         elevation=26.0, azimuth=8.0, start=12, count=20, split="tune"),
    dict(name="clear_lob_slow", scene=("thrown_ball_g", dict(height=1.1, speed=2.8,
         sideways=-0.5, viscosity=0.005)), material="clear", background="wood",
         light="area_soft", elevation=20.0, azimuth=-22.0, start=16, count=20, split="tune"),
    dict(name="clear_donut_late", scene="falling_donut", material="clear", background="tiles",
         light="area_soft", elevation=34.0, azimuth=-8.0, start=14, count=20, split="tune"),
    dict(name="clear_wedge_late", scene="falling_wedge", material="clear", background="marble",
         light="sun_low", elevation=15.0, azimuth=25.0, start=20, count=20, split="tune"),
    dict(name="clear_hurl", scene=("thrown_ball_h", dict(height=0.85, speed=5.0, sideways=-0.3,
         viscosity=0.005)), material="clear", background="marble", light="sun_hard",
         elevation=18.0, azimuth=12.0, start=18, count=20, split="tune"),
    dict(name="clear_block_high", scene="falling_block", material="clear", background="wood",
         light="sun_low", elevation=38.0, azimuth=-15.0, start=12, count=20, split="tune"),
    dict(name="tinted_block", scene="falling_block", material="tinted", background="checker",
         light="area_soft", elevation=20.0, azimuth=10.0, start=10, count=20, split="tune"),
    dict(name="tinted_lob", scene=("thrown_ball_i", dict(height=0.9, speed=3.5, sideways=0.4,
         viscosity=0.005)), material="tinted", background="marble", light="sun_low",
         elevation=28.0, azimuth=-12.0, start=14, count=20, split="tune"),
    dict(name="opaque_throw", scene=("thrown_ball_j", dict(height=0.7, speed=4.0, sideways=0.2,
         viscosity=0.005)), material="honey", background="tiles", light="area_soft",
         elevation=24.0, azimuth=-20.0, start=14, count=20, split="tune"),
    dict(name="opaque_hemisphere", scene="falling_hemisphere", material="honey",
         background="marble", light="sun_low", elevation=32.0, azimuth=5.0, start=10,
         count=20, split="tune"),
    # The third round: more throws and spray, and the falls from other sides.
    dict(name="clear_throw_far", scene=("thrown_ball_k", dict(height=0.65, speed=4.3,
         sideways=0.45, viscosity=0.005)), material="clear", background="wood",
         light="sun_hard", elevation=22.0, azimuth=-18.0, start=16, count=20, split="tune"),
    dict(name="clear_spray_low", scene=("thrown_ball_l", dict(height=0.8, speed=4.8,
         sideways=-0.1, viscosity=0.005)), material="clear", background="tiles",
         light="area_soft", elevation=14.0, azimuth=22.0, start=20, count=20, split="tune"),
    dict(name="clear_lob_late", scene=("thrown_ball_m", dict(height=1.0, speed=3.6, sideways=0.0,
         viscosity=0.005)), material="clear", background="checker", light="sun_low",
         elevation=30.0, azimuth=0.0, start=26, count=20, split="tune"),
    dict(name="clear_hemisphere_high", scene="falling_hemisphere", material="clear",
         background="checker", light="sun_hard", elevation=36.0, azimuth=-28.0, start=10,
         count=20, split="tune"),
    dict(name="clear_donut_side", scene="falling_donut", material="clear", background="wood",
         light="sun_hard", elevation=18.0, azimuth=28.0, start=10, count=20, split="tune"),
    dict(name="clear_wedge_high", scene="falling_wedge", material="clear", background="tiles",
         light="area_soft", elevation=33.0, azimuth=-5.0, start=12, count=20, split="tune"),
    dict(name="clear_block_side", scene="falling_block", material="clear", background="marble",
         light="sun_hard", elevation=22.0, azimuth=30.0, start=16, count=20, split="tune"),
    dict(name="tinted_spray", scene=("thrown_ball_n", dict(height=0.75, speed=4.6, sideways=0.35,
         viscosity=0.005)), material="tinted", background="wood", light="area_soft",
         elevation=26.0, azimuth=15.0, start=16, count=20, split="tune"),
    dict(name="opaque_lob", scene=("thrown_ball_o", dict(height=1.0, speed=3.3, sideways=-0.35,
         viscosity=0.005)), material="honey", background="checker", light="sun_low",
         elevation=18.0, azimuth=-8.0, start=16, count=20, split="tune"),
    dict(name="tinted_donut", scene="falling_donut", material="tinted", background="marble",
         light="sun_hard", elevation=24.0, azimuth=-20.0, start=12, count=20, split="tune"),
    dict(name="clear_obstacles", scene="cube_obstacles", material="clear", background="marble",
         light="sun_hard", elevation=25.0, azimuth=10.0, start=12, count=20, split="heldout"),
    dict(name="clear_splash", scene=("thrown_ball_a", dict(height=0.7, speed=4.0, sideways=0.3,
         viscosity=0.005)), material="clear", background="concrete", light="area_soft",
         elevation=35.0, azimuth=-15.0, start=14, count=20, split="heldout"),
    dict(name="opaque_splash", scene=("thrown_ball_b", dict(height=0.9, speed=4.5, sideways=-0.2,
         viscosity=0.005)), material="honey", background="checker", light="sun_hard",
         elevation=20.0, azimuth=20.0, start=14, count=20, split="heldout"),
]

# Training clips filmed by rivulet's own renderer (`rivulet render`: shaded spheres over a
# checkered floor) from the same kind of cameras: `--renderer rivulet`. Fast, so not
# committed; the learned reconstruction trains on them beside the "tune" clips above.
OWN_CLIPS = [
    dict(name=f"own_{scene}_{int(elev)}", scene=scene, elevation=elev, azimuth=az, start=st,
         count=20, split="train")
    for scene, st in [("falling_block", 4), ("falling_hemisphere", 4), ("falling_wedge", 4),
                      ("falling_donut", 4), ("cube_obstacles", 10)]
    for elev, az in [(8.0, 0.0), (22.0, -18.0), (36.0, 14.0)]
] + [
    dict(name=f"own_thrown_{k}", scene=(f"thrown_ball_own{k}", dict(height=h, speed=v,
         sideways=sd, viscosity=0.005)), elevation=el, azimuth=az, start=12, count=20,
         split="train")
    for k, (h, v, sd, el, az) in enumerate([(0.6, 3.5, 0.2, 12.0, 10.0),
                                            (1.0, 4.2, -0.3, 30.0, -20.0)])
]

WIDTH, HEIGHT, FOV_Y = 320, 240, 40.0
SAMPLES = 48
FAR = 1.0e4


def rivulet_bin():
    path = os.path.join(ROOT, "target", "release", "rivulet")
    if not os.path.exists(path):
        sys.exit(f"{path}: not built; run `cargo build --release` first")
    return path


def run(cmd):
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


def read_ply_positions(path):
    """x, y, z of a binary little-endian PLY of float properties (rivulet's particle files)."""
    with open(path, "rb") as f:
        data = f.read()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        sys.exit(f"{path}: expected a binary little-endian PLY")
    n = next(int(l.split()[2]) for l in header if l.startswith("element vertex"))
    props = [l.split()[2] for l in header if l.startswith("property float")]
    rows = np.frombuffer(data[end:end + 4 * n * len(props)], dtype="<f4").reshape(n, len(props))
    xyz = rows[:, [props.index("x"), props.index("y"), props.index("z")]]
    # Fancy indexing may give a Fortran-ordered array; pysplashsurf reads C order.
    return np.ascontiguousarray(xyz, dtype=np.float64)


def read_obj(path):
    verts, tris = [], []
    with open(path) as f:
        for line in f:
            p = line.split()
            if not p:
                continue
            if p[0] == "v":
                verts.append([float(c) for c in p[1:4]])
            elif p[0] == "f":
                tris.append([int(c.split("/")[0]) - 1 for c in p[1:4]])
    return np.array(verts, dtype=np.float64), np.array(tris, dtype=np.int64)


def camera_for(lo, hi, elevation, azimuth):
    """A camera in front of the container (+z side), looking at its lower middle, at
    `elevation` degrees above the horizontal and `azimuth` degrees around the vertical."""
    lo, hi = np.asarray(lo), np.asarray(hi)
    size = hi - lo
    target = np.array([(lo[0] + hi[0]) / 2, lo[1] + 0.3 * size[1], (lo[2] + hi[2]) / 2])
    dist = 1.45 * max(size[0], size[1]) / math.tan(math.radians(FOV_Y) / 2) / 2 + size[2] / 2
    e, a = math.radians(elevation), math.radians(azimuth)
    d = np.array([math.sin(a) * math.cos(e), math.sin(e), math.cos(a) * math.cos(e)])
    pos = target + dist * d
    return dict(position=[round(float(c), 4) for c in pos],
                look_at=[round(float(c), 4) for c in target], up=[0.0, 1.0, 0.0],
                fov_y_deg=FOV_Y, width=WIDTH, height=HEIGHT)


def camera_toml(cam):
    fmt = lambda v: "[" + ", ".join(repr(float(c)) for c in v) + "]"
    return (f"position = {fmt(cam['position'])}\nlook_at = {fmt(cam['look_at'])}\n"
            f"up = {fmt(cam['up'])}\nfov_y_deg = {cam['fov_y_deg']}\n"
            f"width = {cam['width']}\nheight = {cam['height']}\n")


def camera_frame(cam):
    eye = np.array(cam["position"])
    fwd = np.array(cam["look_at"]) - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, np.array(cam["up"]))
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    focal = (cam["height"] / 2) / math.tan(math.radians(cam["fov_y_deg"]) / 2)
    return eye, fwd, right, up, focal


def pixel_rays(cam):
    """Unit ray directions through the pixel centres, row-major, rows going down."""
    eye, fwd, right, up, focal = camera_frame(cam)
    w, h = cam["width"], cam["height"]
    i, j = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    d = (fwd[None, None, :] + ((i - w / 2) / focal)[..., None] * right
         - ((j - h / 2) / focal)[..., None] * up)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return eye, d.reshape(-1, 3), fwd


def to_blender(p):
    """rivulet's y-up world to Blender's z-up: (x, y, z) -> (x, -z, y), a rotation."""
    p = np.asarray(p, dtype=np.float64)
    return np.stack([p[..., 0], -p[..., 2], p[..., 1]], axis=-1)


def fluid_mesh(positions, r):
    import pysplashsurf

    mesh_with_data, _ = pysplashsurf.reconstruction_pipeline(
        np.ascontiguousarray(positions, dtype=np.float64), particle_radius=r, rest_density=1000.0,
        smoothing_length=2.0, cube_size=0.75, iso_surface_threshold=0.6,
        mesh_smoothing_iters=15, mesh_smoothing_weights=True,
        multi_threading=True)
    m = mesh_with_data.mesh
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.triangles, dtype=np.int64)


def floor_plane(y0, half=30.0):
    """The floor: a large square at the container's bottom, as (vertices, triangles)."""
    v = np.array([[-half, y0, -half], [half, y0, -half], [half, y0, half], [-half, y0, half]],
                 dtype=np.float64)
    return v, np.array([[0, 2, 1], [0, 3, 2]])


def facing(verts, tris, eye):
    """Triangles whose normal (facing the fluid) faces the camera: what an open-fronted
    view of the container shows, as rivulet's own renderer draws it."""
    a, b, c = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    n = np.cross(b - a, c - a)
    return tris[np.einsum("ij,ij->i", n, eye[None, :] - a) > 0]


# ---------------------------------------------------------------- Blender scene building


def material(bpy, name, kind):
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    link = nt.links.new
    if kind in ("clear", "tinted"):
        glass = nt.nodes.new("ShaderNodeBsdfGlass")
        glass.inputs["IOR"].default_value = 1.333
        glass.inputs["Roughness"].default_value = 0.0
        glass.inputs["Color"].default_value = (1, 1, 1, 1)
        link(glass.outputs[0], out.inputs["Surface"])
        if kind == "tinted":
            vol = nt.nodes.new("ShaderNodeVolumeAbsorption")
            vol.inputs["Color"].default_value = (0.35, 0.7, 0.95, 1)
            vol.inputs["Density"].default_value = 2.5
            link(vol.outputs[0], out.inputs["Volume"])
        return mat
    bsdf = nt.nodes.new("ShaderNodeBsdfPrincipled")
    link(bsdf.outputs[0], out.inputs["Surface"])
    if kind == "honey":
        bsdf.inputs["Base Color"].default_value = (0.78, 0.36, 0.04, 1)
        bsdf.inputs["Roughness"].default_value = 0.12
        return mat
    # Textured solids: procedural, so nothing is downloaded.
    coord = nt.nodes.new("ShaderNodeTexCoord")
    bsdf.inputs["Roughness"].default_value = 0.6

    def ramped(node, inputs, lo, hi):
        """A procedural texture in object coordinates, its factor mapped from lo to hi."""
        tex = nt.nodes.new(node)
        for k, v in inputs.items():
            tex.inputs[k].default_value = v
        ramp = nt.nodes.new("ShaderNodeValToRGB")
        ramp.color_ramp.elements[0].color = (*lo, 1)
        ramp.color_ramp.elements[1].color = (*hi, 1)
        link(coord.outputs["Object"], tex.inputs["Vector"])
        link(tex.outputs["Fac"], ramp.inputs["Fac"])
        link(ramp.outputs["Color"], bsdf.inputs["Base Color"])
    if kind == "checker":
        tex = nt.nodes.new("ShaderNodeTexChecker")
        tex.inputs["Color1"].default_value = (0.75, 0.75, 0.72, 1)
        tex.inputs["Color2"].default_value = (0.18, 0.2, 0.26, 1)
        tex.inputs["Scale"].default_value = 6.0
        link(coord.outputs["Object"], tex.inputs["Vector"])
        link(tex.outputs["Color"], bsdf.inputs["Base Color"])
    elif kind == "tiles":
        tex = nt.nodes.new("ShaderNodeTexBrick")
        tex.inputs["Color1"].default_value = (0.55, 0.3, 0.22, 1)
        tex.inputs["Color2"].default_value = (0.45, 0.25, 0.2, 1)
        tex.inputs["Mortar"].default_value = (0.85, 0.85, 0.8, 1)
        tex.inputs["Scale"].default_value = 4.0
        link(coord.outputs["Object"], tex.inputs["Vector"])
        link(tex.outputs["Color"], bsdf.inputs["Base Color"])
    elif kind == "wood":
        ramped("ShaderNodeTexWave", dict(Scale=1.5, Distortion=6.0, Detail=3.0),
               (0.32, 0.17, 0.07), (0.72, 0.5, 0.3))
    elif kind == "marble":
        ramped("ShaderNodeTexNoise", dict(Scale=3.0, Detail=8.0, Distortion=2.0),
               (0.2, 0.22, 0.24), (0.9, 0.9, 0.88))
        bsdf.inputs["Roughness"].default_value = 0.25
    elif kind == "concrete":
        # Nearly featureless: the hard case for seeing clear water against its background.
        ramped("ShaderNodeTexNoise", dict(Scale=40.0), (0.42, 0.42, 0.4), (0.5, 0.5, 0.48))
        bsdf.inputs["Roughness"].default_value = 0.8
    else:
        raise ValueError(kind)
    return mat


def add_mesh(bpy, name, verts, tris, mat, smooth=False):
    me = bpy.data.meshes.new(name)
    me.from_pydata(to_blender(verts).tolist(), [], tris.tolist())
    me.update()
    if smooth:
        me.polygons.foreach_set("use_smooth", [True] * len(me.polygons))
    me.materials.append(mat)
    ob = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(ob)
    return ob


def setup_blender(clip, cam, solids, floor, lo):
    import bpy
    from mathutils import Matrix, Vector

    bpy.ops.wm.read_factory_settings(use_empty=True)
    sc = bpy.context.scene
    sc.render.engine = "CYCLES"
    sc.cycles.device = "CPU"
    sc.cycles.samples = SAMPLES
    sc.cycles.use_denoising = True
    sc.cycles.denoiser = "OPENIMAGEDENOISE"
    sc.cycles.max_bounces = 12
    sc.cycles.transmission_bounces = 12
    sc.cycles.seed = 7
    sc.render.resolution_x, sc.render.resolution_y = cam["width"], cam["height"]
    sc.render.resolution_percentage = 100
    sc.render.image_settings.file_format = "PNG"
    sc.render.image_settings.color_mode = "RGB"
    sc.render.image_settings.color_depth = "8"
    sc.render.film_transparent = False

    world = bpy.data.worlds.new("sky")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.55, 0.65, 0.8, 1)
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.7
    sc.world = world

    surround = material(bpy, "surround", clip["background"])
    wall = material(bpy, "wall", "concrete" if clip["background"] != "concrete" else "checker")
    add_mesh(bpy, "floor", *floor, surround)
    for name, (v, t) in solids.items():
        add_mesh(bpy, name, v, t, wall if name == "container" else surround)

    # Lights.
    light = clip["light"]
    if light in ("sun_hard", "sun_low"):
        sun = bpy.data.lights.new("sun", "SUN")
        sun.energy = 4.0
        sun.angle = math.radians(0.6)
        ob = bpy.data.objects.new("sun", sun)
        elev = 55.0 if light == "sun_hard" else 28.0
        ob.rotation_euler = (math.radians(90 - elev), 0.0, math.radians(35.0))
        sc.collection.objects.link(ob)
    else:
        area = bpy.data.lights.new("area", "AREA")
        area.energy = 900.0
        area.size = 3.0
        ob = bpy.data.objects.new("area", area)
        c = (np.array(lo) + np.array([1.2, 0.0, 0.8]))
        ob.location = tuple(to_blender([c[0] + 1.0, 3.5, c[2] + 1.5]))
        ob.rotation_euler = (math.radians(25), 0.0, math.radians(20))
        sc.collection.objects.link(ob)

    # The camera, rivulet's pinhole: vertical field of view, square pixels.
    eye, fwd, right, up, _ = camera_frame(cam)
    cd = bpy.data.cameras.new("camera")
    cd.sensor_fit = "VERTICAL"
    cd.angle_y = math.radians(cam["fov_y_deg"])
    cd.clip_start = 0.01
    cd.clip_end = 100.0
    co = bpy.data.objects.new("camera", cd)
    r_b, u_b, f_b = (to_blender(v) for v in (right, up, fwd))
    rot = Matrix([[r_b[k], u_b[k], -f_b[k]] for k in range(3)])
    co.matrix_world = Matrix.Translation(Vector(to_blender(eye))) @ rot.to_4x4()
    sc.collection.objects.link(co)
    sc.camera = co
    return bpy, material(bpy, "liquid", clip["material"])


def render_to(bpy, path):
    tmp = path + ".tmp.png"
    bpy.context.scene.render.filepath = tmp
    bpy.ops.render.render(write_still=True)
    os.replace(tmp, path)


def truth_images(cam, fluid, solids):
    """The true mask (the liquid is the first surface) and planar depth (of any first
    surface, 0 where only sky is seen), ray cast with rivulet's pinhole model."""
    from mathutils import Vector
    from mathutils.bvhtree import BVHTree

    eye, dirs, fwd = pixel_rays(cam)
    trees = []
    for v, t in [fluid] + list(solids):
        if len(t):
            trees.append(BVHTree.FromPolygons([tuple(p) for p in v], [tuple(f) for f in t]))
        else:
            trees.append(None)
    e = Vector(eye)
    n = len(dirs)
    mask = np.zeros(n, dtype=np.uint8)
    depth = np.zeros(n, dtype=np.float64)
    for k in range(n):
        d = Vector(dirs[k])
        # mathutils misreports misses when the range is infinite: keep it finite.
        best, is_fluid = FAR, False
        for ti, tree in enumerate(trees):
            if tree is None:
                continue
            hit = tree.ray_cast(e, d, best)
            if hit[0] is not None and hit[3] < best:
                best, is_fluid = hit[3], ti == 0
        if best < FAR:
            depth[k] = best * float(np.dot(dirs[k], fwd))
            mask[k] = 255 if is_fluid else 0
    h, w = cam["height"], cam["width"]
    return mask.reshape(h, w), depth.reshape(h, w)


def save_gray(path, arr):
    """An 8-bit (uint8) or 16-bit (uint16) greyscale PNG, written with zlib alone, atomically."""
    import struct
    import zlib

    h, w = arr.shape
    if arr.dtype == np.uint16:
        depth, raw = 16, arr.astype(">u2").tobytes()
        row = w * 2
    else:
        depth, raw = 8, arr.astype(np.uint8).tobytes()
        row = w
    lines = b"".join(b"\x00" + raw[y * row:(y + 1) * row] for y in range(h))

    def chunk(kind, data):
        c = kind + data
        return struct.pack(">I", len(data)) + c + struct.pack(">I", zlib.crc32(c) & 0xFFFFFFFF)

    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, depth, 0, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(lines, 9)) + chunk(b"IEND", b""))
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(png)
    os.replace(tmp, path)


def scene_arg(clip, work):
    scene = clip["scene"]
    if isinstance(scene, str):
        return scene, scene
    name, params = scene
    duration = (clip["start"] + clip["count"] + 2) / 50.0
    path = os.path.join(work, f"{name}.toml")
    with open(path, "w") as f:
        f.write(THROWN_BALL.format(name=name, duration=duration, **params))
    return path, name


def make_own_clip(clip, out_root, work):
    """A clip filmed by `rivulet render` (depth and masks by its z-buffer), in the same
    layout as the path-traced ones."""
    rivulet = rivulet_bin()
    out = os.path.join(out_root, clip["name"])
    if os.path.exists(os.path.join(out, "clip.json")):
        return
    scene, scene_name = scene_arg(clip, work)
    seconds = (clip["start"] + clip["count"]) / 50.0 + 0.02
    sim = os.path.join(work, f"sim_{scene_name}")
    if not os.path.exists(os.path.join(sim, "summary.json")):
        run([rivulet, "simulate", scene, "--out", sim, "--seconds", f"{seconds}", "--force"])
    with open(os.path.join(sim, "scene.toml"), "rb") as f:
        spec = tomllib.load(f)
    cam = camera_for(spec["container"]["min"], spec["container"]["max"], clip["elevation"],
                     clip["azimuth"])
    picked = os.path.join(work, f"picked_{clip['name']}")
    shutil.rmtree(picked, ignore_errors=True)
    os.makedirs(picked)
    for k in range(clip["count"]):
        shutil.copy(os.path.join(sim, f"fluid_{clip['start'] + k:05d}.ply"),
                    os.path.join(picked, f"fluid_{k:05d}.ply"))
    cam_path = os.path.join(work, f"camera_{clip['name']}.toml")
    with open(cam_path, "w") as f:
        f.write(camera_toml(cam))
    run([rivulet, "render", picked, "--camera", cam_path, "--scene",
         os.path.join(sim, "scene.toml"), "--out", out, "--depth", "--masks", "--force"])
    shutil.copy(cam_path, os.path.join(out, "camera.toml"))
    shutil.copy(os.path.join(sim, "scene.toml"), os.path.join(out, "scene.toml"))
    shutil.copytree(picked, os.path.join(out, "truth"), dirs_exist_ok=True)
    meta = dict(clip, scene=scene_name, renderer="rivulet render", width=WIDTH, height=HEIGHT,
                fps=50, first_simulated_frame=clip["start"])
    with open(os.path.join(out, "clip.json"), "w") as f:
        json.dump(meta, f, indent=1)


def make_clip(clip, out_root, work):
    rivulet = rivulet_bin()
    out = os.path.join(out_root, clip["name"])
    for sub in ("background", "masks", "depth", "truth"):
        os.makedirs(os.path.join(out, sub), exist_ok=True)
    scene, scene_name = scene_arg(clip, work)
    seconds = (clip["start"] + clip["count"]) / 50.0 + 0.02
    sim = os.path.join(work, f"sim_{clip['name']}")
    if not os.path.exists(os.path.join(sim, "summary.json")):
        run([rivulet, "simulate", scene, "--out", sim, "--seconds", f"{seconds}", "--force"])
    solids_dir = os.path.join(work, f"solids_{clip['name']}")
    run([rivulet, "scenes", os.path.join(sim, "scene.toml"), "--obj", solids_dir])
    with open(os.path.join(sim, "scene.toml"), "rb") as f:
        spec = tomllib.load(f)
    r = spec["solver"]["particle_radius"]
    lo, hi = spec["container"]["min"], spec["container"]["max"]
    cam = camera_for(lo, hi, clip["elevation"], clip["azimuth"])
    with open(os.path.join(out, "camera.toml"), "w") as f:
        f.write(camera_toml(cam))
    shutil.copy(os.path.join(sim, "scene.toml"), os.path.join(out, "scene.toml"))

    eye = np.array(cam["position"])
    solids = {}
    for fn in sorted(os.listdir(solids_dir)):
        v, t = read_obj(os.path.join(solids_dir, fn))
        t = facing(v, t, eye)
        if fn == "container.obj":
            # The floor plane stands in for the container's bottom.
            t = t[~np.all(np.isclose(v[t][:, :, 1], lo[1]), axis=1)]
        solids[fn[:-4]] = (v, t)

    floor = floor_plane(lo[1])
    bpy, liquid = setup_blender(clip, cam, solids, floor, lo)
    solid_list = [floor] + list(solids.values())
    cost = {"render_s": 0.0, "mesh_s": 0.0, "truth_s": 0.0}
    plate = os.path.join(out, "background", "background.png")
    if not os.path.exists(plate):
        t0 = time.time()
        render_to(bpy, plate)
        cost["render_s"] += time.time() - t0
    fluid_ob = None
    for k in range(clip["count"]):
        src = os.path.join(sim, f"fluid_{clip['start'] + k:05d}.ply")
        frame = os.path.join(out, f"frame_{k:05d}.png")
        shutil.copy(src, os.path.join(out, "truth", f"fluid_{k:05d}.ply"))
        if os.path.exists(frame) and os.path.exists(os.path.join(out, "depth", f"depth_{k:05d}.png")):
            continue
        t0 = time.time()
        verts, tris = fluid_mesh(read_ply_positions(src), r)
        cost["mesh_s"] += time.time() - t0
        if fluid_ob is not None:
            old = fluid_ob.data
            bpy.data.objects.remove(fluid_ob)
            bpy.data.meshes.remove(old)
        fluid_ob = add_mesh(bpy, "liquid", verts, tris, liquid, smooth=True)
        t0 = time.time()
        render_to(bpy, frame)
        cost["render_s"] += time.time() - t0
        t0 = time.time()
        mask, depth = truth_images(cam, (verts, tris), solid_list)
        save_gray(os.path.join(out, "masks", f"mask_{k:05d}.png"), mask)
        save_gray(os.path.join(out, "depth", f"depth_{k:05d}.png"),
                  np.clip(np.round(depth * 1e3), 0, 65535).astype(np.uint16))
        cost["truth_s"] += time.time() - t0
        print(f"{clip['name']}: frame {k + 1}/{clip['count']} "
              f"({cost['render_s']:.0f} s rendering so far)", flush=True)
    meta = dict(clip)
    meta["scene"] = scene_name
    meta.update(samples=SAMPLES, denoiser="OpenImageDenoise", engine="Cycles (CPU)",
                blender=bpy.app.version_string, width=WIDTH, height=HEIGHT, fps=50,
                particle_radius=r, first_simulated_frame=clip["start"],
                mesher="pysplashsurf: smoothing length 2r, cube 0.75r, iso 0.6, 15 weighted "
                       "smoothing iterations", cost_this_run_s=cost)
    with open(os.path.join(out, "clip.json"), "w") as f:
        json.dump(meta, f, indent=1)


def main():
    global WIDTH, HEIGHT
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=os.path.join(HERE, "clips"))
    ap.add_argument("--work", default="/tmp/rivulet_pathtraced")
    ap.add_argument("--only", nargs="*")
    ap.add_argument("--size", default=f"{WIDTH}x{HEIGHT}",
                    help="frame size WxH (the committed clips are 320x240)")
    ap.add_argument("--renderer", choices=["cycles", "rivulet"], default="cycles",
                    help="cycles: the path-traced clips (Blender); rivulet: the training "
                         "clips filmed by `rivulet render`")
    args = ap.parse_args()
    WIDTH, HEIGHT = (int(v) for v in args.size.lower().split("x"))
    os.makedirs(args.work, exist_ok=True)
    if args.renderer == "rivulet":
        for clip in OWN_CLIPS:
            if not args.only or clip["name"] in args.only:
                make_own_clip(clip, args.out, args.work)
        return
    for clip in CLIPS:
        if args.only and clip["name"] not in args.only:
            continue
        make_clip(clip, args.out, args.work)


if __name__ == "__main__":
    main()
