"""DiffDRR's registration on drr bench's register case, for the README's comparison: body.py's
phantom, a cone beam (SAD 1000, SID 1500) with a PIXELS^2 detector over 450 mm, one AP view;
targets rendered with Siddon at a random true pose (within 5 degrees and 10 mm), blurred
(Gaussian, 0.7 px) and given Poisson noise (1e4 photons a pixel), registered from the true pose
plus an offset uniform within +-DEG per rotation and +-MM per translation, as DiffDRR's docs
and DiffPose's scripts do it: `Registration`'s parameters over a trilinear DRR (the volume's
pose, turned into DiffDRR's camera pose by `ap_pose`), Adam on multiscale NCC
(global + 13 px patches, weights 0.5 / 0.5), rotations and translations at their own rates,
stopping when the loss has not improved by 1e-4 for 20 iterations or after 500. Prints the
success rate (projected mTRE < 1 mm), median mTRE and median / 95th percentile wall time per
registration. Not a test: run it on a CUDA machine beside `drr bench --only register`.

    python3 tests/peers/diffdrr_register.py [TRIALS] [PIXELS] [DEG] [MM]

diffdrr (and fastcore, einops, timm) must be importable; a folder `py` beside this file is put
on the path first. torchio is stubbed as in diffdrr_bench.py."""
import math, os, sys, time, types

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "py"))
tio = types.ModuleType("torchio")
tio.Subject = tio.LabelMap = tio.ScalarImage = type("Image", (), {})
sys.modules["torchio"] = tio
import torch
from diffdrr.drr import DRR
from diffdrr.metrics import MultiscaleNormalizedCrossCorrelation2d
from diffdrr.pose import convert
from diffdrr.registration import Registration
from body import phantom, world_from_index

dev = "cuda" if torch.cuda.is_available() else "cpu"
TRIALS = int(sys.argv[1]) if len(sys.argv) > 1 else 100
PIXELS = int(sys.argv[2]) if len(sys.argv) > 2 else 256
DEG = float(sys.argv[3]) if len(sys.argv) > 3 else 10.0
MM = float(sys.argv[4]) if len(sys.argv) > 4 else 20.0
SAD_MM, SID_MM, DETECTOR_MM = 1000.0, 1500.0, 450.0
PHOTONS, BLUR_PX = 1e4, 0.7
MAX_ITERS, PATIENCE, MIN_GAIN = 500, 20, 1e-4
LR_ROT, LR_TRANS = 1e-2, 1e0  # radians, mm per step (DiffPose's order of magnitude)
print("device:", torch.cuda.get_device_name(0) if dev == "cuda" else "cpu", "torch", torch.__version__, flush=True)


def subject(vol, sp):
    ns = types.SimpleNamespace
    return ns(
        density=ns(data=vol.permute(2, 1, 0)),
        volume=ns(affine=world_from_index(vol.shape, sp).float()),
        mask=None,
        reorient=torch.eye(4)[None],
    )


def ap_pose(rot, trans):
    """Camera-to-world of the AP view (source anterior, -y) moved by the volume's pose: DiffDRR
    moves the camera, so the camera gets the inverse of the volume's motion."""
    base = torch.zeros(1, 4, 4, device=dev)
    w = torch.tensor([0.0, -1.0, 0.0], device=dev)  # from the isocentre towards the source
    u = torch.tensor([0.0, 0.0, 1.0], device=dev)
    base[0, :3, 0], base[0, :3, 1], base[0, :3, 2] = u, torch.linalg.cross(w, u), w
    base[0, :3, 3] = -SAD_MM * w
    base[0, 3, 3] = 1.0
    moved = convert(rot, trans, parameterization="euler_angles", convention="ZYX")
    return moved.inverse().matrix @ base


def blur_and_noise(img, seed):
    k = torch.arange(-3, 4, device=dev, dtype=torch.float32)
    g = torch.exp(-k ** 2 / (2 * BLUR_PX ** 2))
    g = (g / g.sum()).view(1, 1, 1, -1)
    img = torch.nn.functional.conv2d(img, g, padding=(0, 3))
    img = torch.nn.functional.conv2d(img, g.transpose(-1, -2), padding=(3, 0))
    gen = torch.Generator(device=dev).manual_seed(seed)
    counts = torch.poisson(PHOTONS * torch.exp(-img), generator=gen)
    return -torch.log(counts.clamp_min(1.0) / PHOTONS)


