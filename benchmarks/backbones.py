"""Images per second of ``Backbone.extract`` against torchvision (eager and ``torch.compile``).

Run from the repository root::

    python benchmarks/backbones.py                                # mobilenet_v2, resnet18; batch 1, 32, 256
    python benchmarks/backbones.py --names resnet18 --batches 1 32 --json out.json
    python benchmarks/backbones.py --peers eager --batches 1 4     # CPU smoke run

Every method does the same work on the same device: uint8 frames ``[B, H, W, 3]``
(640x480 by default, already on the device) -> float -> bilinear antialiased resize
to 224x224 -> ImageNet normalisation -> the network up to the layers ivadjax reads
(MobileNetV2 ``features.3/6/13/17`` and the 1280-channel head; ResNet ``layer1..4``)
-> the descriptors (fixed projections to 128 channels, L2 normalisation, bilinear
resize to the 14x14 grid, concatenation; L2-normalised global pooling). Both sides
hold the same weights (ivadjax's random initialisation, copied into the torchvision
model) in float32. ``--check`` first compares the descriptors of the two.

Precision: ``--precision tf32`` (default) lets convolutions and matrix products use
TF32 tensor cores on both sides (PyTorch's default for cuDNN convolutions, JAX's
default on GPUs); ``--precision highest`` forces full float32 on both. On CPUs both
settings are the same. ``--dtype bfloat16`` runs ivadjax's opt-in bfloat16 network
(the torch peers stay float32; the row is labelled).

Columns: images/s of each method (median over repeated calls, each synchronised),
then the ratios ``ivadjax / eager`` and ``ivadjax / compile`` (above 1: ivadjax is
faster), the compile (first-call) seconds, and the device.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time

# Leave room for PyTorch on the same GPU (JAX pre-allocates 75 % of it by default).
os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.45")

try:
    import ivadjax  # noqa: F401
except ImportError:  # running from a checkout without installing
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from ivadjax.models import get_backbone  # noqa: E402
from ivadjax.models._backbone import _extract_fn  # noqa: E402
from ivadjax.models._layers import flatten_names, flax_to_torch  # noqa: E402

try:  # the peer; absent on some machines
    import torch
    import torch.nn.functional as TF
    import torchvision
except ImportError:  # pragma: no cover
    torch = None

NAMES = ("mobilenet_v2", "resnet18")


# ----------------------------------------------------------------------------- the torch peer


def _torch_state_dict(bb) -> dict:
    """ivadjax's network parameters as a torchvision state dict (torch layouts)."""
    flat = flatten_names(bb.params["net"])
    return {k: torch.from_numpy(np.array(flax_to_torch(k, np.asarray(v, np.float32)), copy=True))
            for k, v in flat.items()}


if torch is not None:

    class TorchFeatures(torch.nn.Module):
        """torchvision network + the same preprocessing and descriptors as ivadjax."""

        def __init__(self, name: str, bb):
            super().__init__()
            self.name = name
            if name == "mobilenet_v2":
                self.net = torchvision.models.mobilenet_v2(weights=None)
            elif name == "resnet18":
                self.net = torchvision.models.resnet18(weights=None)
            else:
                raise ValueError(f"no torchvision peer for {name!r}; use one of {list(NAMES)}")
            missing, unexpected = self.net.load_state_dict(_torch_state_dict(bb), strict=False)
            missing = [k for k in missing if not k.endswith("num_batches_tracked")]
            if missing or unexpected:
                raise ValueError(f"state dict mismatch: missing {missing}, unexpected {unexpected}")
            self.size = bb.input_size
            self.grid = tuple(bb.grid)
            self.register_buffer("mean", torch.tensor(bb.spec.mean, dtype=torch.float32).view(1, 3, 1, 1))
            self.register_buffer("std", torch.tensor(bb.spec.std, dtype=torch.float32).view(1, 3, 1, 1))
            for i, p in enumerate(bb.params["projection"]):
                self.register_buffer(f"proj{i}", torch.from_numpy(np.array(p, np.float32, copy=True)))
            self.num_stages = len(bb.params["projection"])

        def stages(self, x):
            """``(stage maps [B, C_i, h_i, w_i], pooled [B, G])`` at ivadjax's layers."""
            out = []
            if self.name == "mobilenet_v2":
                h = x
                for i, block in enumerate(self.net.features):
                    h = block(h)
                    if i in (3, 6, 13, 17):
                        out.append(h)
                return out, h.mean(dim=(2, 3))
            n = self.net
            h = n.maxpool(n.relu(n.bn1(n.conv1(x))))
            for layer in (n.layer1, n.layer2, n.layer3, n.layer4):
                h = layer(h)
                out.append(h)
            return out, h.mean(dim=(2, 3))

        def forward(self, images_uint8):
            """uint8 ``[B, H, W, 3]`` -> (patches ``[B, 512, h, w]``, global ``[B, G]``)."""
            x = images_uint8.permute(0, 3, 1, 2).float() / 255.0
            if tuple(x.shape[-2:]) != (self.size, self.size):
                x = TF.interpolate(x, size=(self.size, self.size), mode="bilinear",
                                   align_corners=False, antialias=True)
            x = (x - self.mean) / self.std
            maps, pooled = self.stages(x)
            outs = []
            for i, f in enumerate(maps):
                z = TF.normalize(torch.einsum("bchw,cd->bdhw", f, getattr(self, f"proj{i}")), dim=1)
                if tuple(z.shape[-2:]) != self.grid:
                    z = TF.normalize(TF.interpolate(z, size=self.grid, mode="bilinear",
                                                    align_corners=False, antialias=True), dim=1)
                outs.append(z)
            return torch.cat(outs, dim=1) / math.sqrt(self.num_stages), TF.normalize(pooled, dim=1)


