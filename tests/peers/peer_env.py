"""What the Python peer scripts share: the import path, stand-ins for modules the peers import
at load time for features these scripts never call, drr's scenes as NumPy arrays, and drr's
view geometry turned into each peer's own camera so that every renderer traces the same rays.

The peers are set up as their docs say (DiffDRR: `DRR(subject, sdd, height, delx, ...)` and a
camera-to-world pose; nanodrr: `DRR.from_carm_intrinsics` and `rt_inv`, camera to world);
only their cameras are derived from drr's view (`view.geometry`: source, pixel (0, 0), pixel
steps in world mm) instead of from a C-arm's angles, and checked: `agreement()` compares
their images with drr's, pixel by pixel."""
import importlib
import math
import os
import sys
import types

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
# Wheels unpacked beside the scripts come first (PYTHONPATH may name another folder).
sys.path.insert(0, os.path.join(HERE, "py"))

# drr's HuToMu (graphs/default.ron, drr bench's register graph): mu = mu_water (1 + HU / 1000).
MU_WATER_PER_MM = 0.0194


def _stub(name, **attrs):
    """A module `name` whose attributes raise when used: it only lets an import succeed."""
    def unused(*_a, **_k):
        raise RuntimeError(f"{name} is a stand-in here (peer_env.py): not installed, and not needed")
    mod = types.ModuleType(name)
    mod.__path__ = []  # a package, so that submodules can be stubbed below it
    for a in attrs.get("names", ()):
        setattr(mod, a, type(a, (), {"__init__": unused}) if a[0].isupper() else unused)
    sys.modules[name] = mod
    parent, _, child = name.rpartition(".")
    if parent:
        setattr(sys.modules[parent], child, mod)
    return mod


def _missing(name):
    """True when `name` does not import (a torchvision built for another torch raises more
    than ImportError)."""
    try:
        importlib.import_module(name)
        return False
    except Exception:  # noqa: BLE001
        for m in [m for m in sys.modules if m == name or m.startswith(name + ".")]:
            del sys.modules[m]
        return True


def stub_unused():
    """Stand-ins for what DiffDRR and nanodrr import at load time for file readers (torchio),
    pose regression (timm), image metrics these scripts do not use (torchvision, kornia) and
    random test poses (scipy), where those are not installed. Returns the names stubbed."""
    stubbed = []
    wanted = {
        "torchio": ["Subject", "LabelMap", "ScalarImage"],
        "torchio.transforms": ["Resample"],
        "timm": ["create_model"],
        "torchvision": [],
        "torchvision.transforms": [],
        "torchvision.transforms.functional": ["gaussian_blur"],
        "kornia": [],
        "kornia.enhance": [],
        "kornia.enhance.histogram": ["marginal_pdf", "joint_pdf"],
        "scipy": [],
        "scipy.spatial": [],
        "scipy.spatial.transform": ["Rotation"],
    }
    roots = {n.split(".")[0] for n in wanted}
    for root in sorted(roots):
        if _missing(root):
            for name, names in wanted.items():
                if name.split(".")[0] == root:
                    _stub(name, names=names)
            stubbed.append(root)
    return stubbed


def pick_device(arg):
    """"cuda" where torch sees CUDA (or as asked), else "cpu"."""
    import torch

    if arg == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if arg == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: torch sees no CUDA device")
    return arg


def device_name(dev):
    import torch

    return torch.cuda.get_device_name(0) if dev == "cuda" else "cpu"


# ---------------------------------------------------------------------------------- scenes


def splitmix_noise_hu(n):
    """drr's CT-like noise (nodes/phantom.rs `ct_like`) of voxel indices 0..n (x fastest, as
    a [z, y, x] array flattens): splitmix64 of the index, its top 24 bits as a uniform in
    [-0.5, 0.5) times 30 HU, in float32 as drr computes it (so the sum is bit for bit drr's)."""
    out = np.empty(n, dtype=np.float32)
    step = 1 << 22
    with np.errstate(over="ignore"):
        for a in range(0, n, step):
            z = np.arange(a, min(n, a + step), dtype=np.uint64) + np.uint64(0x9E3779B97F4A7C15)
            z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
            z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
            z ^= z >> np.uint64(31)
            u = (z >> np.uint64(40)).astype(np.float32) / np.float32(1 << 24) - np.float32(0.5)
            out[a:a + len(z)] = u * np.float32(30.0)
    return out


