"""The package renders what the CLI renders: the same scene through `drr render -o x.npy` and
through drr.Renderer gives the same float32 bits (same graph, same devices, same kernels)."""
import numpy as np
import pytest

import drr


def same_bits(a, b):
    assert a.shape == b.shape and a.dtype == b.dtype == np.float32
    assert np.array_equal(a.view(np.uint32), b.view(np.uint32)), f"max |diff| {np.abs(a - b).max()}"


def test_one_view_equals_cli(tmp_path, run_cli, phantom, renderer):
    out = tmp_path / "x.npy"
    run_cli("render", "--phantom", "32 32 24", "--dim", "24 40", "--gantry-angle", "30", "-o", out)
    cli = np.load(out)
    img = renderer.render(drr.ConeBeam(gantry_angle_deg=30, dim=(24, 40)))
    assert img.max() > 1.0, "the phantom is in view"
    same_bits(img, cli)


def test_sweep_with_pose_and_options_equals_cli(tmp_path, run_cli, phantom):
    out = tmp_path / "sweep.npy"
    run_cli("render", "--phantom", "32 32 24", "--dim", "20 28", "--sad", "800", "--sid", "1200",
            "--detector-size", "300 420", "--num-angles", "3", "--gantry-angle", "10",
            "--algorithm", "exact", "--exponential", "--pose", "5 -3 12 4 -6 2", "-o", out)
    cli = np.load(out)
    views = drr.ConeBeam(gantry_angle_deg=10, sad_mm=800, sid_mm=1200, dim=(20, 28),
                         detector_size_mm=(300, 420)).sweep(3)
    with drr.Renderer(phantom, algorithm="exact", exponential=True, max_detector=(20, 28)) as r:
        batch = r.render_batch(views, [(5, -3, 12, 4, -6, 2)])
        one = r.render(views[1], pose=(5, -3, 12, 4, -6, 2))
    assert cli.shape == (3, 20, 28)
    assert 0.0 < batch.min() and batch.max() <= 1.0, "transmitted fractions"
    same_bits(batch, cli)
    same_bits(one, cli[1])


def test_graph_file_equals_cli(tmp_path, run_cli, phantom):
    graph = tmp_path / "g.ron"
    graph.write_text("""(version: 1, nodes: {
        "split": Decompose(bricks_per_device: 2),
        "mu": PreFilter(ops: [HuToMu(mu_water_per_mm: 0.02)]),
        "march": RayMarch(model: Nearest, step_voxels: 0.7),
        "sum": Composite(on: Host),
    }, edges: [("split", "mu"), ("mu", "march"), ("march", "sum")])""")
    out = tmp_path / "g.npy"
    run_cli("render", graph, "--phantom", "32 32 24", "--dim", "16 16", "--gantry-angle", "90", "-o", out)
    with drr.Renderer(phantom, graph=graph) as r:
        same_bits(r.render(drr.ConeBeam(gantry_angle_deg=90, dim=(16, 16))), np.load(out))
    # The same graph as text.
    with drr.Renderer(phantom, graph=graph.read_text()) as r:
        same_bits(r.render(drr.ConeBeam(gantry_angle_deg=90, dim=(16, 16))), np.load(out))


def test_file_volume_equals_cli(tmp_path, run_cli):
    rng = np.random.default_rng(3)
    arr = rng.integers(-1000, 1500, size=(10, 12, 14)).astype(np.int16)
    path = tmp_path / "v.nrrd"
    vol = drr.Volume.from_numpy(arr, spacing_mm=(2.0, 2.5, 3.0), origin_mm=(-13, -14, -15))
    vol.write(path)
    out = tmp_path / "v.npy"
    run_cli("render", "-I", path, "--dim", "12 12", "--detector-size", "120 120", "-o", out)
    with drr.Renderer(drr.Volume.read(path)) as r:
        same_bits(r.render(drr.ConeBeam(dim=(12, 12), detector_size_mm=(120, 120))), np.load(out))
