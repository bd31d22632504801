"""drr.Volume: from_numpy equals reading the same volume from a file; which arrays are lent
(no copy) and which are converted; axis orders; to_numpy."""
import numpy as np
import pytest

import drr
from conftest import write_mha

# An oblique grid (rotated 20 degrees about z), anisotropic spacing, off-centre origin.
C, S = np.cos(np.radians(20)), np.sin(np.radians(20))
DIRECTION = [[C, -S, 0.0], [S, C, 0.0], [0.0, 0.0, 1.0]]
SPACING = (1.5, 2.0, 2.5)
ORIGIN = (-20.0, -12.5, -30.0)


def volume_array(dtype=np.int16, shape=(9, 11, 13)):
    rng = np.random.default_rng(7)
    return rng.integers(-1000, 2000, size=shape).astype(dtype)


def test_from_numpy_equals_the_file(tmp_path):
    arr = volume_array()
    path = tmp_path / "ct.mha"
    write_mha(path, arr, SPACING, ORIGIN, DIRECTION)
    read = drr.Volume.read(path)
    mine = drr.Volume.from_numpy(arr, spacing_mm=SPACING, origin_mm=ORIGIN, direction=DIRECTION)
    assert read.shape == mine.shape == arr.shape
    assert read.dims == mine.dims == (13, 11, 9)
    assert np.allclose(read.spacing_mm, SPACING) and read.spacing_mm == mine.spacing_mm
    assert np.allclose(read.origin_mm, mine.origin_mm, atol=1e-12)
    assert np.allclose(read.direction, mine.direction, atol=1e-12)
    assert np.allclose(read.direction, DIRECTION, atol=1e-12)
    assert np.allclose(read.centre_mm, mine.centre_mm, atol=1e-9)
    assert np.array_equal(read.to_numpy(), arr.astype(np.float32))
    assert np.array_equal(mine.to_numpy(), read.to_numpy())
    # And both render the same image, bit for bit.
    view = drr.ConeBeam(gantry_angle_deg=40, dim=(16, 16), detector_size_mm=(90, 90),
                        isocenter_mm=read.centre_mm)
    a = drr.Renderer(read, max_detector=(16, 16)).render(view)
    b = drr.Renderer(mine, max_detector=(16, 16)).render(view)
    assert a.max() > 0.5
    assert np.array_equal(a.view(np.uint32), b.view(np.uint32))


def test_simpleitk_direction_tuple_is_row_order():
    arr = volume_array(np.float32)
    flat = [v for row in DIRECTION for v in row]  # SimpleITK's GetDirection()
    a = drr.Volume.from_numpy(arr, SPACING, ORIGIN, direction=flat)
    b = drr.Volume.from_numpy(arr, SPACING, ORIGIN, direction=np.array(DIRECTION))
    assert np.allclose(a.direction, DIRECTION) and a.direction == b.direction


def test_float32_c_order_is_lent_not_copied():
    arr = volume_array(np.float32)
    v = drr.Volume.from_numpy(arr, SPACING)
    out = v.to_numpy()
    assert np.shares_memory(out, arr), "a C-contiguous float32 array is lent"
    assert not out.flags.writeable
    with pytest.raises(ValueError):
        out[0, 0, 0] = 1.0
    del arr  # the Volume keeps the array alive
    assert float(v.to_numpy().sum()) == float(out.sum())


def test_copy_true_and_conversions_copy_once():
    arr = volume_array(np.float32)
    assert not np.shares_memory(drr.Volume.from_numpy(arr, SPACING, copy=True).to_numpy(), arr)
    for dtype in (np.int8, np.uint8, np.int16, np.uint16, np.int32, np.int64, np.float64):
        a = volume_array(np.int64).clip(-100, 100).astype(dtype) if dtype in (np.int8, np.uint8) \
            else volume_array(dtype)
        v = drr.Volume.from_numpy(a, SPACING)
        assert not np.shares_memory(v.to_numpy(), a)
        assert np.array_equal(v.to_numpy(), a.astype(np.float32)), dtype
    # A strided float32 view is converted too (into C order).
    big = volume_array(np.float32, shape=(9, 11, 26))
    strided = big[:, :, ::2]
    v = drr.Volume.from_numpy(strided, SPACING)
    assert v.to_numpy().flags.c_contiguous and np.array_equal(v.to_numpy(), strided)
    assert not np.shares_memory(v.to_numpy(), big)