def mtre_projected(points, truth, found):
    """Points moved into the camera frame by each pose, projected (pinhole at SID_MM), mean
    distance on the detector scaled to the isocentre plane (DiffPose's projected mTRE)."""
    def project(m):
        cam = (torch.linalg.inv(m[0]) @ points.T).T[:, :3]
        return SID_MM * cam[:, :2] / cam[:, 2:3]
    d = (project(truth) - project(found)).norm(dim=-1).mean().item()
    return d * SAD_MM / SID_MM


def main():
    torch.manual_seed(0)
    vol, sp = phantom(128, 128, 96, torch.float32, dev)
    sub = subject(vol, sp)
    render = lambda r: DRR(sub, sdd=SID_MM, height=PIXELS, delx=DETECTOR_MM / PIXELS,
                           renderer=r, reverse_x_axis=False).to(dev)
    siddon, trilinear = render("siddon"), render("trilinear")
    loss_fn = MultiscaleNormalizedCrossCorrelation2d([None, 13], [0.5, 0.5])
    idx = (vol > 0.0194 * 0.7).nonzero()[:, [2, 1, 0]].double()  # (x, y, z) indices of the body
    idx = idx[torch.randperm(len(idx), device=dev)[:1000]]
    w = world_from_index(vol.shape, sp).to(dev)
    points = torch.cat([idx, torch.ones(len(idx), 1, device=dev, dtype=torch.float64)], 1) @ w.T
    points = points.float()
    ok, mtres, secs, iters = 0, [], [], []
    for trial in range(TRIALS):
        rnd = lambda s: (torch.rand(1, 3, device=dev) * 2 - 1) * s
        rot_t, trans_t = rnd(math.radians(5)), rnd(10.0)
        rot_0, trans_0 = rot_t + rnd(math.radians(DEG)), trans_t + rnd(MM)
        truth = ap_pose(rot_t, trans_t)
        with torch.no_grad():
            target = blur_and_noise(siddon_pose(siddon, truth), trial)
        reg = Registration(trilinear, rot_0.clone(), trans_0.clone(), parameterization="euler_angles", convention="ZYX")
        opt = torch.optim.Adam([{"params": [reg._rotation], "lr": LR_ROT},
                                {"params": [reg._translation], "lr": LR_TRANS}])
        if dev == "cuda":
            torch.cuda.synchronize()
        t0, best, stale, it = time.perf_counter(), -math.inf, 0, 0
        for it in range(1, MAX_ITERS + 1):
            opt.zero_grad()
            moving = trilinear(pose_of(reg))
            score = loss_fn(target, moving).mean()
            (-score).backward()
            opt.step()
            s = score.item()
            if s > best + MIN_GAIN:
                best, stale = s, 0
            else:
                stale += 1
                if stale >= PATIENCE:
                    break
        if dev == "cuda":
            torch.cuda.synchronize()
        secs.append(time.perf_counter() - t0)
        iters.append(it)
        with torch.no_grad():
            found = ap_pose(reg._rotation, reg._translation)
            m = mtre_projected(points, truth, found)
        mtres.append(m)
        ok += m < 1.0
        print(f"trial {trial}: projected mTRE {m:.3f} mm, {it} iterations, {secs[-1]:.2f} s", flush=True)
    s, m = sorted(secs), sorted(mtres)
    print(f"DiffDRR registration, {PIXELS}^2, 1 view, offsets {DEG:.0f} deg / {MM:.0f} mm, {TRIALS} trials: "
          f"success {100 * ok / TRIALS:.0f}%, median projected mTRE {m[len(m) // 2]:.3f} mm, "
          f"median {s[len(s) // 2]:.2f} s, p95 {s[min(len(s) - 1, math.ceil(0.95 * len(s)) - 1)]:.2f} s, "
          f"median iterations {sorted(iters)[len(iters) // 2]}", flush=True)


def siddon_pose(drr, matrix):
    from diffdrr.pose import RigidTransform
    return drr(RigidTransform(matrix))


def pose_of(reg):
    """The camera pose of the registration's volume-pose parameters (as ap_pose)."""
    from diffdrr.pose import RigidTransform
    return RigidTransform(ap_pose(reg._rotation, reg._translation))


main()
