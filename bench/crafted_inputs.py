#!/usr/bin/env python3
"""Peak memory and the error on crafted hostile inputs: headers that claim huge counts, in
every format rivulet reads, and a scene of ~10^11 particles.

    python3 bench/crafted_inputs.py [--rivulet target/release/rivulet] [--json FILE]

Each case runs one rivulet command under /usr/bin/time and reports its exit status, peak
RSS (MiB) and the first line of its error. Goal: every case fails with a clear error naming
the file, under 100 MiB.
"""
import argparse, gzip, json, os, struct, subprocess, tempfile

def ply(d):
    p = os.path.join(d, "huge.ply")
    open(p, "wb").write(b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000000000\n"
                        b"property float x\nproperty float y\nproperty float z\nend_header\n" + b"\0" * 24)
    return p

def bgeo(d, gz, attributes=False):
    # Classic BGEO v5 header as partio reads it: magic, version, then eight counts (points,
    # primitives, point groups, primitive groups, point/vertex/primitive/detail attributes).
    counts = [1, 0, 0, 0, 2**31 - 1, 0, 0, 0] if attributes else [2**31 - 1, 0, 0, 0, 0, 0, 0, 0]
    head = b"Bgeo" + b"V" + struct.pack(">i", 5) + struct.pack(">8i", *counts)
    name = "huge_attrs.bgeo" if attributes else "huge.bgeo"
    p = os.path.join(d, name + ".gz" if gz else name)
    open(p, "wb").write(gzip.compress(head) if gz else head)
    return p

def vtk(d):
    p = os.path.join(d, "huge.vtk")
    open(p, "wb").write(b"# vtk DataFile Version 4.2\nparticles\nBINARY\nDATASET UNSTRUCTURED_GRID\n"
                        b"POINTS 1000000000000 float\n" + b"\0" * 12)
    return p

def vtu(d):
    p = os.path.join(d, "huge.vtu")
    open(p, "w").write('<?xml version="1.0"?>\n<VTKFile type="UnstructuredGrid" version="1.0" '
                       'byte_order="LittleEndian" header_type="UInt64"><UnstructuredGrid>'
                       '<Piece NumberOfPoints="1000000000000" NumberOfCells="0"><Points>'
                       '<DataArray type="Float32" NumberOfComponents="3" format="ascii">0 0 0'
                       '</DataArray></Points></Piece></UnstructuredGrid></VTKFile>\n')
    return p

def safetensors(d):
    header = json.dumps({"conv0_fluid.kernel": {"dtype": "F32", "shape": [2**40, 4],
                         "data_offsets": [0, 2**42 * 4]},
                         "__metadata__": {"rivulet": "{}"}}).encode()
    p = os.path.join(d, "huge.safetensors")
    open(p, "wb").write(struct.pack("<Q", len(header)) + header + b"\0" * 64)
    return p

def safetensors_len(d):
    p = os.path.join(d, "huge_header.safetensors")
    open(p, "wb").write(struct.pack("<Q", 2**63) + b"{}")
    return p

def msgpack(d):
    # A msgpack array claiming 2^32 − 1 frames, zstd-compressed by the zstd CLI when present,
    # else the raw bytes (refused as not zstd).
    raw = b"\xdd\xff\xff\xff\xff" + b"\x80"
    sub = os.path.join(d, "dlf")
    os.makedirs(os.path.join(sub, "valid"), exist_ok=True)
    p = os.path.join(sub, "valid", "sim_0000_00.msgpack.zst")
    try:
        import zstandard
        open(p, "wb").write(zstandard.ZstdCompressor().compress(raw))
    except ImportError:
        open(p + ".raw", "wb").write(raw)
        subprocess.run(["zstd", "-q", "-f", p + ".raw", "-o", p], check=False)
        if not os.path.exists(p):
            open(p, "wb").write(raw)
    return sub

def scene(d):
    p = os.path.join(d, "tiny_radius.toml")
    open(p, "w").write('duration = 1.0\n[solver]\nparticle_radius = 0.0001\n[container]\nshape = "box"\n'
                       'min = [0.0, 0.0, 0.0]\nmax = [1.0, 1.0, 1.0]\n[[fluid]]\nshape = "box"\n'
                       'size = [0.98, 0.98, 0.98]\nposition = [0.5, 0.5, 0.5]\n')
    return p

def absurd(d):
    p = os.path.join(d, "absurd.toml")
    open(p, "w").write('duration = 1e308\nfps = 1e9\n[container]\nshape = "box"\n'
                       'min = [0.0, 0.0, 0.0]\nmax = [1.0, 1.0, 1.0]\n[[fluid]]\nshape = "box"\n'
                       'size = [0.5, 0.5, 0.5]\nposition = [0.5, 0.5, 0.5]\n')
    return p

def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rivulet", default="target/release/rivulet")
    ap.add_argument("--json")
    a = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "out.ply")
        cases = [
            ("PLY, 10^12 vertices", [ply(d), out], "convert"),
            ("BGEO, 2^31 points", [bgeo(d, False), out], "convert"),
            ("BGEO.gz, 2^31 points", [bgeo(d, True), out], "convert"),
            ("BGEO, 2^31 point attributes", [bgeo(d, False, True), out], "convert"),
            ("VTK, 10^12 points", [vtk(d), out], "convert"),
            ("VTU, 10^12 points", [vtu(d), out], "convert"),
            ("model, 2^42-element tensor", ["--model", safetensors(d), "--scene", "cube_obstacles",
                                            "--frames", "1", "--out", os.path.join(d, "p1")], "predict"),
            ("model, 2^63-byte header", ["--model", safetensors_len(d), "--scene", "cube_obstacles",
                                         "--frames", "1", "--out", os.path.join(d, "p2")], "predict"),
            ("DLF msgpack, 2^32 frames", ["--data", msgpack(d), "--scenes", "1"], "eval"),
            ("scene, r = 0.1 mm in 1 m", [scene(d), "--out", os.path.join(d, "s1")], "simulate"),
            ("scene, duration 1e308 at 1e9 fps", [absurd(d), "--out", os.path.join(d, "s2")], "simulate"),
        ]
        for name, args, cmd in cases:
            r = subprocess.run(["/usr/bin/time", "-f", "RSS_KIB %M", a.rivulet, cmd] + args,
                               capture_output=True, text=True, timeout=600)
            rss = [l for l in r.stderr.splitlines() if l.startswith("RSS_KIB")]
            err = [l for l in r.stderr.splitlines() if l.startswith("error")]
            row = {"case": name, "command": cmd, "exit": r.returncode,
                   "peak_rss_mib": round(int(rss[-1].split()[1]) / 1024, 1) if rss else None,
                   "error": err[0][:200] if err else r.stderr.strip().splitlines()[-1][:200]}
            rows.append(row)
            print(f"| {name} | `rivulet {cmd}` | {row['exit']} | {row['peak_rss_mib']} | {row['error']} |")
    if a.json:
        json.dump(rows, open(a.json, "w"), indent=1)

if __name__ == "__main__":
    main()
