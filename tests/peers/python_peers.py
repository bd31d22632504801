"""drr's Python package beside DiffDRR and nanodrr, from Python, on one card and one scene:
drr bench's registration-section volume (peer_env.ct_like: the thorax phantom at 512x512x133
over 340 x 340 x 332 mm, HU noise, attenuation in 1/mm), an AP cone beam (SAD 1000, SID 1500,
600 mm detector) at DET^2 pixels, and a population of nearby volume poses (+-5 deg, +-10 mm),
as a registration renders them. Not a test: the lead runs it on the GPU machine
(.dev/peers/run_python_peers.sh); here it runs on the CPU at small sizes as a smoke test.

    python3 tests/peers/python_peers.py [--volume 512x512x133] [--detectors 200,512]
        [--batch 64] [--views 20] [--peers drr,nanodrr,diffdrr] [--device auto|cuda|cpu]
        [--drr-devices gpu] [--json out.json]
    python3 tests/peers/python_peers.py --overhead [--drr-devices gpu] [--json out.json]

Every renderer traces the same rays: the peers' cameras are drr's view geometry turned into
their own conventions (peer_env.py), and `agreement` (largest pixel difference over the
largest pixel, pose 0) checks it against drr's image of the same ray model (DiffDRR's Siddon
against drr's exact; the trilinear ones against drr's trilinear). Ray models: drr trilinear
step 1 voxel (of the smallest spacing) and exact; nanodrr's trilinear with as many samples as
keep the step at or under that on the longest chord; DiffDRR's Siddon, and its trilinear with
n_points chosen the same way over its common alpha interval.

Per renderer and detector: `one`: the median ms of one call rendering one pose, after
warm-up, wall clock with the device synchronised (what a registration loop sees from Python);
`batched`: ms per view of one call rendering all `--batch` poses (drr: `render_batch` on a
renderer with max_batch = --batch, one march launch per brick for them all; its
`in_flight_ms_per_view` is the same call with a view a frame, two frames in flight). drr's images are in NumPy
arrays when its calls return (the download is included; OpenCL buffers cannot become CUDA
tensors); the CUDA peers' stay on the card, and their CUDA-event times are recorded too.

A peer that does not import or fails is reported (why) and skipped; the rest go on.
`--overhead` runs nodes/python/examples/bench_overhead.py: the binding's per-call overhead
against the Rust API on the same renderer."""
import argparse
import json
import math
import os
import statistics
import sys
import time

import peer_env  # noqa: F401 (puts the py/ folder on the path)
from peer_env import (agreement, ct_like, device_name, diffdrr_camera, nanodrr_camera, pick_device,
                      population, stub_unused, unit_step_samples, world_from_index, world_from_volume)

import numpy as np

BUDGET_S = float(os.environ.get("PEERS_BUDGET_S", "20"))  # per renderer and detector, one-at-a-time


class Sync:
    """Wall clock with the device synchronised; CUDA events too on a CUDA device."""

    def __init__(self, dev):
        import torch

        self.torch, self.cuda = torch, dev == "cuda"

    def __call__(self, fn):
        t = self.torch
        if self.cuda:
            t.cuda.synchronize()
            e0, e1 = t.cuda.Event(enable_timing=True), t.cuda.Event(enable_timing=True)
            w = time.perf_counter()
            e0.record()
            out = fn()
            e1.record()
            t.cuda.synchronize()
            return (time.perf_counter() - w) * 1e3, e0.elapsed_time(e1), out
        w = time.perf_counter()
        out = fn()
        return (time.perf_counter() - w) * 1e3, None, out


def one_at_a_time(call, n, timer, warm=3):
    """Median wall (and event) ms of call(k) for k < n within BUDGET_S, and image 0."""
    for _ in range(warm):
        call(0)
    walls, events, first, start = [], [], None, time.perf_counter()
    for k in range(n):
        wall, ev, out = timer(lambda: call(k))
        walls.append(wall)
        if ev is not None:
            events.append(ev)
        if k == 0:
            first = out
        if time.perf_counter() - start > BUDGET_S:
            break
    return (statistics.median(walls), statistics.median(events) if events else None, len(walls), first)