# ----------------------------------------------------------------------------- timing


def _median_time(fn, sync, min_time: float, max_reps: int = 200) -> float:
    """Median seconds of ``fn()`` (synchronised) over at least 3 calls and ``min_time`` s."""
    times = []
    while len(times) < 3 or (sum(times) < min_time and len(times) < max_reps):
        t0 = time.perf_counter()
        sync(fn())
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _first_call(fn, sync) -> float:
    t0 = time.perf_counter()
    sync(fn())
    return time.perf_counter() - t0


def _jax_sync(out):
    jax.block_until_ready(out)


def _torch_sync_for(device):
    if device.type == "cuda":
        return lambda out: torch.cuda.synchronize()
    return lambda out: None


def _check(name, bb, peer, device, height, width) -> dict:
    """Max |ivadjax - torch| of both descriptors on two random frames (same weights)."""
    x = np.random.default_rng(1).integers(0, 256, (2, height, width, 3), dtype=np.uint8)
    p, g = bb.extract(x)
    with torch.inference_mode():
        tp, tg = peer(torch.from_numpy(x).to(device))
    tp = tp.permute(0, 2, 3, 1).cpu().numpy()
    return {"patches": float(np.abs(np.asarray(p) - tp).max()),
            "global": float(np.abs(np.asarray(g) - tg.cpu().numpy()).max())}


