"""nanodrr's fused Triton kernel at registration size: a DET x DET detector (600 mm, SID 1500,
SAD 1000) from the body phantom at X x Y x Z over drr bench's CT-like field, one view at a time and in batches of K poses
within +-5 deg and +-10 mm; median ms per call after warm-up (CUDA events) and wall clock per
call, synchronised. Not a test: tests/peers/speed_gpu.sh runs it beside `drr bench --only
registration` on the same card.

    python3 tests/peers/nanodrr_small.py [XxYxZ] [DET] [JSON]

nanodrr, roma and platformdirs must be importable (a folder `py` beside this file is put on
the path first, for wheels unpacked there). The phantom is body.py's. JSON, if given, gets
one record per K."""
import math, os, sys, time, types
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "py"))
tio = types.ModuleType("torchio"); tio.LabelMap = tio.ScalarImage = type("Image", (), {}); sys.modules["torchio"] = tio
import torch
from nanodrr.data import Subject
from nanodrr.drr import DRR
from nanodrr.camera import make_rt_inv
import body
from body import phantom, world_from_index
dev = "cuda"
print("device:", torch.cuda.get_device_name(0), "torch", torch.__version__)
X, Y, Z = (int(v) for v in (sys.argv[1] if len(sys.argv) > 1 else "512x512x133").split("x"))
det = int(sys.argv[2]) if len(sys.argv) > 2 else 200
# drr bench's CT-like field (registration.rs): the body fills most of 340 x 340 mm, 2.5 mm slices.
body.EXTENT_MM = (340.0, 340.0, 2.5 * Z)
vol, sp = phantom(X, Y, Z, torch.float32, dev)
v2w = world_from_index(vol.shape, sp)
img = vol[None, None]
sub = Subject(img, torch.zeros(1, device=dev), v2w.float().to(dev), v2w.inverse().float().to(dev),
              Subject._make_voxel_to_grid(img.shape).to(dev), torch.zeros(3, device=dev), max_label=0, convert_to_mu=False)
drr = DRR.from_carm_intrinsics(1500.0, 600 / det, 600 / det, 0.0, 0.0, det, det, device=dev)
n = math.ceil(math.sqrt(sum((s * k) ** 2 for s, k in zip(sp, (X, Y, Z)))) / min(sp))
print(f"{X}x{Y}x{Z} spacing {sp}, {det}^2, n_samples {n} (step <= 1 voxel of the smallest spacing)")
rows = []
for K in (1, 8, 16, 64, 256):
    g = torch.Generator(device="cpu").manual_seed(K)
    rot = (torch.rand(K, 3, generator=g) - 0.5) * 10.0
    rot[:, 0] += 90.0
    trans = torch.tensor([[0.0, 1000.0, 0.0]]) + (torch.rand(K, 3, generator=g) - 0.5) * 20.0
    rt = make_rt_inv(rot.to(dev), trans.to(dev), orientation="AP")
    for _ in range(5):
        drr(sub, rt, n_samples=n, backend="triton")
    ms = []
    for _ in range(50 if K <= 64 else 10):
        e0, e1 = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        e0.record(); out = drr(sub, rt, n_samples=n, backend="triton"); e1.record()
        torch.cuda.synchronize(); ms.append(e0.elapsed_time(e1))
    ms.sort(); med = ms[len(ms) // 2]
    # wall clock per call too (host overhead included), synchronised each call
    t0 = time.perf_counter()
    for _ in range(20):
        drr(sub, rt, n_samples=n, backend="triton"); torch.cuda.synchronize()
    wall = (time.perf_counter() - t0) / 20 * 1000
    print(f"nanodrr batch {K}: {med:.3f} ms/call (events), {wall:.3f} ms/call wall -> {K * 1000 / med:.0f} views/s (events), {K * 1000 / wall:.0f} views/s wall; mean {out.float().mean().item():.4f}", flush=True)
    rows.append({"K": K, "ms_events": med, "ms_wall": wall, "views_per_s_events": K * 1000 / med,
                 "views_per_s_wall": K * 1000 / wall})
if len(sys.argv) > 3:
    import json
    with open(sys.argv[3], "w") as f:
        json.dump({"device": torch.cuda.get_device_name(0), "volume": [X, Y, Z], "detector": det,
                   "rows": rows}, f)
