"""DiffDRR's renderers on drr bench's throughput scene, for the README's comparison: drr's body
phantom (phantom::body: the thorax in a 500 x 500 x 400 mm field, drr.Volume.phantom with that
extent, HU -> 1/mm as drr's HuToMu), drr's cone beam sweep (SAD 1000, SID 1500, 512^2 over
600 mm, gantry angles evenly over 360 degrees) turned into DiffDRR cameras (peer_env.py);
median ms per view after warm-up, no gradients. Not a test: run it on a CUDA machine beside
`drr bench --only throughput --devices gpu --sizes ...`.

    python3 tests/peers/diffdrr_bench.py [512x512x512 1024x1024x1024] [--pixels 512]
        [--views 36] [--device auto|cuda|cpu] [--json out.json]

Both of DiffDRR's renderers run: Siddon (its exact mode: every voxel a ray crosses, weighted by
the chord) and Trilinear with as many points per ray as keep the step at or under the
smallest spacing on every ray (drr's trilinear step 1), spread over the sweep's common alpha
interval as DiffDRR does. Times are CUDA events on a CUDA device, else the wall clock.
Needs torch, drr (the phantom and the views), diffdrr, fastcore, einops."""
import argparse
import json
import math
import sys
import time
import types

import peer_env  # noqa: F401 (the import path)
from peer_env import device_name, diffdrr_camera, hu_to_mu, pick_device, stub_unused, world_from_index

import numpy as np

BUDGET_S = 20.0  # per renderer and size: views beyond it are dropped (said so)


def points_for_unit_step(d, pose, spacing):
    import torch
    from diffdrr.pose import RigidTransform
    from diffdrr.renderers import _get_alpha_minmax

    n = 2
    for i in range(len(pose)):
        source, target = d.detector(RigidTransform(pose[i:i + 1]), None)
        length_mm = (target - source).norm(dim=-1).max().item()
        s, t = d.affine_inverse(source), d.affine_inverse(target)
        lo, hi = _get_alpha_minmax(s, t, torch.tensor(d.density.shape).to(s), 0.5, 1e-8)
        n = max(n, math.ceil((hi.max() - lo.min()).item() * length_mm / min(spacing)) + 1)
    return n


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sizes", nargs="*", default=["512x512x512", "1024x1024x1024"])
    ap.add_argument("--pixels", type=int, default=512)
    ap.add_argument("--views", type=int, default=36)
    ap.add_argument("--device", default="auto", choices=["auto", "cuda", "cpu"])
    ap.add_argument("--json")
    args = ap.parse_args()
    stubbed = stub_unused()
    import torch
    import drr
    from diffdrr.drr import DRR
    from diffdrr.pose import RigidTransform

    dev = pick_device(args.device)
    print(f"device {device_name(dev)}, torch {torch.__version__}; stand-ins for {stubbed or 'nothing'}", flush=True)
    views = drr.ConeBeam(dim=(args.pixels, args.pixels)).sweep(args.views)
    rows = []
    for size in args.sizes:
        dims = tuple(int(v) for v in size.split("x"))
        t = time.perf_counter()
        v = drr.Volume.phantom(dims, extent_mm=(500.0, 500.0, 400.0))
        mu = hu_to_mu(v.to_numpy())
        sp, origin = tuple(v.spacing_mm), tuple(v.origin_mm)
        ns = types.SimpleNamespace
        sub = ns(density=ns(data=torch.from_numpy(mu).permute(2, 1, 0)),
                 volume=ns(affine=torch.from_numpy(world_from_index(sp, origin)).float()),
                 mask=None, reorient=torch.eye(4)[None])
        setup = time.perf_counter() - t
        cams = [diffdrr_camera(view.geometry) for view in views]
        kw = cams[0][1]
        pose = torch.from_numpy(np.stack([c for c, _ in cams])).float().to(dev)
        for renderer in ("siddon", "trilinear"):
            patch = args.pixels if mu.size <= 2 ** 27 else 128  # bounds the per-ray tensors
            try:
                d = DRR(sub, sdd=kw["sdd"], height=kw["height"], width=kw["width"], delx=kw["delx"],
                        dely=kw["dely"], x0=kw["x0"], y0=kw["y0"], reverse_x_axis=kw["reverse_x_axis"],
                        renderer=renderer, patch_size=patch).to(dev)
                rkw = {"n_points": points_for_unit_step(d, pose, sp)} if renderer == "trilinear" else {}
                ms, means = [], []
                with torch.no_grad():
                    for _ in range(2):
                        d(RigidTransform(pose[:1]), **rkw)
                    start = time.perf_counter()
                    for a in range(len(pose)):
                        if dev == "cuda":
                            e0, e1 = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
                            e0.record()
                            img = d(RigidTransform(pose[a:a + 1]), **rkw)
                            e1.record()
                            torch.cuda.synchronize()
                            ms.append(e0.elapsed_time(e1))
                        else:
                            t0 = time.perf_counter()
                            img = d(RigidTransform(pose[a:a + 1]), **rkw)
                            ms.append((time.perf_counter() - t0) * 1e3)
                        means.append(img.float().mean().item())
                        if time.perf_counter() - start > BUDGET_S:
                            break
            except Exception as e:  # noqa: BLE001 (out of memory and the like: reported, go on)
                print(f"{size} {renderer}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}", flush=True)
                if dev == "cuda":
                    torch.cuda.empty_cache()
                continue
            ms.sort()
            med = ms[len(ms) // 2]
            extra = f", n_points {rkw['n_points']}" if rkw else ""
            print(f"{size} {renderer} (patch {patch}{extra}): median {med:.2f} ms/view ({1000 / med:.2f} fps), "
                  f"min {ms[0]:.2f}, max {ms[-1]:.2f}, {len(ms)} of {len(pose)} views; "
                  f"mean line integral {sum(means) / len(means):.3f}; setup {setup:.1f} s", flush=True)
            rows.append(dict(volume=list(dims), renderer=renderer, patch=patch, n_points=rkw.get("n_points"),
                             median_ms=med, min_ms=ms[0], max_ms=ms[-1], views=len(ms),
                             mean_line_integral=sum(means) / len(means)))
            del d
            if dev == "cuda":
                torch.cuda.empty_cache()
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(device=device_name(dev), torch=torch.__version__, python=sys.version.split()[0],
                           pixels=args.pixels, rows=rows), f, indent=1)


if __name__ == "__main__":
    main()