def batched(timer, fn, views, dev):
    """(ms per view, event ms per view, the images) of one call rendering `views` poses, or
    Nones and why when it fails (a batch too large for the card's memory)."""
    try:
        wall, ev, out = timer(fn)
        return wall / views, None if ev is None else ev / views, out, None
    except Exception as e:  # noqa: BLE001 (reported in the row)
        if dev == "cuda":
            import torch

            torch.cuda.empty_cache()
        return None, None, None, f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"


def run_drr(scene, model, args, timer):
    import drr

    mu, sp, origin, view, poses = scene["mu"], scene["spacing"], scene["origin"], scene["view"], scene["poses"]
    det = view.dim
    t = time.perf_counter()
    vol = drr.Volume.from_numpy(mu, spacing_mm=sp, origin_mm=origin, units="mu")
    r = drr.Renderer(vol, devices=args.drr_devices, algorithm=model,
                     step=1.0 if model == "trilinear" else None, max_detector=det)
    setup = time.perf_counter() - t
    with r:
        wall, _, n, img0 = one_at_a_time(lambda k: r.render(view, poses[k]), min(args.views, len(poses)), timer)
        r.render_batch(view, poses[:2])
        fwall, _, _ = timer(lambda: r.render_batch(view, poses))  # a view a frame, 2 in flight
        label = f"drr {model}{' step 1' if model == 'trilinear' else ''} on {','.join(r.devices)} ({r.backend})"
    # The batched march: every pose of the call in one frame, one launch per brick.
    with drr.Renderer(vol, devices=args.drr_devices, algorithm=model, step=1.0 if model == "trilinear" else None,
                      max_detector=det, max_batch=len(poses)) as rb:
        rb.render_batch(view, poses)
        bms, _, batch, why = batched(timer, lambda: rb.render_batch(view, poses), len(poses), "opencl")
    return dict(renderer=label, model=model, one_ms=wall, one_events_ms=None, views_one=n,
                batched_ms_per_view=bms, batched_events_ms_per_view=None, batched_error=why,
                in_flight_ms_per_view=fwall / len(poses),
                mean_line_integral=float(img0.mean() if batch is None else batch.mean()), setup_s=setup), img0


def run_nanodrr(scene, args, timer, dev):
    import torch
    from nanodrr.data import Subject
    from nanodrr.drr import DRR

    mu, sp, origin, view, cams = scene["mu"], scene["spacing"], scene["origin"], scene["view"], scene["cams"]
    t = time.perf_counter()
    c0, kw = nanodrr_camera(view.geometry)
    d = DRR.from_carm_intrinsics(kw["sdd"], kw["delx"], kw["dely"], kw["x0"], kw["y0"], kw["height"],
                                 kw["width"], device=dev)
    img = torch.from_numpy(mu)[None, None].to(dev)
    v2w = torch.from_numpy(world_from_index(sp, origin))
    sub = Subject(img, torch.zeros(1, device=dev), v2w.float().to(dev), v2w.inverse().float().to(dev),
                  Subject._make_voxel_to_grid(img.shape).to(dev), torch.zeros(3, device=dev),
                  max_label=0, convert_to_mu=False)
    rt = torch.from_numpy(np.stack([np.linalg.inv(w) @ c0 for w in cams])).float().to(dev)
    n = unit_step_samples(view.geometry, sp, mu.shape[::-1])
    backend = "triton" if dev == "cuda" else "torch"
    if dev == "cuda":
        torch.cuda.synchronize()
    setup = time.perf_counter() - t
    with torch.no_grad():
        call = lambda k: d(sub, rt[k:k + 1], n_samples=n, backend=backend)  # noqa: E731
        wall, ev, nv, img0 = one_at_a_time(call, min(args.views, len(rt)), timer)
        d(sub, rt[:2], n_samples=n, backend=backend)
        bms, bev, batch, why = batched(timer, lambda: d(sub, rt, n_samples=n, backend=backend), len(rt), dev)
    mean = (img0 if batch is None else batch).float().mean().item()
    return dict(renderer=f"nanodrr {backend} n_samples {n}", model="trilinear", one_ms=wall, one_events_ms=ev,
                views_one=nv, batched_ms_per_view=bms, batched_events_ms_per_view=bev, batched_error=why,
                mean_line_integral=mean, setup_s=setup), img0[0, 0].float().cpu().numpy()


