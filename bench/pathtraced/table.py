#!/usr/bin/env python3
"""Table 1 on the path-traced clips from `rivulet eval-recon --json` files, one per
segmentation method: python3 table.py colour.json structure.json"""
import json
import sys


def main():
    runs = [(p.split("/")[-1].rsplit(".", 1)[0], json.load(open(p))) for p in sys.argv[1:]]
    print("| clip | segmentation | mask IoU | row | CD (×1e-3 m²) | EMD mean (m) | ms/frame "
          "| flagged / empty | CD / depth-given CD |")
    print("|---|---|---|---|---|---|---|---|---|")
    clips = []
    for _, rows in runs:
        for r in rows:
            if r["shape"] not in clips:
                clips.append(r["shape"])
    for clip in clips:
        for name, rows in runs:
            mine = [r for r in rows if r["shape"] == clip]
            bound = next(r for r in mine if r["row"] == "depth-given")["chamfer_m2"]
            for r in mine:
                if r["row"] in ("+MLS", "lattice floor"):
                    continue
                emd = "—" if r.get("emd_m") is None else f"{r['emd_m']:.3f}"
                ratio = "" if r["row"] == "depth-given" else f"{r['chamfer_m2'] / bound:.2f}"
                print(f"| {clip} | {name} | {r['mask_iou']:.3f} | {r['row']} | "
                      f"{r['chamfer_m2'] * 1e3:.2f} | {emd} | {r['ms_per_frame']:.0f} | "
                      f"{r['flagged_frames']} / {r['empty_frames']} of {r['frames']} | {ratio} |")


if __name__ == "__main__":
    main()
