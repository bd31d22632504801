"""DiffDRR's renderers on drr bench's throughput scene, for the README's comparison: same sizes,
field of view, cone beam (SAD 1000, SID 1500, 512^2 over 600 mm), gantry angles over 360°;
median ms per view after warm-up, timed with CUDA events, no gradients. Not a test: run it on
a CUDA machine beside `drr bench --only throughput --devices gpu --sizes ...`, in the same
command.

    python3 tests/peers/diffdrr_bench.py 512x512x512 1024x1024x1024

Both of DiffDRR's renderers run: Siddon (its exact mode: every voxel a ray crosses, weighted by
the chord) and Trilinear with as many points per ray as keep the step at or under one voxel
on every ray (drr's trilinear step 1). diffdrr, fastcore and einops must be importable (a
folder `py` beside this file is put on the path first, for wheels unpacked there); scipy and
torch come with the machine. DiffDRR imports torchio for its file readers, which the scene
here does not use: the subject is built from tensors. The phantom is body.py's."""
import math, os, sys, time, types

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "py"))
tio = types.ModuleType("torchio")
tio.Subject = tio.LabelMap = tio.ScalarImage = type("Image", (), {})
sys.modules["torchio"] = tio
import torch
from diffdrr.drr import DRR
from diffdrr.pose import RigidTransform
from diffdrr.renderers import _get_alpha_minmax
from body import phantom, world_from_index

dev = "cuda" if torch.cuda.is_available() else "cpu"
print("device:", torch.cuda.get_device_name(0) if dev == "cuda" else "cpu", "torch", torch.__version__, flush=True)
SAD_MM, SID_MM, PIXELS, PIXEL_MM = 1000.0, 1500.0, 512, 600.0 / 512
# Each renderer gets at most this long per size (views beyond it are dropped, said so).
BUDGET_S = float(os.environ.get("DIFFDRR_BUDGET_S", "20"))


def subject(vol, sp):
    """What DRR reads of a torchio subject: the density indexed [x, y, z], its affine."""
    ns = types.SimpleNamespace
    return ns(
        density=ns(data=vol.permute(2, 1, 0)),  # a view: DiffDRR permutes it back to (z, y, x)
        volume=ns(affine=world_from_index(vol.shape, sp).float()),
        mask=None,
        reorient=torch.eye(4)[None],
    )


def poses(angles):
    """Camera-to-world transforms: the source on a circle of SAD_MM about the z axis, looking at
    the centre (camera z), camera x along the world z."""
    m = torch.zeros(angles, 4, 4)
    for a in range(angles):
        th = 2 * math.pi * a / angles
        w = torch.tensor([math.sin(th), math.cos(th), 0.0])
        u = torch.tensor([0.0, 0.0, 1.0])
        v = torch.linalg.cross(w, u)
        m[a, :3, 0], m[a, :3, 1], m[a, :3, 2] = u, v, w
        m[a, :3, 3] = -SAD_MM * w
        m[a, 3, 3] = 1.0
    return m.to(dev)


def points_for_unit_step(drr, pose):
    """Trilinear points per ray so that the longest ray steps at most one voxel (index units):
    DiffDRR spaces them over the sweep's common alpha interval."""
    n = 2
    for i in range(len(pose)):
        source, target = drr.detector(RigidTransform(pose[i:i + 1]), None)
        s, t = drr.affine_inverse(source), drr.affine_inverse(target)
        lo, hi = _get_alpha_minmax(s, t, torch.tensor(drr.density.shape).to(s), 0.5, 1e-8)
        span = (hi.max() - lo.min()).item()
        n = max(n, math.ceil(span * (t - s).norm(dim=-1).max().item()) + 1)
    return n


def time_views(drr, pose, **kw):
    view = lambda a: RigidTransform(pose[a:a + 1])
    with torch.no_grad():
        for _ in range(2):
            drr(view(0), **kw)
        ms, means, t_start = [], [], time.time()
        for a in range(len(pose)):
            if dev == "cuda":
                e0, e1 = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
                e0.record()
                img = drr(view(a), **kw)
                e1.record()
                torch.cuda.synchronize()
                ms.append(e0.elapsed_time(e1))
            else:  # a smoke test of the script on a machine without CUDA
                t0 = time.perf_counter()
                img = drr(view(a), **kw)
                ms.append((time.perf_counter() - t0) * 1e3)
            means.append(img.float().mean().item())
            if time.time() - t_start > BUDGET_S:
                break
    return sorted(ms), sum(means) / len(means)


def bench(sizes, angles=36):
    pose = poses(angles)
    for (X, Y, Z) in sizes:
        name = f"{X}x{Y}x{Z} float32"
        t = time.time()
        vol, sp = phantom(X, Y, Z, torch.float32, dev)
        sub = subject(vol, sp)
        setup = time.time() - t
        for renderer in ("siddon", "trilinear"):
            # Patches of the detector in series bound the per-ray tensors' memory.
            patch = 512 if X * Y * Z <= 2 ** 27 else 128
            try:
                drr = DRR(sub, sdd=SID_MM, height=PIXELS, delx=PIXEL_MM, renderer=renderer,
                          patch_size=patch, reverse_x_axis=False).to(dev)
                kw = {}
                if renderer == "trilinear":
                    kw["n_points"] = points_for_unit_step(drr, pose)
                ms, mean = time_views(drr, pose, **kw)
            except torch.cuda.OutOfMemoryError as e:
                print(f"{name} {renderer}: out of GPU memory ({str(e).splitlines()[0]})", flush=True)
                torch.cuda.empty_cache()
                continue
            med = ms[len(ms) // 2]
            extra = f", n_points {kw['n_points']}" if kw else ""
            print(f"{name} {renderer} (patch {patch}{extra}): median {med:.2f} ms/view ({1000 / med:.2f} fps), "
                  f"min {ms[0]:.2f}, max {ms[-1]:.2f}, {len(ms)} of {angles} views; "
                  f"mean line integral {mean:.3f}; setup {setup:.1f} s", flush=True)
            del drr
            torch.cuda.empty_cache()
        del vol, sub
        torch.cuda.empty_cache()


sizes = [tuple(int(v) for v in s.split("x")) for s in (sys.argv[1:] or ["512x512x512", "1024x1024x1024", "2048x2048x1024"])]
bench(sizes)
