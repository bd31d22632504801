"""drr's Python package beside DiffDRR and nanodrr, from Python, on the same card and the same
scene as drr bench's throughput section and the other peer scripts (nanodrr_bench.py,
diffdrr_bench.py): body.py's phantom (attenuation in 1/mm), cone beam SAD 1000 mm, SID 1500 mm,
512^2 pixels over 600 mm, gantry angles evenly over 360 degrees. Not a test: the lead runs it
on the GPU machine.

    python3 tests/peers/python_peers.py 256x256x256 512x512x512 [--views 36] [--peers drr,nanodrr,diffdrr]

Each renderer: the median ms per view of one render call after warm-up (what a registration
loop sees from Python), and where it batches, ms per view of one call rendering every view;
the mean line integral checks that all see the same body in the same geometry. drr's times
are wall clock around the Python call (the image is in a NumPy array when it returns: the
download from the card is included); the CUDA peers' are CUDA events around the call (the
image stays on the card). drr renders through OpenCL on the card (`--devices gpu`); its
buffers cannot become CUDA tensors, so nothing is shared between the renderers.

Needs torch (body.py builds the phantom with it), drr's wheel (pip install ./nodes/python), and
for the peers diffdrr, fastcore, einops, nanodrr, roma, platformdirs; a folder `py` beside
this file is put on the path first, for wheels unpacked there. A peer that does not import is
reported and skipped.
"""
import argparse
import math
import os
import statistics
import sys
import time
import types

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "py"))
sys.path.insert(1, HERE)
# torchio only reads files (and needs SimpleITK); the peers' subjects are built from tensors.
tio = types.ModuleType("torchio")
tio.Subject = tio.LabelMap = tio.ScalarImage = type("Image", (), {})
sys.modules.setdefault("torchio", tio)

import torch  # noqa: E402

from body import phantom, world_from_index  # noqa: E402

SAD_MM, SID_MM, PIXELS, DETECTOR_MM = 1000.0, 1500.0, 512, 600.0
CUDA = torch.cuda.is_available()
DEV = "cuda" if CUDA else "cpu"


def timed_cuda(fn):
    """ms of one call: CUDA events on a CUDA machine, else the wall clock (a smoke test)."""
    if CUDA:
        e0, e1 = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        e0.record()
        out = fn()
        e1.record()
        torch.cuda.synchronize()
        return e0.elapsed_time(e1), out
    t = time.perf_counter()
    out = fn()
    return (time.perf_counter() - t) * 1e3, out


def run_drr(vol, sp, views, devices, algorithm):
    import drr

    a = vol.detach().cpu().contiguous().numpy()  # (Z, Y, X) float32: lent to drr, not copied
    Z, Y, X = a.shape
    origin = [-(n - 1) / 2 * s for n, s in zip((X, Y, Z), sp)]
    v = drr.Volume.from_numpy(a, spacing_mm=sp, origin_mm=origin, units="mu")
    t = time.perf_counter()
    r = drr.Renderer(v, devices=devices, algorithm=algorithm, step=1.0 if algorithm == "trilinear" else None,
                     max_detector=(PIXELS, PIXELS))
    setup = time.perf_counter() - t
    cones = drr.ConeBeam(sad_mm=SAD_MM, sid_mm=SID_MM, dim=(PIXELS, PIXELS),
                         detector_size_mm=(DETECTOR_MM, DETECTOR_MM)).sweep(views)
    for _ in range(3):
        r.render(cones[0])
    ms, means = [], []
    for c in cones:
        t = time.perf_counter()
        img = r.render(c)
        ms.append((time.perf_counter() - t) * 1e3)
        means.append(float(img.mean()))
    t = time.perf_counter()
    r.render_batch(cones)
    batched = (time.perf_counter() - t) * 1e3 / len(cones)
    label = f"drr {algorithm}{' step 1' if algorithm == 'trilinear' else ''} on {','.join(r.devices)}"
    r.close()
    return label, statistics.median(ms), batched, sum(means) / len(means), setup