def test_nibabel_xyz_order():
    zyx = volume_array(np.float32)
    xyz = np.asfortranarray(zyx.T)  # nibabel's get_fdata(): [x, y, z], Fortran order
    v = drr.Volume.from_numpy(xyz, SPACING, axis_order="xyz")
    assert v.dims == xyz.shape and v.shape == zyx.shape
    assert np.array_equal(v.to_numpy(), zyx)
    assert np.shares_memory(v.to_numpy(), xyz), "a Fortran-order [x, y, z] array is lent"
    same = drr.Volume.from_numpy(xyz.T, SPACING)
    assert np.array_equal(same.to_numpy(), v.to_numpy())


def test_units_mu_renders_attenuation_as_is():
    # A 20 mm cube of water (mu 0.0194 / mm) given as HU 0 and as attenuation: same image.
    hu = np.full((20, 20, 20), -1000.0, np.float32)
    hu[5:15, 5:15, 5:15] = 0.0
    mu = np.where(hu > -1000, np.float32(0.0194), np.float32(0.0))
    kw = dict(spacing_mm=(2, 2, 2), origin_mm=(-19, -19, -19))
    view = drr.ConeBeam(dim=(8, 8), detector_size_mm=(60, 60), parallel=True)
    a = drr.Renderer(drr.Volume.from_numpy(hu, **kw), algorithm="exact").render(view)
    b = drr.Renderer(drr.Volume.from_numpy(mu, units="mu", **kw), algorithm="exact").render(view)
    assert drr.Volume.from_numpy(mu, units="mu", **kw).units == "mu"
    # Parallel rays along x through 20 mm of water: 20 * 0.0194 at the centre.
    assert abs(a[4, 4] - 20 * 0.0194) < 1e-5 and np.allclose(a, b, atol=1e-6)


def test_write_read_round_trip(tmp_path):
    arr = volume_array(np.float32)
    v = drr.Volume.from_numpy(arr, SPACING, ORIGIN, DIRECTION)
    for name in ("v.nrrd", "v.mha"):
        v.write(tmp_path / name)
        back = drr.Volume.read(tmp_path / name)
        assert np.array_equal(back.to_numpy(), arr)
        assert np.allclose(back.direction, DIRECTION) and np.allclose(back.origin_mm, ORIGIN)


def test_phantom():
    v = drr.Volume.phantom((16, 20, 12))
    assert v.dims == (16, 20, 12) and v.shape == (12, 20, 16) and v.units == "hu"
    assert np.allclose(v.centre_mm, 0.0, atol=1e-9)
    a = v.to_numpy()
    assert a.min() == -1000.0 and a.max() > 500.0, "air around, bone inside"


def test_phantom_in_a_larger_field_keeps_the_anatomy_in_mm():
    small = drr.Volume.phantom((40, 40, 33))
    big = drr.Volume.phantom((50, 50, 41), extent_mm=(500, 500, 410))  # the same voxel centres
    assert np.allclose(small.spacing_mm, (10, 10, 10)) and np.allclose(big.spacing_mm, (10, 10, 10))
    assert np.allclose(big.centre_mm, 0.0, atol=1e-9)
    # The same 10 mm voxels of the same body: the larger field adds only air around it.
    body = lambda v: int((v.to_numpy() > -500).sum())  # noqa: E731
    assert body(big) == body(small) > 1000
    assert (big.to_numpy() == -1000).mean() > (small.to_numpy() == -1000).mean()
