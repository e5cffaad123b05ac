#!/usr/bin/env python3
"""Copies of an energy model that differ only in the Verlet skin of their solver.

The skin changes how often the solve's neighbour lists are rebuilt and the order in which
pairs are summed, not the physics (the lists stay exact), so the copies' rollouts differ
only by floating-point rounding. `rivulet compare` over them measures how far rounding alone
moves each metric: the floor below which a ratio in Table 3 means nothing.

    python3 bench/chaos_floor.py ENERGY_MODEL.safetensors OUT_DIR   (e.g. models/energy_long.safetensors)
    rivulet --threads 1 compare --models OUT_DIR/skin50.safetensors \
        OUT_DIR/skin20.safetensors OUT_DIR/skin10.safetensors --data data/default
"""
import os
import sys

from solver_variant import solver_config, write_variant


def main():
    src, out = sys.argv[1], sys.argv[2]
    r = solver_config(src)["particle_radius"]
    os.makedirs(out, exist_ok=True)
    for name, skin in [("skin50", 0.5 * r), ("skin20", 0.2 * r), ("skin10", 0.1 * r)]:
        write_variant(src, os.path.join(out, name + ".safetensors"), {"skin": round(skin, 6)})


if __name__ == "__main__":
    main()
