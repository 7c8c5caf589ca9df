#!/usr/bin/env python3
"""Averages the weights of model folders of one architecture (a "model soup").

    python3 scripts/average-checkpoints.py OUT MODEL_DIR MODEL_DIR [...]

Every MODEL_DIR holds config.json and model.safetensors of the same config (e.g. the
fold models of several `FOLD_SEED` draws, all fine-tuned from one checkpoint:
docs/benchmarks.md, "Real roads"). OUT gets the element-wise mean of every F32
tensor, the integer tensors (which must be equal in every member: the hydra subsets)
as they are, and the first member's config.json — one network, one forecast's cost,
where an ensemble folder runs every member. Refuses members whose configs, tensor
names, shapes or integer tensors differ; writes OUT/model.safetensors through a
temporary file, so a failed run leaves nothing half written. Standard library only.
"""
import argparse
import array
import json
import os
import shutil
import struct
import sys


def load(path):
    """The safetensors header and raw data of `path`."""
    with open(path, "rb") as f:
        raw = f.read()
    (length,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + length])
    return header, raw[8 + length :]


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out")
    parser.add_argument("members", nargs="+")
    args = parser.parse_args()
    if len(args.members) < 2:
        sys.exit("average-checkpoints: give at least two model folders")
    configs = []
    for member in args.members:
        try:
            with open(os.path.join(member, "config.json")) as f:
                configs.append(json.load(f))
        except (OSError, ValueError) as error:
            sys.exit(f"average-checkpoints: {member}/config.json: {error}")
    if any(config != configs[0] for config in configs[1:]):
        sys.exit("average-checkpoints: the members' config.json differ; only one architecture averages")
    loaded = []
    for member in args.members:
        path = os.path.join(member, "model.safetensors")
        try:
            loaded.append(load(path))
        except (OSError, ValueError, struct.error) as error:
            sys.exit(f"average-checkpoints: {path}: not a readable safetensors file ({error})")
    first, _ = loaded[0]
    names = sorted(name for name in first if name != "__metadata__")
    header, parts, offset = {}, [], 0
    for name in names:
        info = first[name]
        pieces = []
        for (member_header, data), member in zip(loaded, args.members):
            other = member_header.get(name)
            if other is None or other["shape"] != info["shape"] or other["dtype"] != info["dtype"]:
                sys.exit(f"average-checkpoints: {member}: tensor {name} is missing or differs in shape or type")
            begin, end = other["data_offsets"]
            pieces.append(data[begin:end])
        if info["dtype"] == "F32":
            sums = array.array("d", [0.0]) * (len(pieces[0]) // 4)
            for piece in pieces:
                values = array.array("f")
                values.frombytes(piece)
                if sys.byteorder != "little":
                    values.byteswap()
                for i, value in enumerate(values):
                    sums[i] += value
            mean = array.array("f", (total / len(pieces) for total in sums))
            if sys.byteorder != "little":
                mean.byteswap()
            blob = mean.tobytes()
        elif all(piece == pieces[0] for piece in pieces):
            blob = pieces[0]
        else:
            sys.exit(f"average-checkpoints: tensor {name} ({info['dtype']}) differs between members and cannot be averaged")
        header[name] = {"dtype": info["dtype"], "shape": info["shape"], "data_offsets": [offset, offset + len(blob)]}
        parts.append(blob)
        offset += len(blob)
    if "__metadata__" in first:
        header["__metadata__"] = first["__metadata__"]
    encoded = json.dumps(header, separators=(",", ":")).encode()
    encoded += b" " * ((8 - len(encoded) % 8) % 8)
    os.makedirs(args.out, exist_ok=True)
    target = os.path.join(args.out, "model.safetensors")
    with open(target + ".tmp", "wb") as f:
        f.write(struct.pack("<Q", len(encoded)))
        f.write(encoded)
        for blob in parts:
            f.write(blob)
    os.replace(target + ".tmp", target)
    shutil.copy(os.path.join(args.members[0], "config.json"), os.path.join(args.out, "config.json"))
    print(json.dumps({"out": args.out, "members": len(args.members), "tensors": len(names)}))


if __name__ == "__main__":
    main()