def run_nanodrr(vol, sp, views):
    from nanodrr.camera import make_rt_inv
    from nanodrr.data import Subject
    from nanodrr.drr import DRR

    X, Y, Z = vol.shape[2], vol.shape[1], vol.shape[0]
    t = time.perf_counter()
    v2w = world_from_index(vol.shape, sp)
    img = vol[None, None].to(DEV)
    sub = Subject(img, torch.zeros(1, device=DEV), v2w.float().to(DEV), v2w.inverse().float().to(DEV),
                  Subject._make_voxel_to_grid(img.shape).to(DEV), torch.zeros(3, device=DEV),
                  max_label=0, convert_to_mu=False)
    px = DETECTOR_MM / PIXELS
    d = DRR.from_carm_intrinsics(SID_MM, px, px, 0.0, 0.0, PIXELS, PIXELS, device=DEV)
    rot = torch.zeros(views, 3, device=DEV)
    rot[:, 0] = torch.arange(views, device=DEV) * 360.0 / views
    trans = torch.tensor([[0.0, SAD_MM, 0.0]], device=DEV).expand(views, 3)
    rt = make_rt_inv(rot, trans, orientation="AP")
    setup = time.perf_counter() - t
    n = max(X, Y, Z)  # samples per ray: one per voxel along the longest axis
    if not CUDA:
        raise RuntimeError("nanodrr's fused kernel needs CUDA")
    backend = "triton"
    for _ in range(3):
        d(sub, rt[:1], n_samples=n, backend=backend)
    ms, means = [], []
    for a in range(views):
        dt, out = timed_cuda(lambda: d(sub, rt[a:a + 1], n_samples=n, backend=backend))
        ms.append(dt)
        means.append(out.float().mean().item())
    dt, _ = timed_cuda(lambda: d(sub, rt, n_samples=n, backend=backend))
    return f"nanodrr {backend} n_samples {n}", statistics.median(ms), dt / views, sum(means) / len(means), setup


def diffdrr_poses(views):
    """Camera-to-world transforms: the source on a circle of SAD_MM about z (diffdrr_bench.py's)."""
    m = torch.zeros(views, 4, 4)
    for a in range(views):
        th = 2 * math.pi * a / views
        w = torch.tensor([math.sin(th), math.cos(th), 0.0])
        u = torch.tensor([0.0, 0.0, 1.0])
        v = torch.linalg.cross(w, u)
        m[a, :3, 0], m[a, :3, 1], m[a, :3, 2] = u, v, w
        m[a, :3, 3] = -SAD_MM * w
        m[a, 3, 3] = 1.0
    return m.to(DEV)


def points_for_unit_step(d, pose):
    """Trilinear points per ray so that the longest ray steps at most one voxel (index units):
    DiffDRR spaces them over the sweep's common alpha interval (diffdrr_bench.py's)."""
    from diffdrr.pose import RigidTransform
    from diffdrr.renderers import _get_alpha_minmax

    n = 2
    for i in range(len(pose)):
        source, target = d.detector(RigidTransform(pose[i:i + 1]), None)
        s, t = d.affine_inverse(source), d.affine_inverse(target)
        lo, hi = _get_alpha_minmax(s, t, torch.tensor(d.density.shape).to(s), 0.5, 1e-8)
        span = (hi.max() - lo.min()).item()
        n = max(n, math.ceil(span * (t - s).norm(dim=-1).max().item()) + 1)
    return n


