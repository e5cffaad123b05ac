#!/usr/bin/env python3
"""A copy of an energy model with some fields of its solver configuration changed.

The network's weights are copied byte for byte; only the `solver` entry of the metadata
changes (and a note, `solver_changed_after_training`, records it), so `rivulet compare`
over the original and the copy measures that knob alone.

    python3 bench/solver_variant.py MODEL.safetensors OUT.safetensors FIELD=VALUE ...
    e.g. python3 bench/solver_variant.py models/energy_long.safetensors tau.safetensors \
        c_threshold_per_particle=1e-6

VALUE is read as JSON (numbers, true/false, "strings" in quotes), else kept as a string.
rivulet validates the result when it loads it (an unknown field or a value out of range is
refused there, naming the field).
"""
import json
import struct
import sys


def main():
    if len(sys.argv) < 4:
        sys.exit(__doc__)
    src, dst, changes = sys.argv[1], sys.argv[2], sys.argv[3:]
    data = open(src, "rb").read()
    n = struct.unpack("<Q", data[:8])[0]
    header = json.loads(data[8 : 8 + n])
    body = data[8 + n :]
    meta = json.loads(header["__metadata__"]["rivulet"])
    if "solver" not in meta:
        sys.exit(f"{src}: not an energy model (no solver configuration)")
    for change in changes:
        field, sep, value = change.partition("=")
        if not sep:
            sys.exit(f"{change}: expected FIELD=VALUE")
        try:
            meta["solver"][field] = json.loads(value)
        except json.JSONDecodeError:
            meta["solver"][field] = value
    # The notes say what changed after training, so the file explains itself.
    notes = meta.setdefault("notes", {})
    done = notes.get("solver_changed_after_training")
    notes["solver_changed_after_training"] = "; ".join(
        ([done] if done else []) + [f"{c} (bench/solver_variant.py)" for c in changes]
    )
    header["__metadata__"] = dict(header["__metadata__"], rivulet=json.dumps(meta))
    hb = json.dumps(header).encode()
    hb += b" " * ((8 - len(hb) % 8) % 8)
    with open(dst, "wb") as f:
        f.write(struct.pack("<Q", len(hb)) + hb + body)


if __name__ == "__main__":
    main()
