#!/usr/bin/env python3
"""Writes the OBJ meshes of the held-out scenes in this folder (no dependencies):

- blob.obj: a lumpy, star-shaped closed surface (a sphere of radius 0.35 m deformed by a few
  low-order harmonics), a fluid shape unlike rivulet's six primitives;
- round_tank.obj: a closed cylinder (radius 1.1 m, height 1.6 m, axis y, floor at y = 0),
  a container that is not a box (rivulet flips its outward normals to face the fluid).

Rerun with `python3 bench/unseen/make_meshes.py`; the output is deterministic.
"""
import math, os

here = os.path.dirname(os.path.abspath(__file__))

def write_obj(path, verts, faces):
    with open(path, "w") as f:
        f.write("# written by make_meshes.py\n")
        for v in verts:
            f.write("v %.6f %.6f %.6f\n" % v)
        for a, b, c in faces:
            f.write("f %d %d %d\n" % (a + 1, b + 1, c + 1))

def blob(n_theta=24, n_phi=48, radius=0.35):
    def r(t, p):
        return radius * (1 + 0.18 * math.sin(3 * p) * math.sin(t) ** 2
                         + 0.12 * math.cos(2 * t) + 0.08 * math.sin(2 * p + 1) * math.sin(t))
    verts = [(0.0, r(0, 0), 0.0)]
    for i in range(1, n_theta):
        t = math.pi * i / n_theta
        for j in range(n_phi):
            p = 2 * math.pi * j / n_phi
            rr = r(t, p)
            verts.append((rr * math.sin(t) * math.cos(p), rr * math.cos(t), rr * math.sin(t) * math.sin(p)))
    verts.append((0.0, -r(math.pi, 0), 0.0))
    faces = []
    ring = lambda i, j: 1 + (i - 1) * n_phi + (j % n_phi)
    for j in range(n_phi):  # outward: counter-clockwise seen from outside
        faces.append((0, ring(1, j + 1), ring(1, j)))
    for i in range(1, n_theta - 1):
        for j in range(n_phi):
            a, b, c, d = ring(i, j), ring(i, j + 1), ring(i + 1, j), ring(i + 1, j + 1)
            faces += [(a, b, d), (a, d, c)]
    last = len(verts) - 1
    for j in range(n_phi):
        faces.append((last, ring(n_theta - 1, j), ring(n_theta - 1, j + 1)))
    return verts, faces

def cylinder(radius=1.1, height=1.6, n=64, centre=(1.1, 0.0, 1.1)):
    cx, y0, cz = centre
    verts = [(cx, y0, cz), (cx, y0 + height, cz)]
    for k in range(n):
        a = 2 * math.pi * k / n
        verts.append((cx + radius * math.cos(a), y0, cz + radius * math.sin(a)))
        verts.append((cx + radius * math.cos(a), y0 + height, cz + radius * math.sin(a)))
    faces = []
    for k in range(n):
        b0, t0 = 2 + 2 * k, 3 + 2 * k
        b1, t1 = 2 + 2 * ((k + 1) % n), 3 + 2 * ((k + 1) % n)
        faces += [(0, b0, b1), (1, t1, t0), (b0, t0, t1), (b0, t1, b1)]
    return verts, faces

write_obj(os.path.join(here, "blob.obj"), *blob())
write_obj(os.path.join(here, "round_tank.obj"), *cylinder())
