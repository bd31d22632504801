"""DiffDRR's registration on drr bench's register cases (`drr bench --only register
--register-cases phantom,ct`: nodes/bin/drr/bench/register.rs, its one-view rows), for the
README's comparison. The same cases: `--case phantom`, drr's thorax phantom at 128x128x96
(drr.Volume.phantom) at a 128^2 detector; `--case ct`, drr bench's CT-like volume at 512x512x133
(peer_env.ct_like_hu: drr.Volume.ct_like, checked voxel for voxel against its NumPy rebuild) at
256^2. Both: HU -> 1/mm as drr's HuToMu, one AP view (gantry 90, SAD 1000, SID 1500) with the
detector over 450 mm, true poses within +-5 deg and +-10 mm, starts offset uniformly within
+-DEG per rotation and +-MM per translation, targets rendered with the exact ray model
(DiffDRR's Siddon), blurred (Gaussian, sigma 0.7 px) and given Poisson noise (1e4 photons a
pixel), success when the projected mTRE (DiffPose's, as nodes/register/mtre.rs computes it:
1000 body points above -300 HU) is under 1 mm. (The draws of poses, noise and points are
NumPy's and torch's, not drr's ChaCha: the same distributions, other samples.)

DiffDRR is set up as its docs and DiffPose's registration script (experiments/*/register.py)
do it: `Registration(drr, rotation, translation, "euler_angles", "ZYX")` over a trilinear DRR
(step <= 1 voxel, as drr's optimizer renders), Adam with maximize=True at 7.5e-3 rad and
7.5 mm per step with StepLR(25, 0.9), on MultiscaleNormalizedCrossCorrelation2d([None, 9],
[0.5, 0.5]), 500 iterations. Its camera is drr's view (peer_env.diffdrr_camera); a volume
pose W is the camera pose W^-1 C0. Reported per trial: the projected and 3-D mTRE at the end,
the wall time of the 500 iterations and of the iterations until the mTRE first fell under
1 mm (timed as DiffPose does: each iteration, without the evaluation).

    python3 tests/peers/diffdrr_register.py [--case phantom|ct] [--trials 20] [--deg 10] [--mm 20]
        [--iterations 500] [--device auto|cuda|cpu] [--volume XxYxZ] [--detector N]
        [--budget-s S] [--json out.json]

`--volume` and `--detector` default to the case's (phantom: 128x128x96, 128; ct: 512x512x133,
256). `--budget-s`: no trial starts once the next would likely end past S seconds (the last
trial's wall time is the guess); the trials done are reported.

Needs torch, drr (for the volume and the view), diffdrr, fastcore, einops; see peer_env.py
for the stand-ins of what DiffDRR imports and does not use here."""
import argparse
import json
import math
import os
import sys
import time
import types

import peer_env  # noqa: F401 (the import path)
from peer_env import (ct_like_hu, device_name, diffdrr_camera, hu_to_mu, pick_device, stub_unused,
                      thorax, unit_step_samples, world_from_index, world_from_volume)

import numpy as np

PHOTONS, BLUR_PX = 1e4, 0.7
TRUTH_DEG, TRUTH_MM = 5.0, 10.0
DETECTOR_MM = 450.0
# drr bench's register cases: (volume, detector) each.
CASES = {"phantom": ("128x128x96", 128), "ct": ("512x512x133", 256)}


def body_points(hu, spacing, origin, count=1000, threshold=-300.0, seed=7):
    """mtre.rs body_points: `count` voxels above `threshold` drawn at random (with repeats),
    each jittered within its voxel, in world mm."""
    rng = np.random.default_rng(seed)
    z, y, x = np.nonzero(hu > threshold)
    pick = rng.integers(0, len(x), count)
    idx = np.stack([x[pick], y[pick], z[pick]], 1) + rng.random((count, 3)) - 0.5
    return idx * np.asarray(spacing) + np.asarray(origin)


def apply(m, pts):
    return pts @ m[:3, :3].T + m[:3, 3]


def mtre(points, truth, found, centre, g):
    """(projected, 3-D) mTRE in mm, as mtre.rs: the points moved by each pose; projected
    through the view, their mean distance on the detector over the magnification at the
    isocentre (the volume centre under the true pose)."""
    a, b = apply(truth, points), apply(found, points)
    d3 = float(np.linalg.norm(a - b, axis=1).mean())
    p = np.array(g["projection_matrix"]["rows"])
    s, p00 = np.array(g["source_mm"]), np.array(g["detector_origin_mm"])
    u, v, n = np.array(g["u_mm"]), np.array(g["v_mm"]), np.array(g["detector_normal"])
    iso = apply(truth, np.asarray(centre, dtype=float)[None])[0]
    magnification = np.dot(s - p00, n) / np.dot(s - iso, n)

    def project(q):
        h = np.c_[q, np.ones(len(q))] @ p.T
        return h[:, 0] / h[:, 2], h[:, 1] / h[:, 2]

    (c0, r0), (c1, r1) = project(a), project(b)
    on_detector = np.outer(c1 - c0, u) + np.outer(r1 - r0, v)
    return float(np.linalg.norm(on_detector, axis=1).mean() / magnification), d3


