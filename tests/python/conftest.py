"""Fixtures of the Python package's tests: small scenes (a 2-core machine runs them in well
under two minutes), the built `drr` binary for the CLI comparisons, and MetaImage files
written by hand (so that reading one does not go through drr's own writer)."""
import os
import pathlib
import subprocess

import numpy as np
import pytest

import drr

ROOT = pathlib.Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def drr_bin():
    """The CLI built by `cargo build --release` (.ci/run builds it; DRR_BIN overrides)."""
    path = pathlib.Path(os.environ.get("DRR_BIN", ROOT / "target" / "release" / "drr"))
    if not path.is_file():
        pytest.fail(f"{path} is missing: run `cargo build --release` first (or set DRR_BIN)")
    return path


@pytest.fixture(scope="session")
def run_cli(drr_bin):
    def run(*args):
        p = subprocess.run([str(drr_bin), *map(str, args)], capture_output=True, text=True)
        assert p.returncode == 0, f"drr {' '.join(map(str, args))}\n{p.stderr}"
        return p
    return run


@pytest.fixture(scope="session")
def phantom():
    return drr.Volume.phantom((32, 32, 24))


@pytest.fixture(scope="session")
def renderer(phantom):
    """One OpenCL (PoCL) renderer of the small phantom, shared by the tests that only render."""
    r = drr.Renderer(phantom, max_detector=(64, 64))
    assert r.backend == "opencl", "these tests need an OpenCL runtime (PoCL)"
    yield r
    r.close()


def write_mha(path, array_zyx, spacing, origin, direction_rows):
    """A MetaImage written by hand: `array_zyx` as [z, y, x] C order (x fastest on disk, as the
    format stores it), `direction_rows` the 3x3 whose columns are the index axes' directions
    (MetaImage's TransformMatrix lists it column by column)."""
    types = {np.dtype("int16"): "MET_SHORT", np.dtype("uint16"): "MET_USHORT",
             np.dtype("float32"): "MET_FLOAT", np.dtype("float64"): "MET_DOUBLE"}
    a = np.ascontiguousarray(array_zyx)
    d = np.asarray(direction_rows, dtype=float)
    z, y, x = a.shape
    header = "\n".join([
        "ObjectType = Image",
        "NDims = 3",
        "BinaryData = True",
        "BinaryDataByteOrderMSB = False",
        f"TransformMatrix = {' '.join(repr(float(v)) for v in d.T.ravel())}",
        f"Offset = {' '.join(repr(float(v)) for v in origin)}",
        f"ElementSpacing = {' '.join(repr(float(v)) for v in spacing)}",
        f"DimSize = {x} {y} {z}",
        f"ElementType = {types[a.dtype]}",
        "ElementDataFile = LOCAL",
        "",
    ])
    with open(path, "wb") as f:
        f.write(header.encode())
        f.write(a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes())
