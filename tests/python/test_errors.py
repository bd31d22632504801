"""Every error type: drr.GraphError (a ValueError with path, line, column), ValueError naming
the field, OSError/FileNotFoundError for files, drr.RenderError for run failures,
NotImplementedError for the registration slot. Messages are the CLI's."""
import os
import subprocess
import sys

import numpy as np
import pytest

import drr


def test_graph_error_from_text_has_line_and_column(phantom):
    text = '(version: 1,\n nodes: {\n  "split": Decompose(),\n  "march": RayMarsh(),\n }, edges: [])'
    with pytest.raises(drr.GraphError) as e:
        drr.Renderer(phantom, graph=text)
    assert isinstance(e.value, ValueError)
    assert (e.value.path, e.value.line, e.value.column) == ("<graph text>", 4, 12)
    assert "RayMarsh" in str(e.value) and "RayMarch" in str(e.value), "the hint names the variant"
    assert e.value.problems[0][:2] == (4, 12)


def test_graph_error_from_a_file_lists_every_problem(tmp_path, phantom):
    path = tmp_path / "bad.ron"
    path.write_text('(version: 1, nodes: {"split": Decompose(), "m": RayMarch()},\n'
                    ' edges: [("split", "nowhere"), ("m", "split"), ("split", "m")])')
    with pytest.raises(drr.GraphError) as e:
        drr.Renderer(phantom, graph=path)
    assert e.value.path == str(path) and (e.value.line, e.value.column) == e.value.problems[0][:2]
    assert len(e.value.problems) == 3 and "nowhere" in str(e.value)
    assert str(e.value).startswith(f"{path}:{e.value.line}:{e.value.column}: ")


def test_graph_error_class_attributes_exist():
    e = drr.GraphError("raised from Python")
    assert e.line is None and e.column is None and e.path is None and e.problems == []


def test_missing_files_are_file_not_found(tmp_path, phantom):
    with pytest.raises(FileNotFoundError) as e:
        drr.Volume.read(tmp_path / "nope.nii.gz")
    assert e.value.filename == str(tmp_path / "nope.nii.gz")
    with pytest.raises(FileNotFoundError):
        drr.Renderer(phantom, graph=tmp_path / "nope.ron")
    with pytest.raises(FileNotFoundError):
        drr.write_image(tmp_path / "no" / "dir.png", np.ones((4, 4), np.float32))


def test_unreadable_files_are_os_or_value_errors(tmp_path):
    d = tmp_path / "dir.nii"
    d.mkdir()  # a directory is read as a DICOM series: it has no slices
    with pytest.raises((OSError, ValueError)):
        drr.Volume.read(d)
    bad = tmp_path / "bad.mha"
    bad.write_text("ObjectType = Image\nNDims = 3\nDimSize = 2 2\nElementType = MET_SHORT\nElementDataFile = LOCAL\n")
    with pytest.raises(ValueError, match="DimSize"):
        drr.Volume.read(bad)
    png = tmp_path / "x.png"
    png.write_bytes(b"x")
    with pytest.raises(ValueError, match="unknown volume format"):
        drr.Volume.read(png)


@pytest.mark.parametrize("make, field", [
    (lambda: drr.ConeBeam(sad_mm=-5), "sad_mm"),
    (lambda: drr.ConeBeam(sid_mm=float("nan")), "sid_mm"),
    (lambda: drr.ConeBeam(detector_size_mm=(0, 10)), "detector_size_mm"),
    (lambda: drr.ConeBeam(dim=(0, 4)), "dim"),
    (lambda: drr.ConeBeam(isocenter_mm=(0, 0)), "isocenter_mm"),
    (lambda: drr.ConeBeam(vup=(1, 0, 0), nrm=(1, 0, 0)), "vup"),
    (lambda: drr.Camera(np.eye(3), np.eye(3), (0, 0, 1), dim=(4, 4), sid_mm=-1), "sid_mm"),
    (lambda: drr.Matrix(np.zeros((2, 4)), dim=(4, 4)), "P"),
    (lambda: drr.Volume.from_numpy(np.zeros((2, 2, 2), np.float32), (1, -1, 1)), "spacing_mm"),
    (lambda: drr.Volume.from_numpy(np.zeros((2, 2, 2), np.float32), (1, 1)), "spacing_mm"),
    (lambda: drr.Volume.from_numpy(np.zeros((2, 2), np.float32), (1, 1, 1)), "array"),
    (lambda: drr.Volume.from_numpy(np.full((2, 2, 2), np.nan, np.float32), (1, 1, 1)), "data"),
    (lambda: drr.Volume.from_numpy(np.zeros((2, 2, 2)), (1, 1, 1), direction=np.zeros((3, 3))), "direction"),
    (lambda: drr.Volume.from_numpy(np.zeros((2, 2, 2)), (1, 1, 1), units="kev"), "units"),
    (lambda: drr.Volume.from_numpy(np.zeros((2, 2, 2)), (1, 1, 1), axis_order="yxz"), "axis_order"),
    (lambda: drr.Volume.phantom((0, 4, 4)), "dims"),
    (lambda: drr.Volume.phantom((4, 4, 4), extent_mm=(100, -1, 100)), r"extent_mm\[1\]"),
    (lambda: drr.Volume.phantom((4, 4, 4), extent_mm=(100, 100)), "extent_mm"),
])
def test_bad_values_are_value_errors_naming_the_field(make, field):
    with pytest.raises(ValueError, match=field):
        make()