def ct_like_hu(dims):
    """drr bench's CT-like volume (`drr bench --only register --register-cases ct`, and the
    registration section): drr's thorax phantom at `dims` (x, y, z) over a 340 x 340 mm field
    with 2.5 mm slices, centred on the world origin, plus drr's +-15 HU of hashed noise. Taken
    from `drr.Volume.ct_like` where this drr has it, and then checked voxel for voxel against
    this module's rebuild of it (the phantom from drr, the noise in NumPy), which older drr
    builds get instead. Returns (hu [z, y, x] float32, spacing_mm, origin_mm, centre_mm,
    how: "drr.Volume.ct_like, rebuilt equal" or "rebuilt ...")."""
    import drr

    v = drr.Volume.phantom(tuple(dims), extent_mm=(340.0, 340.0, 2.5 * dims[2]))
    hu = np.array(v.to_numpy(), dtype=np.float32)
    hu += splitmix_noise_hu(hu.size).reshape(hu.shape)
    how = "rebuilt in NumPy (this drr has no Volume.ct_like to check it against)"
    if hasattr(drr.Volume, "ct_like"):
        theirs = drr.Volume.ct_like(tuple(dims))
        same = np.array_equal(theirs.to_numpy(), hu) and tuple(theirs.spacing_mm) == tuple(v.spacing_mm) \
            and tuple(theirs.origin_mm) == tuple(v.origin_mm)
        if not same:
            raise SystemExit(f"peer_env.ct_like_hu{tuple(dims)}: the NumPy rebuild differs from drr.Volume.ct_like")
        hu = np.array(theirs.to_numpy(), dtype=np.float32)
        how = "drr.Volume.ct_like (the NumPy rebuild equal voxel for voxel)"
    return hu, tuple(v.spacing_mm), tuple(v.origin_mm), tuple(v.centre_mm), how


def ct_like(dims):
    """ct_like_hu as attenuation: (mu [z, y, x] float32 in 1/mm, spacing_mm, origin_mm)."""
    hu, sp, origin, _, _ = ct_like_hu(dims)
    return hu_to_mu(hu), sp, origin


def thorax(dims):
    """drr bench's register case volume: `drr.Volume.phantom(dims)` (phantom::thorax) as it is,
    in HU. Returns (hu [z, y, x] float32, spacing_mm, origin_mm, centre_mm)."""
    import drr

    v = drr.Volume.phantom(tuple(dims))
    return v.to_numpy().astype(np.float32), tuple(v.spacing_mm), tuple(v.origin_mm), tuple(v.centre_mm)


def hu_to_mu(hu):
    return np.maximum(0.0, MU_WATER_PER_MM * (1.0 + hu / 1000.0)).astype(np.float32)


def world_from_index(spacing, origin):
    """4x4 float64: voxel index (x, y, z), voxel centres at integers, to world mm (identity
    direction, as drr.Volume.from_numpy without `direction`)."""
    m = np.eye(4)
    m[0, 0], m[1, 1], m[2, 2] = spacing
    m[:3, 3] = origin
    return m


def rotation_xyz_deg(r):
    """drr's rotation (nodes/geometry.rs rotation_xyz_deg): about x, then y, then z."""
    a, b, c = (math.radians(v) for v in r)
    rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
    rz = np.array([[math.cos(c), -math.sin(c), 0], [math.sin(c), math.cos(c), 0], [0, 0, 1]])
    return rz @ ry @ rx


def world_from_volume(pose, centre_mm):
    """4x4 of drr's pose (rx, ry, rz deg, tx, ty, tz mm): rotation about the volume centre,
    then the translation (nodes/geometry.rs Pose::world_from_volume)."""
    m = np.eye(4)
    r = rotation_xyz_deg(pose[:3])
    c = np.asarray(centre_mm, dtype=float)
    m[:3, :3] = r
    m[:3, 3] = c - r @ c + np.asarray(pose[3:], dtype=float)
    return m


# ------------------------------------------------------------------------- cameras from drr


