#!/usr/bin/env python3
"""Surge front x_f(t) of a rivulet dam-break run: max x and 99th percentile of x of the fluid
particles, read from the binary little-endian PLY frames `fluid_NNNNN.ply` that
`rivulet simulate` writes. Usage: front.py RUN_DIR FPS [T ...] (default T = 0.25 0.5 0.75)."""
import json, sys
import numpy as np


def read_ply(path):
    with open(path, "rb") as f:
        props, n = [], 0
        assert f.readline().strip() == b"ply"
        fmt = f.readline().split()[1]
        assert fmt == b"binary_little_endian", fmt
        while True:
            line = f.readline().strip()
            if line.startswith(b"element vertex"):
                n = int(line.split()[2])
            elif line.startswith(b"property"):
                props.append(line.split()[2].decode())
            elif line == b"end_header":
                break
        data = np.frombuffer(f.read(n * 4 * len(props)), dtype="<f4").reshape(n, len(props))
    return {p: data[:, i] for i, p in enumerate(props)}


def main():
    run, fps = sys.argv[1], float(sys.argv[2])
    times = [float(t) for t in sys.argv[3:]] or [0.25, 0.5, 0.75]
    out = {}
    for t in times:
        k = round(t * fps)
        x = read_ply(f"{run}/fluid_{k:05d}.ply")["x"]
        out[f"front_x_{t:g}"] = float(x.max())
        out[f"front_p99_x_{t:g}"] = float(np.percentile(x, 99))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