def test_bad_renderer_arguments(phantom, renderer):
    for kw, field in [(dict(algorithm="siddon"), "algorithm"), (dict(step=0.0), "step"),
                      (dict(devices="no-such-device"), "no-such-device"),
                      (dict(max_detector=(0, 8)), "max_detector"), (dict(max_batch=0), "max_batch")]:
        with pytest.raises(ValueError, match=field):
            drr.Renderer(phantom, **kw)
    view = drr.ConeBeam(dim=(8, 8))
    with pytest.raises(ValueError, match="pose"):
        renderer.render(view, pose=(0, 0, 0, 1, 2))
    with pytest.raises(ValueError, match="pose"):
        renderer.render(view, pose=(0, 0, float("inf"), 0, 0, 0))
    with pytest.raises(ValueError, match="max_detector"):
        renderer.render(drr.ConeBeam(dim=(65, 8)))
    with pytest.raises(ValueError, match="one detector size"):
        renderer.render_batch([view, drr.ConeBeam(dim=(8, 9))])
    with pytest.raises(ValueError, match="as many"):
        renderer.render_batch([view, view], [(0,) * 6] * 3)
    with pytest.raises(TypeError, match="view"):
        renderer.render("AP")
    with pytest.raises(TypeError, match="dtype"):
        drr.Volume.from_numpy(np.zeros((2, 2, 2), complex), (1, 1, 1))


def test_closed_renderer_is_a_render_error(phantom):
    with drr.Renderer(phantom, devices="reference", max_detector=(8, 8)) as r:
        assert r.render(drr.ConeBeam(dim=(8, 8))).shape == (8, 8)
    with pytest.raises(drr.RenderError, match="closed"):
        r.render(drr.ConeBeam(dim=(8, 8)))


def run_with_fault(fault, code):
    env = dict(os.environ, DRR_FAULT=fault)
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)


RENDER = """
import drr
try:
    r = drr.Renderer(drr.Volume.phantom((16, 16, 12)), max_detector=(8, 8))
    r.render(drr.ConeBeam(dim=(8, 8)))
except drr.RenderError as e:
    print("RenderError:", e)
"""


def test_run_failures_are_render_errors():
    # The executor is opened once per process, so the injected faults run in a child.
    p = run_with_fault("device=0,kernel=march,after=0", RENDER)
    assert p.returncode == 0 and "RenderError: march[0] on cpu0" in p.stdout, p.stdout + p.stderr
    p = run_with_fault("device=0,lost,after=3", RENDER)
    assert "RenderError: no device left to render on: cpu0 was lost" in p.stdout, p.stdout + p.stderr
    p = run_with_fault("bogus", "import drr\ntry:\n drr.Renderer(drr.Volume.phantom((8, 8, 8)))\n"
                       "except ValueError as e:\n print('ValueError:', e)")
    assert "ValueError: DRR_FAULT fault `bogus`" in p.stdout, p.stdout + p.stderr


def test_what_rendering_works_around_is_a_runtime_warning():
    # Device 0 is lost after 12 ray marches (the calibration's and the first frames'): the
    # bricks are re-planned on device 1 and rendering goes on, with a warning.
    code = """
import warnings, numpy as np, drr
view = drr.ConeBeam(dim=(16, 16))
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    r = drr.Renderer(drr.Volume.phantom((32, 32, 24)), max_detector=(16, 16))
    images = [r.render(view) for _ in range(12)]
lost = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
assert any("cpu0 was lost" in m and "re-planned on cpu1" in m for m in lost), lost
assert r.devices == ["cpu1"], r.devices
assert all(np.allclose(i, images[-1], rtol=1e-5, atol=1e-5) for i in images)
assert images[-1].max() > 1.0
print("ok")
"""
    env = dict(os.environ, POCL_DEVICES="pthread pthread", DRR_FAULT="device=0,lost,kernel=march,after=12")
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert p.returncode == 0 and p.stdout.strip() == "ok", p.stdout + p.stderr