# ----------------------------------------------------------------------------- main


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--names", nargs="*", default=list(NAMES), choices=NAMES)
    ap.add_argument("--batches", nargs="*", type=int, default=[1, 32, 256])
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--peers", nargs="*", default=["eager", "compile"], choices=["eager", "compile"],
                    help="torchvision peers to time (none: ivadjax alone)")
    ap.add_argument("--precision", default="tf32", choices=["tf32", "highest"])
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"],
                    help="ivadjax's compute dtype (bfloat16 is an opt-in; peers stay float32)")
    ap.add_argument("--unfolded", action="store_true",
                    help="also time ivadjax without batch-norm folding (the parameters as loaded)")
    ap.add_argument("--check", action="store_true", help="compare ivadjax's and torch's descriptors first")
    ap.add_argument("--min-time", type=float, default=1.0, help="seconds of timed calls per cell")
    ap.add_argument("--budget-s", type=float, default=None,
                    help="skip the remaining cells once this many seconds have passed")
    ap.add_argument("--json", default=None, help="write the rows to this JSON file")
    args = ap.parse_args(argv)
    for b in args.batches:
        if b < 1:
            raise SystemExit(f"--batches must be positive, got {b}")
    t_start = time.perf_counter()

    if args.precision == "highest":
        jax.config.update("jax_default_matmul_precision", "highest")
    elif jax.default_backend() == "gpu":
        jax.config.update("jax_default_matmul_precision", "tensorfloat32")
    peers = list(args.peers) if torch is not None else []
    device = None
    if torch is not None:
        device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
        tf32 = args.precision == "tf32"
        torch.backends.cudnn.allow_tf32 = tf32
        torch.backends.cuda.matmul.allow_tf32 = tf32
        torch.backends.cudnn.benchmark = True  # best conv algorithm per shape, as a tuned deployment would
    jax_dev = jax.devices()[0]
    torch_dev = ("not installed" if torch is None else
                 torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu ({platform.processor() or 'cpu'})")
    header = (f"jax {jax.__version__} on {jax_dev.device_kind} ({jax.default_backend()}); "
              + (f"torch {torch.__version__}, torchvision {torchvision.__version__} on {torch_dev}"
                 if torch is not None else "torch not installed: ivadjax alone")
              + f"; {os.cpu_count()} CPU cores; python {platform.python_version()}")
    print(header)
    print(f"precision {args.precision} (float32 storage), ivadjax dtype {args.dtype}; input uint8 "
          f"{args.height}x{args.width} on the device -> 224x224 -> descriptors", flush=True)
    if torch is None and args.peers:
        print("note: torch/torchvision are not importable; the peer columns are empty")

    rows, checks = [], {}
    rng = np.random.default_rng(0)
    over = False
    for name in args.names:
        bb = get_backbone(name, compute_dtype=args.dtype)  # random weights: the speed is the same
        peer = peer_c = None
        if peers:
            peer = TorchFeatures(name, bb).to(device).eval()
            if "compile" in peers:
                peer_c = torch.compile(peer, dynamic=False)
            if args.check:
                checks[name] = _check(name, bb, peer, device, args.height, args.width)
                print(f"check {name}: max |ivadjax - torch| patches {checks[name]['patches']:.1e}, "
                      f"global {checks[name]['global']:.1e} (same weights; TF32 allowed: "
                      f"{args.precision == 'tf32'})", flush=True)
        sync_t = _torch_sync_for(device) if peers else None
        for b in args.batches:
            x = rng.integers(0, 256, (b, args.height, args.width, 3), dtype=np.uint8)
            row = {"backbone": name, "batch": b}
            cells = [("ivadjax", None)]
            if args.unfolded:
                cells.append(("ivadjax_unfolded", None))
            cells += [(p, None) for p in peers]
            for method, _ in cells:
                if args.budget_s is not None and time.perf_counter() - t_start > args.budget_s:
                    over = True
                    break
                if method.startswith("ivadjax"):
                    xd = jax.device_put(x)
                    if method == "ivadjax":
                        fn = lambda: bb.extract(xd)  # noqa: E731
                    else:
                        raw = _extract_fn(bb.name, bb.input_size, bb.module_kwargs, bb.compute_dtype)
                        params = bb.params if args.dtype == "float32" else jax.tree_util.tree_map(
                            lambda a: a.astype(jnp.dtype(args.dtype)), bb.params)
                        fn = lambda: raw(params, xd)  # noqa: E731
                    sync = _jax_sync
                else:
                    tx = torch.from_numpy(x).to(device)
                    model = peer if method == "eager" else peer_c

                    def fn(model=model, tx=tx):
                        with torch.inference_mode():
                            return model(tx)

                    sync = sync_t
                try:
                    first = _first_call(fn, sync)
                    sync(fn())  # a second warm-up call (autotuning, lazy allocations)
                    t = _median_time(fn, sync, args.min_time)
                except Exception as err:  # a peer that cannot run here (no compiler, out of memory)
                    print(f"  {name} B={b} {method}: failed ({type(err).__name__}: {str(err).splitlines()[0][:120]})")
                    continue
                row[method] = {"images_per_s": b / t, "ms_per_call": 1e3 * t, "first_call_s": first}
                print(f"  {name:<13} B={b:<4} {method:<17} {b / t:>10,.1f} images/s  {1e3 * t:9.2f} ms/call"
                      f"  (first call {first:.1f} s)", flush=True)
                if method.startswith("ivadjax"):
                    del xd
            rows.append(row)
            if over:
                break
        if over:
            print(f"note: --budget-s {args.budget_s} reached; the remaining cells were skipped")
            break

    # ------------------------------------------------------------------ table
    print()
    print(f"device: jax {jax_dev.device_kind}, torch {torch_dev}; precision {args.precision}; ivadjax {args.dtype}")
    head = (f"{'backbone':<13} {'B':>4} {'ivadjax img/s':>14}"
            + (f" {'unfolded':>10}" if args.unfolded else "")
            + "".join(f" {p + ' img/s':>14}" for p in peers)
            + "".join(f" {'/ ' + p:>9}" for p in peers) + f" {'compile s (ivadjax' + ''.join(', ' + p for p in peers) + ')':>30}")
    print(head)
    print("-" * len(head))
    for r in rows:
        def ips(m):
            return r[m]["images_per_s"] if m in r else float("nan")
        line = f"{r['backbone']:<13} {r['batch']:>4} {ips('ivadjax'):>14,.1f}"
        if args.unfolded:
            line += f" {ips('ivadjax_unfolded'):>10,.1f}"
        line += "".join(f" {ips(p):>14,.1f}" for p in peers)
        ratios = {}
        for p in peers:
            ratios[p] = ips("ivadjax") / ips(p) if p in r and "ivadjax" in r else float("nan")
            line += f" {ratios[p]:>8.2f}x"
        r["ratio_ivadjax_over"] = ratios
        line += "   " + ", ".join(f"{r[m]['first_call_s']:.1f}" if m in r else "-" for m in ["ivadjax"] + peers)
        print(line)
    print("(ratio = ivadjax images/s / peer images/s: above 1 ivadjax is faster; targets: > 1 against eager, "
          ">= 1/1.2 = 0.83 against compile)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"header": header, "jax_device": jax_dev.device_kind, "torch_device": torch_dev,
                       "precision": args.precision, "dtype": args.dtype, "height": args.height,
                       "width": args.width, "checks": checks, "rows": rows}, f, indent=1)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