def _frame(g):
    s = np.array(g["source_mm"], dtype=float)
    p00 = np.array(g["detector_origin_mm"], dtype=float)
    u = np.array(g["u_mm"], dtype=float)
    v = np.array(g["v_mm"], dtype=float)
    rows, cols = g["rows"], g["cols"]
    centre = p00 + (cols - 1) / 2 * u + (rows - 1) / 2 * v
    return s, u, v, rows, cols, centre


def _camera_to_world(ex, ey, ez, s):
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = ex, ey, ez, s
    return m


def diffdrr_camera(g):
    """DiffDRR's camera for drr's cone-beam view geometry `g` (`view.geometry`): the
    camera-to-world 4x4 (its `RigidTransform` pose, with an identity `reorient`) and the DRR
    keyword arguments (sdd, height, width, delx, dely, x0, y0, reverse_x_axis). DiffDRR puts
    the source at the camera centre, pixel (i, j) at camera (delx (j - (W-1)/2) + x0,
    dely ((H-1)/2 - i) + y0, sdd) (diffdrr/detector.py), x mirrored with reverse_x_axis."""
    s, u, v, rows, cols, centre = _frame(g)
    delx, dely = float(np.linalg.norm(u)), float(np.linalg.norm(v))
    ex, ey = u / delx, -v / dely
    ez = np.cross(ex, ey)
    reverse = bool(np.dot(ez, centre - s) < 0)
    if reverse:  # a mirrored detector: DiffDRR's reverse_x_axis flips its columns
        ex, ez = -ex, -ez
    sdd = float(np.dot(centre - s, ez))
    off = centre - s - sdd * ez
    kw = dict(sdd=sdd, height=rows, width=cols, delx=delx, dely=dely,
              x0=float(np.dot(off, ex)), y0=float(np.dot(off, ey)), reverse_x_axis=reverse)
    return _camera_to_world(ex, ey, ez, s), kw


def nanodrr_camera(g):
    """nanodrr's camera for drr's view geometry `g`: `rt_inv` (camera to world, 4x4) and the
    arguments of `DRR.from_carm_intrinsics` (sdd, delx, dely, x0, y0, height, width). nanodrr
    puts pixel (i, j) at camera (delx (j + 0.5 - cx), dely (i + 0.5 - cy), sdd) with
    cx = x0 / delx + W / 2 (nanodrr/camera/intrinsics.py, nanodrr/drr/renderer.py); a mirrored
    detector gets a negative delx."""
    s, u, v, rows, cols, centre = _frame(g)
    delx, dely = float(np.linalg.norm(u)), float(np.linalg.norm(v))
    ex, ey = u / delx, v / dely
    ez = np.cross(ex, ey)
    if np.dot(ez, centre - s) < 0:
        ex, ez, delx = -ex, -ez, -delx
    sdd = float(np.dot(centre - s, ez))
    off = centre - s - sdd * ez
    # camera x of column j = delx (j - (W-1)/2) - x0 along ex (x0 moves the principal point).
    x0 = -float(np.dot(off, ex))
    y0 = -float(np.dot(off, ey))
    return _camera_to_world(ex, ey, ez, s), dict(sdd=sdd, delx=delx, dely=dely, x0=x0, y0=y0,
                                                 height=rows, width=cols)


def unit_step_samples(g, spacing, dims):
    """Samples per ray so that the longest chord through the volume's box steps at most one
    voxel of its smallest spacing: drr's trilinear `step 1` in the peers' terms (they spread
    n samples over each ray's part inside the volume)."""
    extent = [s * n for s, n in zip(spacing, dims)]
    return int(math.ceil(math.sqrt(sum(e * e for e in extent)) / min(spacing))) + 1


def agreement(a, b):
    """Largest pixel difference over the largest pixel value (both images, 2-D float)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return float(np.abs(a - b).max() / max(np.abs(a).max(), 1e-12))


def population(n, deg=5.0, mm=10.0, seed=0):
    """`n` nearby poses (rx, ry, rz, tx, ty, tz) within +-deg and +-mm, as drr bench's
    registration section draws them (its own generator: the same spread)."""
    rng = np.random.default_rng(seed)
    return [tuple(rng.uniform(-deg, deg, 3)) + tuple(rng.uniform(-mm, mm, 3)) for _ in range(n)]
