"""The Open3D side of `rivulet bench cconv`: the same problem sizes with Open3D's CPU
ContinuousConv (open3d-cpu 0.20 + torch 2.13), as DeepLagrangianFluids uses it.

    python3 -m venv venv && venv/bin/pip install torch==2.13.0 open3d-cpu==0.20.0 libusb-package numpy
    venv/bin/python bench/open3d/cconv_open3d.py --repeats 5 --json o3d.json

Layers are timed with the neighbour lists given (as rivulet's figures, which build the pairs
once per step and share them between layers); the search alone is timed too. The network
is DLF's default_torch.py architecture (conv0_fluid / conv0_obstacle / dense0, then
96->64->64->3 with the residual), forward only, including its neighbour searches.
"""
import argparse
import json
import statistics
import time

try:
    import libusb_package  # noqa: F401  (provides libusb-1.0.so.0 for Open3D)
except ImportError:
    pass
import numpy as np
import open3d.ml.torch as ml3d
import torch

R = 4.5 * 0.025  # conv radius; the filter extent is 2R


def window_poly6(r_sqr):
    return torch.clamp((1 - r_sqr) ** 3, 0, 1)


def conv(cin, cout):
    return ml3d.layers.ContinuousConv(
        in_channels=cin,
        filters=cout,
        kernel_size=[4, 4, 4],
        activation=None,
        align_corners=True,
        interpolation="linear",
        coordinate_mapping="ball_to_cube_volume_preserving",
        normalize=False,
        window_function=window_poly6,
        radius_search_ignore_query_points=True,
    )


def timed(repeats, f):
    f()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        f()
        ts.append((time.perf_counter() - t) * 1e3)
    return statistics.median(ts)


def random_cloud(n, neighbors, seed):
    # As rivulet's bench::random_cloud: a uniform cube sized for `neighbors` per ball.
    ball = 4.0 / 3.0 * np.pi * R**3
    side = (n * ball / neighbors) ** (1 / 3)
    return np.random.default_rng(seed).uniform(0, side, (n, 3)).astype(np.float32)


def box_scene(nx=25, ny=16, nz=25, r=0.025, boundary=9913, seed=0):
    s = 2 * r
    fluid = np.array(
        [[0.03 + (i + 0.5) * s, 0.03 + (j + 0.5) * s, 0.03 + (k + 0.5) * s]
         for i in range(nx) for j in range(ny) for k in range(nz)],
        dtype=np.float32,
    )
    size = np.array([nx * s + 0.06, 1.3, nz * s + 0.06], dtype=np.float32)
    rng = np.random.default_rng(seed)
    areas = np.array([size[1] * size[2]] * 2 + [size[0] * size[2]] * 2 + [size[0] * size[1]] * 2)
    face = rng.choice(6, boundary, p=areas / areas.sum())
    pts = rng.uniform(0, 1, (boundary, 3)).astype(np.float32) * size
    normals = np.zeros((boundary, 3), dtype=np.float32)
    for f in range(6):
        axis, high = f // 2, f % 2
        sel = face == f
        pts[sel, axis] = size[axis] if high else 0.0
        normals[sel, axis] = -1.0 if high else 1.0
    return fluid, pts, normals


class DlfNet(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.conv0_fluid = conv(4, 32)
        self.conv0_obstacle = ml3d.layers.ContinuousConv(
            in_channels=3, filters=32, kernel_size=[4, 4, 4], activation=None,
            align_corners=True, interpolation="linear",
            coordinate_mapping="ball_to_cube_volume_preserving", normalize=False,
            window_function=window_poly6, radius_search_ignore_query_points=False)
        self.dense0 = torch.nn.Linear(4, 32)
        self.convs = torch.nn.ModuleList([conv(96, 64), conv(64, 64), conv(64, 3)])
        self.denses = torch.nn.ModuleList([torch.nn.Linear(96, 64), torch.nn.Linear(64, 64), torch.nn.Linear(64, 3)])

    def forward(self, pos, vel, box, box_normals):
        dt = 1 / 50
        g = torch.tensor([0, -9.81, 0])
        vel2 = vel + dt * g
        pos2 = pos + dt * (vel2 + vel) / 2
        extent = torch.tensor(2 * R)
        feats = torch.cat([torch.ones_like(pos2[:, :1]), vel2], dim=-1)
        h = torch.cat([
            self.conv0_obstacle(box_normals, box, pos2, extent),
            self.conv0_fluid(feats, pos2, pos2, extent),
            self.dense0(feats),
        ], dim=-1)
        for c, d in zip(self.convs, self.denses):
            a = torch.relu(h)
            out = c(a, pos2, pos2, extent) + d(a)
            if out.shape[-1] == h.shape[-1]:
                out = out + h
            h = out
        return pos2 + h / 128


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json")
    args = ap.parse_args()
    torch.set_num_threads(2)
    torch.manual_seed(0)
    n = 10000
    pts = torch.from_numpy(random_cloud(n, 45.0, 1))
    search = ml3d.layers.FixedRadiusSearch(ignore_query_point=True)
    nb = search(pts, pts, R)
    mean_neighbors = float(nb.neighbors_index.shape[0]) / n
    search_ms = timed(args.repeats, lambda: search(pts, pts, R))

    def layer_ms(cin, cout, backward):
        layer = conv(cin, cout)
        feats = torch.rand(n, cin, requires_grad=backward)
        extent = torch.tensor(2 * R)
        kw = dict(user_neighbors_index=nb.neighbors_index, user_neighbors_row_splits=nb.neighbors_row_splits)

        def f():
            out = layer(feats, pts, pts, extent, **kw)
            if backward:
                out.backward(torch.ones_like(out))
        if backward:
            return timed(args.repeats, f)
        with torch.no_grad():
            return timed(args.repeats, f)

    fwd = layer_ms(96, 64, False)
    fwd_bwd = layer_ms(96, 64, True)
    fwd4 = layer_ms(4, 32, False)
    fluid, box, normals = box_scene()
    net = DlfNet()
    pos, vel = torch.from_numpy(fluid), torch.zeros(len(fluid), 3)
    box_t, nrm_t = torch.from_numpy(box), torch.from_numpy(normals)
    with torch.no_grad():
        net_ms = timed(args.repeats, lambda: net(pos, vel, box_t, nrm_t))
    r = dict(
        layer_96_64_forward_ms=fwd,
        layer_96_64_forward_backward_ms=fwd_bwd,
        layer_4_32_forward_ms=fwd4,
        network_forward_ms=net_ms,
        fixed_radius_search_ms=search_ms,
        mean_neighbors=mean_neighbors,
        points=n,
        network_fluid_particles=len(fluid),
        network_boundary_particles=len(box),
        repeats=args.repeats,
    )
    print(json.dumps(r, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(r, f, indent=1)


if __name__ == "__main__":
    main()
