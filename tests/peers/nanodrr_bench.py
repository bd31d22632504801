"""nanodrr's fused Triton kernel on drr bench's throughput scene, for the README's comparison:
same sizes, field of view, cone beam (SAD 1000, SID 1500, 512^2 over 600 mm), 36 gantry
angles; median ms per view after warm-up, timed with CUDA events. Not a test: run it on a CUDA
machine beside `drr bench --only throughput --devices gpu --sizes ...`, in the same command.

    python3 tests/peers/nanodrr_bench.py 512x512x512 1024x1024x1024

nanodrr, roma and platformdirs must be importable (a folder `py` beside this file is put on
the path first, for wheels unpacked there). The phantom is body.py's."""
import math, os, sys, time, types

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "py"))
# torchio only reads files (and needs SimpleITK); the subject is built from tensors here.
tio = types.ModuleType("torchio")
tio.LabelMap = tio.ScalarImage = type("Image", (), {})
sys.modules["torchio"] = tio
import torch
from nanodrr.data import Subject
from nanodrr.drr import DRR
from nanodrr.camera import make_rt_inv
from nanodrr.drr.backends import fused_supported
from body import phantom, world_from_index

dev = "cuda"
print("device:", torch.cuda.get_device_name(0), "torch", torch.__version__)


def subject(vol, sp):
    v2w = world_from_index(vol.shape, sp)
    img = vol[None, None]
    return Subject(img, torch.zeros(1, device=dev), v2w.float().to(dev), v2w.inverse().float().to(dev),
                   Subject._make_voxel_to_grid(img.shape).to(dev), torch.zeros(3, device=dev),
                   max_label=0, convert_to_mu=False)


def bench(sizes, dtypes, angles=36):
    drr = DRR.from_carm_intrinsics(1500.0, 600 / 512, 600 / 512, 0.0, 0.0, 512, 512, device=dev)
    rot = torch.zeros(angles, 3, device=dev)
    rot[:, 0] = torch.arange(angles, device=dev) * 360.0 / angles
    trans = torch.tensor([[0.0, 1000.0, 0.0]], device=dev).expand(angles, 3)
    rt = make_rt_inv(rot, trans, orientation="AP")
    for (X, Y, Z) in sizes:
        for dtype in dtypes:
            name = f"{X}x{Y}x{Z} {str(dtype).split('.')[-1]}"
            if X * Y * Z >= 2 ** 31:
                print(f"{name}: skipped, the fused kernel indexes in int32 (needs < 2^31 voxels)")
                continue
            t = time.time()
            vol, sp = phantom(X, Y, Z, dtype, dev)
            sub = subject(vol, sp)
            assert fused_supported(sub, 1, 512 * 512)
            torch.cuda.synchronize()
            setup = time.time() - t
            diag = math.ceil(math.sqrt(X * X + Y * Y + Z * Z))
            for n in (max(X, Y, Z), diag):
                for _ in range(3):
                    drr(sub, rt[:1], n_samples=n, backend="triton")
                ms = []
                means = []
                for a in range(angles):
                    e0, e1 = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
                    e0.record()
                    img = drr(sub, rt[a:a + 1], n_samples=n, backend="triton")
                    e1.record()
                    torch.cuda.synchronize()
                    ms.append(e0.elapsed_time(e1))
                    means.append(img.float().mean().item())
                    if a == 0:
                        print(f"  view 0: {img.shape}, {(img > 0).float().mean().item():.2%} of pixels > 0, max {img.max().item():.3f}", flush=True)
                ms.sort()
                med = ms[len(ms) // 2]
                # All views in one launch (nanodrr batches poses).
                torch.cuda.synchronize()
                t0 = time.time()
                img = drr(sub, rt, n_samples=n, backend="triton")
                torch.cuda.synchronize()
                batch = (time.time() - t0) * 1000 / angles
                print(f"{name} n_samples {n}: median {med:.2f} ms/view ({1000 / med:.1f} fps), min {ms[0]:.2f}, max {ms[-1]:.2f}; "
                      f"batched {batch:.2f} ms/view ({1000 / batch:.1f} fps); mean line integral {sum(means) / len(means):.3f}; setup {setup:.1f} s",
                      flush=True)
            del vol, sub
            torch.cuda.empty_cache()


sizes = [tuple(int(v) for v in s.split("x")) for s in (sys.argv[1:] or ["512x512x512", "1024x1024x1024", "2048x2048x1024"])]
bench(sizes, [torch.float16, torch.float32])
