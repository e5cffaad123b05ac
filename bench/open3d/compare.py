"""Interleaves `rivulet bench cconv` and the Open3D script, and writes medians and ratios.

    python3 bench/open3d/compare.py --python venv/bin/python --repeats 3
"""
import argparse
import json
import statistics
import subprocess
import tempfile
from pathlib import Path

# (rivulet's key, Open3D's key, row). The bf16 row is rivulet's training product (bf16
# inputs, f32 sums) against Open3D's f32 layer, the precision DeepLagrangianFluids trains in.
KEYS = [
    ("layer_96_64_forward_ms", "layer_96_64_forward_ms", "96→64 layer forward (10k points)"),
    ("layer_96_64_forward_backward_ms", "layer_96_64_forward_backward_ms",
     "96→64 layer forward + backward"),
    ("layer_96_64_forward_backward_bf16_ms", "layer_96_64_forward_backward_ms",
     "96→64 layer forward + backward, rivulet with bf16 products (training's default)"),
    ("layer_4_32_forward_ms", "layer_4_32_forward_ms", "4→32 layer forward"),
    ("network_forward_ms", "network_forward_ms", "network forward, 10k fluid + ~10k box, with searches"),
]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--python", default="python3", help="interpreter with torch and open3d")
    ap.add_argument("--rivulet", default="target/release/rivulet")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="bench/results_cconv.md")
    args = ap.parse_args()
    here = Path(__file__).parent
    runs = {"rivulet": [], "open3d": []}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats):
            r = Path(tmp) / f"r{i}.json"
            o = Path(tmp) / f"o{i}.json"
            subprocess.run([args.rivulet, "bench", "cconv", "--repeats", "5", "--json", str(r)], check=True)
            subprocess.run([args.python, str(here / "cconv_open3d.py"), "--repeats", "5", "--json", str(o)], check=True)
            runs["rivulet"].append(json.loads(r.read_text()))
            runs["open3d"].append(json.loads(o.read_text()))
    lines = [
        "# rivulet's ContinuousConv against Open3D 0.20 CPU",
        "",
        f"`python3 bench/open3d/compare.py --repeats {args.repeats}`: the two benchmarks alternate, "
        "each reporting medians of 5 timed runs; below, the median over the alternations. 2 cores.",
        "",
        "| measurement | rivulet ms | Open3D ms | rivulet / Open3D | per-run ratios |",
        "|---|---|---|---|---|",
    ]
    for key, o3d_key, name in KEYS:
        a = [x[key] for x in runs["rivulet"]]
        b = [x[o3d_key] for x in runs["open3d"]]
        ratios = " / ".join(f"{x / y:.2f}" for x, y in zip(a, b))
        lines.append(f"| {name} | {statistics.median(a):.1f} | {statistics.median(b):.1f} | "
                     f"**{statistics.median(a) / statistics.median(b):.2f}** | {ratios} |")
    lines.append("")
    lines.append(f"Mean neighbours: rivulet {runs['rivulet'][0]['mean_neighbors']:.1f}, "
                 f"Open3D {runs['open3d'][0]['mean_neighbors']:.1f}. Neighbour search of the 10k cloud: "
                 f"rivulet {statistics.median(x['pair_search_ms'] for x in runs['rivulet']):.1f} ms "
                 f"(search and filter taps), Open3D {statistics.median(x['fixed_radius_search_ms'] for x in runs['open3d']):.1f} ms.")
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
