"""Per-call overhead of the Python package against the Rust API, on the same renderer and scene.

What is compared, two ways:

1. Paired, per call: the wall time of `Renderer.render(view)` from Python minus the time the
   same call spent inside the Rust API (`Renderer::render_view_frame`, timed in Rust and read
   back as `Renderer._last_rust_s`). The difference is what the binding adds: reading the
   arguments, releasing and retaking the GIL, the renderer's lock, keeping the frame for
   trace()/profile(), wrapping the image (no copy) as a NumPy array. Pairing each call with
   itself keeps the render's own variation (large on a loaded machine) out of the figure.
2. Loops: `render` in a Python loop against `Renderer::render_view_frame` in a Rust loop on the
   same renderer (`Renderer._rust_loop`), rounds alternating; medians per call. This one
   includes the machine's noise, so it only confirms (1) where the load is low.

    python nodes/python/examples/bench_overhead.py            # 64^2 and 512^2 detectors
    python nodes/python/examples/bench_overhead.py --calls 50 --rounds 3

Goal (issue 20): <= 20 us per call, and <= 5% of a 512^2 render.
"""
import argparse
import json
import os
import platform
import statistics
import time

import drr


def py_loop(r, view, n):
    """Wall seconds of each call, and each call's wall minus its time in the Rust API."""
    wall, added = [], []
    for _ in range(n):
        t = time.perf_counter()
        img = r.render(view)
        dt = time.perf_counter() - t
        # Freed outside the timed span, as the Rust loop drops its image after timing.
        del img
        wall.append(dt)
        added.append(dt - r._last_rust_s)
    return wall, added


def measure(name, volume_dims, dim, calls, rounds, devices):
    vol = drr.Volume.phantom(volume_dims)
    with drr.Renderer(vol, devices=devices, max_detector=dim) as r:
        view = drr.ConeBeam(gantry_angle_deg=30, dim=dim)
        for _ in range(5):  # kernel builds, first-touch of buffers
            r.render(view)
        rust, py, added = [], [], []
        for _ in range(rounds):
            rust += r._rust_loop(view, calls)
            w, a = py_loop(r, view, calls)
            py += w
            added += a
        rm, pm, am = statistics.median(rust), statistics.median(py), statistics.median(added)
        q = statistics.quantiles(added, n=10)
        print(f"{name}: phantom {volume_dims}, detector {dim[0]}x{dim[1]}, {r.backend} {r.devices}, "
              f"{rounds} x {calls} calls each")
        print(f"  paired: the binding adds {am * 1e6:.1f} us/call (median; 10%-90% {q[0] * 1e6:.1f}"
              f"-{q[-1] * 1e6:.1f} us) = {100 * am / pm:.3f}% of the call")
        print(f"  loops:  Rust median {rm * 1e6:.1f} us/call (min {min(rust) * 1e6:.1f}), Python median "
              f"{pm * 1e6:.1f} (min {min(py) * 1e6:.1f}): difference {(pm - rm) * 1e6:.1f} us "
              f"({100 * (pm - rm) / rm:+.2f}%)")
        return dict(case=name, volume=list(volume_dims), detector=list(dim), backend=r.backend,
                    devices=r.devices, calls=rounds * calls, added_us_median=am * 1e6,
                    added_us_p10=q[0] * 1e6, added_us_p90=q[-1] * 1e6, added_percent=100 * am / pm,
                    rust_us_median=rm * 1e6, python_us_median=pm * 1e6)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--devices", default="all")
    ap.add_argument("--json", help="write the results here")
    a = ap.parse_args(argv)
    print(f"drr {drr.__version__}, Python {platform.python_version()}, {platform.machine()}, "
          f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f} (1 min) at start, "
          f"{time.strftime('%Y-%m-%d %H:%M')}")
    for d in drr.devices(calibrate=False):
        print(f"  device {d.label}: {d.name} ({d.platform})")
    load = os.getloadavg()[0]
    cases = [("small", (32, 32, 24), (64, 64), a.calls),
             # A 512^2 image of a tiny volume: the image's size without a long render (which
             # leaves the interpreter's code and data out of the caches when the call returns).
             ("512^2, tiny volume", (8, 8, 8), (512, 512), a.calls),
             ("512^2", (128, 128, 96), (512, 512), max(10, a.calls // 20))]
    rows = []
    for name, dims, dim, calls in cases:
        rows.append(measure(name, dims, dim, calls, a.rounds, a.devices))
        if a.json:  # after each case: a run cut short keeps what it had
            with open(a.json, "w") as f:
                json.dump(dict(drr=drr.__version__, python=platform.python_version(), cpus=os.cpu_count(),
                               load_1min=[load, os.getloadavg()[0]], rows=rows), f, indent=1)
    print(f"load {os.getloadavg()[0]:.2f} (1 min) at the end")


if __name__ == "__main__":
    main()