def diffdrr_points(d, pose, spacing):
    """Trilinear points per ray so that the longest ray steps at most the smallest spacing
    (mm): DiffDRR spreads them over the batch's common alpha interval (diffdrr/renderers.py)."""
    import torch
    from diffdrr.pose import RigidTransform
    from diffdrr.renderers import _get_alpha_minmax

    source, target = d.detector(RigidTransform(pose), None)
    length_mm = (target - source).norm(dim=-1).max().item()
    s, t = d.affine_inverse(source), d.affine_inverse(target)
    lo, hi = _get_alpha_minmax(s, t, torch.tensor(d.density.shape).to(s), 0.5, 1e-8)
    return max(2, math.ceil((hi.max() - lo.min()).item() * length_mm / min(spacing)) + 1)


def run_diffdrr(scene, renderer, args, timer, dev):
    import torch
    import types
    from diffdrr.drr import DRR
    from diffdrr.pose import RigidTransform

    mu, sp, origin, view, cams = scene["mu"], scene["spacing"], scene["origin"], scene["view"], scene["cams"]
    ns = types.SimpleNamespace
    t = time.perf_counter()
    c0, kw = diffdrr_camera(view.geometry)
    # What DRR reads of a torchio Subject: density indexed [x, y, z], its affine, no mask.
    sub = ns(density=ns(data=torch.from_numpy(mu).permute(2, 1, 0)),
             volume=ns(affine=torch.from_numpy(world_from_index(sp, origin)).float()),
             mask=None, reorient=torch.eye(4)[None])
    det = kw["height"] * kw["width"]
    patch = None if det * len(cams) <= 64 * 256 * 256 else 256
    d = DRR(sub, sdd=kw["sdd"], height=kw["height"], width=kw["width"], delx=kw["delx"], dely=kw["dely"],
            x0=kw["x0"], y0=kw["y0"], reverse_x_axis=kw["reverse_x_axis"], renderer=renderer,
            patch_size=patch).to(dev)
    pose = torch.from_numpy(np.stack([np.linalg.inv(w) @ c0 for w in cams])).float().to(dev)
    rkw = {"n_points": diffdrr_points(d, pose, sp)} if renderer == "trilinear" else {}
    if dev == "cuda":
        torch.cuda.synchronize()
    setup = time.perf_counter() - t
    with torch.no_grad():
        call = lambda k: d(RigidTransform(pose[k:k + 1]), **rkw)  # noqa: E731
        wall, ev, nv, img0 = one_at_a_time(call, min(args.views, len(pose)), timer, warm=2)
        bms, bev, batch, why = batched(timer, lambda: d(RigidTransform(pose), **rkw), len(pose), dev)
    extra = f", n_points {rkw['n_points']}" if rkw else ""
    mean = (img0 if batch is None else batch).float().mean().item()
    return dict(renderer=f"DiffDRR {renderer} (patch {patch}{extra})",
                model="exact" if renderer == "siddon" else "trilinear", one_ms=wall, one_events_ms=ev,
                views_one=nv, batched_ms_per_view=bms, batched_events_ms_per_view=bev, batched_error=why,
                mean_line_integral=mean, setup_s=setup), img0[0, 0].float().cpu().numpy()