def blur_and_noise(torch, img, seed):
    """drr bench's targets: Gaussian blur (sigma BLUR_PX, 3 sigma each side), Poisson counts of
    PHOTONS exp(-line integral), back to the log domain with a floor of one photon."""
    r = math.ceil(3 * BLUR_PX)
    k = torch.arange(-r, r + 1, device=img.device, dtype=img.dtype)
    w = torch.exp(-k ** 2 / (2 * BLUR_PX ** 2))
    w = (w / w.sum()).view(1, 1, 1, -1)
    img = torch.nn.functional.conv2d(torch.nn.functional.pad(img, (r, r, 0, 0), mode="replicate"), w)
    img = torch.nn.functional.conv2d(torch.nn.functional.pad(img, (0, 0, r, r), mode="replicate"),
                                     w.transpose(-1, -2))
    gen = torch.Generator(device=img.device).manual_seed(seed)
    counts = torch.poisson(PHOTONS * torch.exp(-img), generator=gen)
    return -torch.log(counts.clamp_min(1.0) / PHOTONS)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", default="phantom", choices=sorted(CASES))
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--detector", type=int)
    ap.add_argument("--deg", type=float, default=10.0)
    ap.add_argument("--mm", type=float, default=20.0)
    ap.add_argument("--iterations", type=int, default=500)
    ap.add_argument("--volume")
    ap.add_argument("--budget-s", type=float)
    ap.add_argument("--device", default="auto", choices=["auto", "cuda", "cpu"])
    ap.add_argument("--json")
    args = ap.parse_args()
    args.volume = args.volume or CASES[args.case][0]
    args.detector = args.detector or CASES[args.case][1]
    stubbed = stub_unused()
    import torch
    import drr
    from diffdrr.drr import DRR
    from diffdrr.metrics import MultiscaleNormalizedCrossCorrelation2d
    from diffdrr.pose import RigidTransform
    from diffdrr.registration import Registration

    dev = pick_device(args.device)
    dims = tuple(int(v) for v in args.volume.split("x"))
    clock = time.perf_counter()
    if args.case == "ct":
        hu, sp, origin, centre, source = ct_like_hu(dims)
        name = f"CT-like {args.volume}"
    else:
        hu, sp, origin, centre = thorax(dims)
        source, name = "drr.Volume.phantom", f"thorax {args.volume}"
    print(f"volume: {name}: {source}, {time.perf_counter() - clock:.1f} s", flush=True)
    mu = hu_to_mu(hu)
    det = args.detector
    view = drr.ConeBeam(gantry_angle_deg=90.0, dim=(det, det), detector_size_mm=(DETECTOR_MM, DETECTOR_MM))
    g = view.geometry
    c0, kw = diffdrr_camera(g)
    ns = types.SimpleNamespace
    sub = ns(density=ns(data=torch.from_numpy(mu).permute(2, 1, 0)),
             volume=ns(affine=torch.from_numpy(world_from_index(sp, origin)).float()),
             mask=None, reorient=torch.eye(4)[None])
    make = lambda renderer: DRR(sub, sdd=kw["sdd"], height=det, width=det, delx=kw["delx"],  # noqa: E731
                                dely=kw["dely"], x0=kw["x0"], y0=kw["y0"],
                                reverse_x_axis=kw["reverse_x_axis"], renderer=renderer).to(dev)
    siddon, trilinear = make("siddon"), make("trilinear")
    n_points = unit_step_samples(g, sp, dims)
    criterion = MultiscaleNormalizedCrossCorrelation2d([None, 9], [0.5, 0.5])
    points = body_points(hu, sp, origin)
    camera = lambda w: torch.from_numpy(np.linalg.inv(w) @ c0).float()[None].to(dev)  # noqa: E731
    print(f"device {device_name(dev)}, torch {torch.__version__}; DiffDRR registration, {name}, "
          f"{det}^2, offsets {args.deg:g} deg / {args.mm:g} mm, {args.iterations} iterations, "
          f"trilinear n_points {n_points}; stand-ins for {stubbed or 'nothing'}", flush=True)
    rng = np.random.default_rng(1001)
    uniform = lambda d, m: np.r_[rng.uniform(-d, d, 3), rng.uniform(-m, m, 3)]  # noqa: E731
    trials = []
    started, last_wall = time.perf_counter(), 0.0
    for trial in range(args.trials):
        if args.budget_s is not None and trial > 0 and \
                time.perf_counter() - started + last_wall > args.budget_s:
            print(f"budget: {args.budget_s:g} s would run out in trial {trial}; stopping after {trial} trials",
                  flush=True)
            break
        wall = time.perf_counter()
        truth_pose = uniform(TRUTH_DEG, TRUTH_MM)
        start_pose = truth_pose + uniform(args.deg, args.mm)
        truth, start = world_from_volume(truth_pose, centre), world_from_volume(start_pose, centre)
        with torch.no_grad():
            target = blur_and_noise(torch, siddon(RigidTransform(camera(truth))), trial)
        rot, trans = RigidTransform(camera(start)).convert("euler_angles", "ZYX")
        reg = Registration(trilinear, rot.clone(), trans.clone(), parameterization="euler_angles", convention="ZYX")
        opt = torch.optim.Adam([{"params": [reg.rotation], "lr": 7.5e-3},
                                {"params": [reg.translation], "lr": 7.5e0}], maximize=True)
        sched = torch.optim.lr_scheduler.StepLR(opt, step_size=25, gamma=0.9)

        def volume_pose():
            with torch.no_grad():
                c = reg.pose.matrix[0].double().cpu().numpy()
            return c0 @ np.linalg.inv(c)  # W = C0 C^-1

        spent, first_under = 0.0, None
        for it in range(1, args.iterations + 1):
            if dev == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            opt.zero_grad()
            loss = criterion(reg(n_points=n_points), target).mean()
            loss.backward()
            opt.step()
            sched.step()
            if dev == "cuda":
                torch.cuda.synchronize()
            spent += time.perf_counter() - t0
            if first_under is None and mtre(points, truth, volume_pose(), centre, g)[0] < 1.0:
                first_under = (it, spent)
        m2, m3 = mtre(points, truth, volume_pose(), centre, g)
        m2_start, _ = mtre(points, truth, start, centre, g)
        row = dict(trial=trial, mtre_projected_mm=m2, mtre_3d_mm=m3, start_mtre_projected_mm=m2_start,
                   success=m2 < 1.0, seconds=spent, iterations=args.iterations, final_ncc=loss.item(),
                   first_under_1mm=None if first_under is None else dict(iteration=first_under[0],
                                                                          seconds=first_under[1]))
        trials.append(row)
        last_wall = time.perf_counter() - wall
        save(args.json, dict(device=device_name(dev), case=args.case, partial=True, trials=trials))
        fu = "never" if first_under is None else f"at iteration {first_under[0]} ({first_under[1]:.2f} s)"
        print(f"trial {trial}: projected mTRE {m2_start:.2f} -> {m2:.3f} mm (3-D {m3:.2f}), {spent:.2f} s; "
              f"under 1 mm {fu}", flush=True)
    ok = sum(r["success"] for r in trials)
    med = lambda xs: float(np.median(xs)) if xs else None  # noqa: E731
    secs = [r["seconds"] for r in trials]
    to_1mm = [r["first_under_1mm"]["seconds"] for r in trials if r["first_under_1mm"]]
    summary = dict(success_rate=ok / max(1, len(trials)), successes=ok, trials=len(trials),
                   median_mtre_projected_mm=med([r["mtre_projected_mm"] for r in trials]),
                   median_mtre_3d_mm=med([r["mtre_3d_mm"] for r in trials]),
                   median_seconds=med(secs), p95_seconds=float(np.percentile(secs, 95)) if secs else None,
                   median_seconds_to_1mm=med(to_1mm), ms_per_iteration=1e3 * sum(secs) / max(1, len(trials) * args.iterations))
    s = summary
    to = "-" if s["median_seconds_to_1mm"] is None else f"{s['median_seconds_to_1mm']:.2f} s"
    print(f"DiffDRR registration, {name}, {det}^2, 1 view, offsets {args.deg:g} deg / {args.mm:g} mm, {len(trials)} trials: "
          f"success {100 * s['success_rate']:.0f}%, median projected mTRE {s['median_mtre_projected_mm']:.3f} mm, "
          f"median {s['median_seconds']:.2f} s (p95 {s['p95_seconds']:.2f} s) for {args.iterations} iterations, "
          f"{s['ms_per_iteration']:.1f} ms/iteration; median time to < 1 mm {to}", flush=True)
    if args.json:
        save(args.json, dict(device=device_name(dev), torch=torch.__version__, python=sys.version.split()[0],
                           case=args.case, volume=list(dims), volume_source=source, detector=det, offset_deg=args.deg, offset_mm=args.mm,
                           n_points=n_points, stand_ins=stubbed, summary=summary, trials=trials))
        print(f"wrote {args.json}")


def save(path, doc):
    """Writes `doc` as JSON (after each trial too: a run cut short keeps what it had)."""
    if path:
        with open(path + ".part", "w") as f:
            json.dump(doc, f, indent=1)
        os.replace(path + ".part", path)


if __name__ == "__main__":
    main()
