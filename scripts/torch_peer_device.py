"""The PyTorch peer (shared/peers/torch_prophnet.py) on a CUDA device, for the device check.

The peer itself is CPU-only (it builds masks with torch.zeros on the CPU and times
without synchronising); this wrapper imports it unchanged, moves its model and inputs
to the device, makes new tensors default to the device, and times with
torch.cuda.synchronize(). Same shapes and flags as the peer:

  python3 scripts/torch_peer_device.py --peer PATH/torch_prophnet.py [--device cuda]
          [--agents 64] [--neighbors 32] [--polylines 128] [--runs 50] [--dtype f32|bf16]
          [--train --batch 32]

Prints one JSON line (median_ms / samples_per_s, peak_memory_bytes from
torch.cuda.max_memory_allocated).
"""
import argparse, importlib.util, json, statistics, time

import torch


def load_peer(path):
    spec = importlib.util.spec_from_file_location("torch_prophnet", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--peer", required=True)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--agents", type=int, default=64)
    ap.add_argument("--neighbors", type=int, default=32)
    ap.add_argument("--polylines", type=int, default=128)
    ap.add_argument("--segments", type=int, default=10)
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--dim", type=int, default=256)
    ap.add_argument("--dtype", default="f32", choices=["f32", "bf16", "f16"])
    ap.add_argument("--train", action="store_true")
    ap.add_argument("--batch", type=int, default=32)
    a = ap.parse_args()
    peer = load_peer(a.peer)
    device = torch.device(a.device)
    dtype = {"f32": torch.float32, "bf16": torch.bfloat16, "f16": torch.float16}[a.dtype]
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)

    model = peer.ProphNet(P=a.segments, D=a.dim)  # built on the CPU: its seeded subsets
    params = sum(p.numel() for p in model.parameters())
    model = model.to(device)
    n = a.batch if a.train else a.agents
    x = peer.inputs(n, a.neighbors, a.polylines, P=a.segments)
    x = tuple(t.to(device) for t in x)
    torch.set_default_device(device)  # the peer's torch.zeros / torch.tensor calls
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()

    if a.train:
        model.train()
        gt = (torch.randn(n, model.H, 2, generator=torch.Generator().manual_seed(1)) * 10).to(device)
        opt = torch.optim.Adam(model.parameters(), lr=1e-4)

        def step():
            opt.zero_grad(set_to_none=True)
            loss = peer.train_loss(model, x, gt)
            loss.backward()
            opt.step()

        for _ in range(3):
            step()
        sync()
        ts = []
        for _ in range(a.runs):
            t = time.perf_counter(); step(); sync(); ts.append((time.perf_counter() - t) * 1e3)
        med = statistics.median(ts)
        res = dict(peer="pytorch-eager-train", device=str(device), name=torch.cuda.get_device_name() if device.type == "cuda" else "cpu",
                   torch=torch.__version__, batch=n, median_ms=med, min_ms=min(ts),
                   samples_per_s=n * 1e3 / med, params=params)
    else:
        model = model.eval().to(dtype)
        x = tuple(t.to(dtype) if t.is_floating_point() else t for t in x)
        with torch.inference_mode():
            for _ in range(3):
                model(*x)
            sync()
            ts = []
            for _ in range(a.runs):
                t = time.perf_counter(); model(*x); sync(); ts.append((time.perf_counter() - t) * 1e3)
        res = dict(peer="pytorch-eager", device=str(device), dtype=a.dtype, torch=torch.__version__, agents=n,
                   median_ms=statistics.median(ts), min_ms=min(ts), params=params)
    if device.type == "cuda":
        res["peak_memory_bytes"] = torch.cuda.max_memory_allocated()
    print(json.dumps(res))


if __name__ == "__main__":
    main()
