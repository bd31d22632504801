"""DeepDRR on drr bench's physics scene, for the README's comparison: the body phantom (body.py)
in HU, DeepDRR's own three materials by threshold (air, soft tissue, bone), its 120 kV spectrum (120KV_AL43; drr bench uses SpekPy's 120kVp),
Poisson noise, no Monte Carlo scatter; median ms per projection after warm-up at 512^2. Not a
test: run it on a CUDA machine beside `drr bench --only physics --devices gpu`, in the same
command, and report what happened (DeepDRR needs CuPy or PyCUDA; when it does not import or
run, this prints why and exits 3).

    python3 tests/peers/deepdrr_bench.py [256x256x256 512x512x512] [--device auto|cuda|cpu]

DeepDRR runs on CUDA only (CuPy kernels): with `--device cpu`, or without a CUDA device, it
says so and exits 3, as when it does not import.

deepdrr must be importable (a folder `py` beside this file is put on the path first, for wheels
unpacked there). DeepDRR's C-arm geometry is its own (MobileCArm: source-to-detector 1020 mm);
the detector is set to 512^2 pixels, the rest is its default. Times are wall clock around
`projector()` with the device synchronised, so they include its host-side work per view."""
import argparse, os, sys, time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "py"))
ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
ap.add_argument("sizes", nargs="*", default=["256x256x256", "512x512x512"])
ap.add_argument("--device", default="auto", choices=["auto", "cuda", "cpu"])
args = ap.parse_args()
if args.device == "cpu":
    print("deepdrr: runs on CUDA only (CuPy kernels); nothing to run with --device cpu", flush=True)
    sys.exit(3)
try:
    import numpy as np
    import torch
    import deepdrr
    from deepdrr import geo
    from deepdrr.projector import Projector
except Exception as e:  # what happened, for the report
    print(f"deepdrr does not import: {type(e).__name__}: {e}", flush=True)
    sys.exit(3)
from body import phantom, MU_WATER

PIXELS = 512
VIEWS = int(os.environ.get("DEEPDRR_VIEWS", "20"))


def hu_volume(X, Y, Z):
    """body.py's phantom back in HU, (x, y, z) order as DeepDRR indexes it, and its spacing."""
    mu, sp = phantom(X, Y, Z, torch.float32, "cpu")
    hu = (mu / MU_WATER - 1.0) * 1000.0
    return hu.permute(2, 1, 0).contiguous().numpy(), sp


def make_volume(hu, sp):
    """A DeepDRR volume from HU by its thresholds, across the API versions that have one."""
    ijk = geo.FrameTransform.from_scaling(sp) if hasattr(geo.FrameTransform, "from_scaling") else None
    if hasattr(deepdrr.Volume, "from_hu"):
        kw = {"use_thresholding": True}
        return deepdrr.Volume.from_hu(hu, ijk, **kw) if ijk is not None else deepdrr.Volume.from_hu(hu, **kw)
    raise RuntimeError(f"deepdrr {getattr(deepdrr, '__version__', '?')} has no Volume.from_hu")


def bench(sizes):
    print("deepdrr", getattr(deepdrr, "__version__", "?"), "torch", torch.__version__,
          "device:", torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none", flush=True)
    for X, Y, Z in sizes:
        name = f"{X}x{Y}x{Z}"
        try:
            vol = make_volume(*hu_volume(X, Y, Z))
            carm = deepdrr.MobileCArm(isocenter=vol.center_in_world, sensor_width=PIXELS, sensor_height=PIXELS)
            with Projector(vol, carm=carm, spectrum="120KV_AL43", photon_count=100000,
                           scatter_num=0, add_noise=True, neglog=True) as projector:
                for _ in range(2):
                    projector()
                ms, means = [], []
                for v in range(VIEWS):
                    carm.move_to(alpha=360.0 * v / VIEWS, degrees=True) if hasattr(carm, "move_to") else None
                    t0 = time.perf_counter()
                    img = projector()
                    if torch.cuda.is_available():
                        torch.cuda.synchronize()
                    ms.append((time.perf_counter() - t0) * 1e3)
                    means.append(float(np.mean(img)))
        except Exception as e:
            print(f"{name}: DeepDRR failed: {type(e).__name__}: {e}", flush=True)
            continue
        ms.sort()
        print(f"{name} deepdrr (3 materials, 120KV_AL43, noise, no scatter): median {ms[len(ms) // 2]:.2f} "
              f"ms/view, min {ms[0]:.2f}, max {ms[-1]:.2f}, {len(ms)} views; mean image {np.mean(means):.3f}",
              flush=True)


if not torch.cuda.is_available():
    print("deepdrr: torch sees no CUDA device; DeepDRR runs on CUDA only", flush=True)
    sys.exit(3)
bench([tuple(int(v) for v in s.split("x")) for s in args.sizes])
