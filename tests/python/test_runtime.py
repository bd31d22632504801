"""The renderer as a long-lived object: 1,000 renders do not grow memory; several threads on
one renderer get the images one thread gets; the GIL is released while the devices work;
arrays out are NumPy's own (torch.from_numpy shares them); traces, profiles, devices."""
import json
import threading
import time

import numpy as np
import pytest

import drr


def rss_bytes():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096


def test_thousand_renders_do_not_grow_memory(renderer):
    view = drr.ConeBeam(gantry_angle_deg=20, dim=(64, 64))
    for _ in range(100):  # warm-up: allocator pools, recycled output buffers
        renderer.render(view)
    before = rss_bytes()
    for k in range(1000):
        img = renderer.render(view, pose=(k % 7, 0, 0, 0, 0, 0))
    grown = rss_bytes() - before
    # Each image is 16 KiB: a leak of one per render would add 16 MB. Allow 4 MB of noise
    # (the allocator's arenas, Python's own).
    assert grown < 4 << 20, f"resident memory grew by {grown / 2**20:.1f} MiB over 1,000 renders"
    assert img.shape == (64, 64)


def test_threads_share_one_renderer(renderer):
    views = drr.ConeBeam(dim=(32, 48)).sweep(8)
    serial = [renderer.render(v) for v in views]
    results, errors = {}, []

    def work(t):
        try:
            for rep in range(6):
                k = (t + rep) % len(views)
                results[(t, rep)] = (k, renderer.render(views[k]))
        except Exception as e:  # noqa: BLE001 (reported below)
            errors.append(e)

    threads = [threading.Thread(target=work, args=(t,)) for t in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    assert len(results) == 24
    for k, img in results.values():
        assert np.array_equal(img, serial[k])


def test_gil_is_released_while_rendering(phantom):
    # The CPU reference backend is slow: a batch of 48 views takes about 0.2 s here, long enough
    # to watch Python run beside it.
    with drr.Renderer(phantom, devices="reference", max_detector=(64, 64)) as r:
        assert r.backend == "reference"
        views = drr.ConeBeam(dim=(64, 64)).sweep(48)
        ticks = 0
        done = threading.Event()

        def render():
            r.render_batch(views)
            done.set()

        t = threading.Thread(target=render)
        start = time.perf_counter()
        t.start()
        while not done.is_set():
            ticks += 1
            time.sleep(0.001)
        t.join()
        took = time.perf_counter() - start
    assert took > 0.05, "the batch was long enough to tell"
    assert ticks > 10, f"the main thread ran {ticks} times in {took:.2f} s: the GIL was held"


def test_arrays_out_are_numpys_own(renderer):
    img = renderer.render(drr.ConeBeam(dim=(16, 24)))
    assert img.dtype == np.float32 and img.shape == (16, 24)
    assert img.flags.c_contiguous and img.flags.writeable and img.flags.aligned
    img[0, 0] = 1.0  # the caller's to change
    batch = renderer.render_batch(drr.ConeBeam(dim=(16, 24)).sweep(3))
    assert batch.shape == (3, 16, 24) and batch.flags.c_contiguous and batch.flags.writeable


def test_torch_from_numpy_shares_the_image(renderer):
    torch = pytest.importorskip("torch")  # not installed by .ci/run: too large for a CI venv
    batch = renderer.render_batch(drr.ConeBeam(dim=(16, 24)).sweep(3))
    t = torch.from_numpy(batch)
    assert t.data_ptr() == batch.ctypes.data, "torch.from_numpy shares the buffer"


def test_render_batch_broadcasts_a_view_over_poses(renderer):
    view = drr.ConeBeam(dim=(16, 16))
    poses = np.array([[0, 0, a, 0, 0, 0] for a in (0, 30, 60)], float)
    batch = renderer.render_batch(view, poses)
    for k in range(3):
        assert np.array_equal(batch[k], renderer.render(view, pose=poses[k]))
    assert not np.array_equal(batch[0], batch[1])


def test_render_batch_in_frames_of_max_batch_views_gives_the_renders_one_by_one(phantom):
    view = drr.ConeBeam(dim=(16, 20))
    poses = [(0, 0, a, 0, b, 0) for a, b in ((0, 0), (3, 1), (6, -2), (9, 0), (12, 4), (15, 1), (18, 0))]
    with drr.Renderer(phantom, max_batch=3) as r:
        assert r.max_batch == 3
        batch = r.render_batch(view, poses)  # frames of 3, 3 and 1 views
        assert "3 frame(s)" in r.profile(), "7 views in 3 frames"
        for k, pose in enumerate(poses):
            assert np.array_equal(batch[k], r.render(view, pose=pose)), f"pose {k}"
    assert not np.array_equal(batch[0], batch[1])


def test_trace_and_profile(tmp_path, renderer):
    renderer.render_batch(drr.ConeBeam(dim=(16, 16)).sweep(3))
    renderer.trace(tmp_path / "t.json")
    events = json.loads((tmp_path / "t.json").read_text())["traceEvents"]
    marches = [e for e in events if e.get("ph") == "X" and e.get("name", "").startswith("march")]
    assert len(marches) >= 3, "one march per frame at least"
    table = renderer.profile()
    assert "3 frame(s)" in table and "march" in table
    assert "cpu0" in renderer.plan and renderer.devices == ["cpu0"]


def test_write_image(tmp_path, renderer):
    img = renderer.render(drr.ConeBeam(dim=(16, 24)))
    assert "16-bit PNG" in drr.write_image(tmp_path / "a.png", img)
    assert (tmp_path / "a.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    drr.write_image(tmp_path / "a.npy", img)
    assert np.array_equal(np.load(tmp_path / "a.npy"), img)
    stack = np.stack([img, 2 * img])
    drr.write_image(tmp_path / "s.npy", stack)
    assert np.array_equal(np.load(tmp_path / "s.npy"), stack)
    drr.write_image(tmp_path / "s.png", stack)
    assert (tmp_path / "s0001.png").is_file()


def test_devices():
    listed = drr.devices(calibrate=False)
    assert listed and listed[0].index == 0 and listed[0].label == "cpu0"
    assert listed[0].memory_bytes > 0 and listed[0].rays_per_s is None
    ranked = drr.devices()
    assert all(d.rays_per_s and d.rays_per_s > 0 for d in ranked)


def test_the_example_renders_a_sweep(tmp_path):
    import subprocess
    import sys

    from conftest import ROOT

    script = ROOT / "nodes" / "python" / "examples" / "render_sweep.py"
    p = subprocess.run([sys.executable, str(script), "--views", "2", "--dim", "32", "-o", str(tmp_path / "s.png")],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "s0000.png").is_file() and (tmp_path / "s0001.png").is_file()
    assert "registered in" in p.stdout and "converged" in p.stdout, p.stdout
