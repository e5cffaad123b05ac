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
refused there, naming the field). `write_variant` is the same for other scripts
(`bench/chaos_floor.py`).
"""
import json
import struct
import sys


def write_variant(src, dst, changes, said=None):
    """Writes `src` to `dst` with the solver fields of the dict `changes` set; `said` (the
    FIELD=VALUE texts as given, by default made from `changes`) goes into the note."""
    data = open(src, "rb").read()
    n = struct.unpack("<Q", data[:8])[0]
    header = json.loads(data[8 : 8 + n])
    body = data[8 + n :]
    meta = json.loads(header["__metadata__"]["rivulet"])
    if "solver" not in meta:
        sys.exit(f"{src}: not an energy model (no solver configuration)")
    meta["solver"].update(changes)
    # The notes say what changed after training, so the file explains itself.
    notes = meta.setdefault("notes", {})
    done = notes.get("solver_changed_after_training")
    said = said or [f"{k}={json.dumps(v)}" for k, v in changes.items()]
    said = [f"{c} (bench/solver_variant.py)" for c in said]
    notes["solver_changed_after_training"] = "; ".join(([done] if done else []) + said)
    header["__metadata__"] = dict(header["__metadata__"], rivulet=json.dumps(meta))
    hb = json.dumps(header).encode()
    # safetensors keeps the tensor data 8-byte aligned after the header.
    hb += b" " * ((8 - len(hb) % 8) % 8)
    with open(dst, "wb") as f:
        f.write(struct.pack("<Q", len(hb)) + hb + body)


def solver_config(path):
    """The solver entry of a model file (for scripts that derive values from it)."""
    data = open(path, "rb").read()
    n = struct.unpack("<Q", data[:8])[0]
    return json.loads(json.loads(data[8 : 8 + n])["__metadata__"]["rivulet"])["solver"]


def main():
    if len(sys.argv) < 4:
        sys.exit(__doc__)
    src, dst = sys.argv[1], sys.argv[2]
    changes = {}
    for change in sys.argv[3:]:
        field, sep, value = change.partition("=")
        if not sep:
            sys.exit(f"{change}: expected FIELD=VALUE")
        try:
            changes[field] = json.loads(value)
        except json.JSONDecodeError:
            changes[field] = value
    write_variant(src, dst, changes, said=sys.argv[3:])


if __name__ == "__main__":
    main()