def overhead(args):
    """nodes/python/examples/bench_overhead.py, on --drr-devices, its JSON to --json."""
    import importlib.util

    path = os.path.join(peer_env.HERE, "..", "..", "nodes", "python", "examples", "bench_overhead.py")
    spec = importlib.util.spec_from_file_location("bench_overhead", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    argv = ["--devices", args.drr_devices] + (["--json", args.json] if args.json else [])
    mod.main(argv)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--volume", default="512x512x133", help="XxYxZ voxels")
    ap.add_argument("--detectors", default="200,512", help="DET,... (DET x DET pixels)")
    ap.add_argument("--batch", type=int, default=64, help="poses per batched call")
    ap.add_argument("--views", type=int, default=20, help="poses rendered one call each (within the budget)")
    ap.add_argument("--peers", default="drr,nanodrr,diffdrr")
    ap.add_argument("--device", default="auto", choices=["auto", "cuda", "cpu"], help="the torch peers' device")
    ap.add_argument("--drr-devices", default="all", help="drr's devices (as drr render --devices: gpu, cpu, 0,1)")
    ap.add_argument("--json", help="write the rows here")
    ap.add_argument("--overhead", action="store_true", help="the binding's per-call overhead instead")
    args = ap.parse_args()
    if args.overhead:
        return overhead(args)
    peers = args.peers.split(",")
    stubbed = stub_unused()
    import torch

    dev = pick_device(args.device)
    timer = Sync(dev)
    import drr

    dims = tuple(int(v) for v in args.volume.split("x"))
    info = dict(device=device_name(dev), torch=torch.__version__, python=sys.version.split()[0],
                drr=drr.__version__, drr_devices=[f"{d.label} {d.name}" for d in drr.devices(calibrate=False)],
                volume=list(dims), stand_ins=stubbed, rows=[], skipped=[])
    print(f"device {info['device']}, torch {info['torch']}, Python {info['python']}; drr {info['drr']} "
          f"{info['drr_devices']}; stand-ins for {stubbed or 'nothing'}", flush=True)
    t = time.perf_counter()
    mu, sp, origin = ct_like(dims)
    print(f"volume {args.volume} spacing {tuple(round(s, 3) for s in sp)} mm ({time.perf_counter() - t:.1f} s)",
          flush=True)
    poses = population(max(args.batch, args.views))
    for det in (int(v) for v in args.detectors.split(",")):
        view = drr.ConeBeam(gantry_angle_deg=90.0, dim=(det, det))
        k = args.batch
        scene = dict(mu=mu, spacing=sp, origin=origin, view=view, poses=poses[:k],
                     cams=[world_from_volume(p, (0.0, 0.0, 0.0)) for p in poses[:k]])
        refs = {}
        runs = []
        if "drr" in peers:
            runs += [("drr", m, lambda m=m: run_drr(scene, m, args, timer)) for m in ("trilinear", "exact")]
        if "nanodrr" in peers:
            runs.append(("nanodrr", "trilinear", lambda: run_nanodrr(scene, args, timer, dev)))
        if "diffdrr" in peers:
            runs += [("DiffDRR", m, lambda r=r: run_diffdrr(scene, r, args, timer, dev))
                     for m, r in (("exact", "siddon"), ("trilinear", "trilinear"))]
        for who, model, run in runs:
            try:
                row, img0 = run()
            except Exception as e:  # noqa: BLE001 (a peer's failure is reported; the others go on)
                why = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
                print(f"{det}^2 {who} {model}: skipped ({why})", flush=True)
                info["skipped"].append(dict(detector=det, renderer=who, model=model, why=why))
                save(args.json, info)
                if dev == "cuda":
                    torch.cuda.empty_cache()
                continue
            if who == "drr":
                refs[model] = img0
            row["agreement_vs_drr"] = agreement(img0, refs[model]) if who != "drr" and model in refs else None
            row.update(detector=det, batch=k)
            info["rows"].append(row)
            ev = f" (events {row['one_events_ms']:.2f})" if row["one_events_ms"] is not None else ""
            agr = f"; agreement {row['agreement_vs_drr']:.1e}" if row["agreement_vs_drr"] is not None else ""
            b = (f"{row['batched_ms_per_view']:8.2f} ms/view" if row["batched_ms_per_view"] is not None
                 else f"failed ({row['batched_error']})")
            print(f"{det}^2 {row['renderer']:<46} one {row['one_ms']:8.2f} ms{ev} over {row['views_one']} views, "
                  f"batched {b} (K={k}); mean {row['mean_line_integral']:.3f}{agr}; setup {row['setup_s']:.1f} s",
                  flush=True)
            save(args.json, info)  # after each row: a run cut short by `timeout` keeps what it had
            if dev == "cuda":
                torch.cuda.empty_cache()
    print(f"\n| detector | renderer | ms/view, one per call | ms/view, {args.batch} per call | agreement |")
    print("|---|---|---:|---:|---:|")
    for r in info["rows"]:
        a = "-" if r["agreement_vs_drr"] is None else f"{r['agreement_vs_drr']:.1e}"
        b = "-" if r["batched_ms_per_view"] is None else f"{r['batched_ms_per_view']:.2f}"
        print(f"| {r['detector']}² | {r['renderer']} | {r['one_ms']:.2f} | {b} | {a} |")
    if args.json:
        save(args.json, info)
        print(f"wrote {args.json}")


def save(path, info):
    if path:
        with open(path + ".part", "w") as f:
            json.dump(info, f, indent=1)
        os.replace(path + ".part", path)


if __name__ == "__main__":
    main()