def run_diffdrr(vol, sp, views, renderer):
    from diffdrr.drr import DRR
    from diffdrr.pose import RigidTransform

    ns = types.SimpleNamespace
    t = time.perf_counter()
    sub = ns(density=ns(data=vol.to(DEV).permute(2, 1, 0)), volume=ns(affine=world_from_index(vol.shape, sp).float()),
             mask=None, reorient=torch.eye(4)[None])
    patch = 512 if vol.numel() <= 2 ** 27 else 128
    d = DRR(sub, sdd=SID_MM, height=PIXELS, delx=DETECTOR_MM / PIXELS, renderer=renderer, patch_size=patch,
            reverse_x_axis=False).to(DEV)
    pose = diffdrr_poses(views)
    setup = time.perf_counter() - t
    kw = {"n_points": points_for_unit_step(d, pose)} if renderer == "trilinear" else {}
    ms, means = [], []
    with torch.no_grad():
        for _ in range(2):
            d(RigidTransform(pose[:1]), **kw)
        for a in range(views):
            dt, out = timed_cuda(lambda: d(RigidTransform(pose[a:a + 1]), **kw))
            ms.append(dt)
            means.append(out.float().mean().item())
    extra = f" n_points {kw['n_points']}" if kw else ""
    return f"DiffDRR {renderer} (patch {patch}{extra})", statistics.median(ms), None, sum(means) / len(means), setup


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sizes", nargs="*", default=["256x256x256", "512x512x512"])
    ap.add_argument("--views", type=int, default=36)
    ap.add_argument("--peers", default="drr,nanodrr,diffdrr")
    ap.add_argument("--devices", default="gpu", help="drr's devices (as drr render --devices)")
    a = ap.parse_args()
    peers = a.peers.split(",")
    print(f"device: {torch.cuda.get_device_name(0) if CUDA else 'cpu (no CUDA: a smoke test)'}, "
          f"torch {torch.__version__}, Python {sys.version.split()[0]}", flush=True)
    try:
        import drr
        print(f"drr {drr.__version__}: {[f'{d.label} {d.name}' for d in drr.devices(calibrate=False)]}", flush=True)
    except Exception as e:  # noqa: BLE001 (reported)
        print(f"drr: not importable or no OpenCL ({e}); skipped", flush=True)
        peers = [p for p in peers if p != "drr"]
    rows = []
    for size in a.sizes:
        X, Y, Z = (int(v) for v in size.split("x"))
        vol, sp = phantom(X, Y, Z, torch.float32, "cpu")
        runs = []
        if "drr" in peers:
            runs += [lambda: run_drr(vol, sp, a.views, a.devices, "trilinear"),
                     lambda: run_drr(vol, sp, a.views, a.devices, "exact")]
        if "nanodrr" in peers:
            runs.append(lambda: run_nanodrr(vol, sp, a.views))
        if "diffdrr" in peers:
            runs += [lambda: run_diffdrr(vol, sp, a.views, "siddon"),
                     lambda: run_diffdrr(vol, sp, a.views, "trilinear")]
        for run in runs:
            try:
                label, med, batched, mean, setup = run()
            except ImportError as e:
                print(f"{size}: a peer does not import ({e}); skipped", flush=True)
                continue
            except Exception as e:  # noqa: BLE001 (out of memory and the like: reported, go on)
                print(f"{size}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}", flush=True)
                if CUDA:
                    torch.cuda.empty_cache()
                continue
            b = f"{batched:8.2f}" if batched is not None else "       -"
            rows.append((size, label, med, batched, mean))
            print(f"{size:>14}  {label:<44} median {med:8.2f} ms/view ({1000 / med:7.1f} fps), batched {b} "
                  f"ms/view; mean line integral {mean:.3f}; setup {setup:.1f} s", flush=True)
            if CUDA:
                torch.cuda.empty_cache()
    print("\n| volume | renderer | ms/view (one call each) | ms/view (batched) | mean line integral |")
    print("|---|---|---:|---:|---:|")
    for size, label, med, batched, mean in rows:
        print(f"| {size} | {label} | {med:.2f} | {'-' if batched is None else f'{batched:.2f}'} | {mean:.3f} |")


if __name__ == "__main__":
    main()
