"""Conventions match the Rust API: a world point projects to the pixel its view's 3x4 matrix
predicts. One bright voxel ("impulse") in an empty volume, indexed [z, y, x]; the pixel that
P (x, y, z, 1) names must be among the brightest (a voxel covers one to three pixels here, so
several can tie) and the image's centroid within half a pixel of the projected point, for
every kind of view, posed or not."""
import numpy as np
import pytest

import drr

SPACING = (2.0, 2.0, 2.0)
ORIGIN = (-21.0, -15.0, -9.0)


def impulse(index_zyx, shape=(10, 16, 22)):
    a = np.zeros(shape, np.float32)
    a[index_zyx] = 0.5  # 1/mm
    return drr.Volume.from_numpy(a, SPACING, ORIGIN, units="mu")


def world_of(index_zyx):
    k, j, i = index_zyx
    return np.array(ORIGIN) + np.array(SPACING) * np.array([i, j, k])


def projected(view, point):
    """(row, col) from the matrix: (c w, r w, w) = P (x, y, z, 1)."""
    c, r, w = view.matrix @ np.append(point, 1.0)
    return r / w, c / w


def check_lands(img, view, point):
    assert img.max() > 0.5, f"{view}: the impulse is in view ({img.max()})"
    row, col = projected(view, point)
    at = img[int(round(row)), int(round(col))]
    assert at >= 0.95 * img.max(), f"{view}: pixel ({row:.2f}, {col:.2f}) holds {at}, max {img.max()}"
    rows, cols = np.mgrid[: img.shape[0], : img.shape[1]]
    centroid = ((img * rows).sum() / img.sum(), (img * cols).sum() / img.sum())
    assert np.hypot(centroid[0] - row, centroid[1] - col) < 0.5, (view, centroid, (row, col))


@pytest.fixture(scope="module")
def views():
    k = [[400.0, 0, 31.5], [0, 400.0, 23.5], [0, 0, 1]]
    # A camera 700 mm in front of the volume, looking along +y (posterior).
    r = [[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]
    t = [0.0, 0.0, 700.0]
    p = np.array(k) @ np.hstack([np.array(r), np.array(t)[:, None]])
    return [
        drr.ConeBeam(gantry_angle_deg=0, dim=(48, 64), detector_size_mm=(120, 160)),
        drr.ConeBeam(gantry_angle_deg=90, dim=(48, 64), detector_size_mm=(120, 160)),
        drr.ConeBeam(gantry_angle_deg=37, dim=(48, 64), detector_size_mm=(120, 160), vup=(0.2, 0, 1)),
        drr.Camera(k, r, t, dim=(48, 64)),
        drr.Matrix(p, dim=(48, 64)),
    ]


@pytest.mark.parametrize("index", [(4, 7, 10), (1, 12, 3), (8, 2, 19)])
def test_impulse_lands_where_the_matrix_says(views, index):
    vol = impulse(index)
    with drr.Renderer(vol, algorithm="exact", max_detector=(48, 64)) as r:
        for v in views:
            check_lands(r.render(v), v, world_of(index))


def test_pose_moves_the_point(views):
    index = (4, 7, 10)
    vol = impulse(index)
    pose = (0.0, 0.0, 90.0, 6.0, -4.0, 8.0)  # 90 degrees about z through the centre, then t
    c = np.array(vol.centre_mm)
    rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    moved = rz @ (world_of(index) - c) + c + np.array(pose[3:])
    with drr.Renderer(vol, algorithm="exact", max_detector=(48, 64)) as r:
        for v in views:
            check_lands(r.render(v, pose=pose), v, moved)
        batch = r.render_batch(views[1], [pose, (0, 0, 0, 0, 0, 0)])
        check_lands(batch[0], views[1], moved)
        check_lands(batch[1], views[1], world_of(index))


def test_unit_impulse_integrates_to_its_chord():
    # A parallel beam along x through one voxel of 0.5 / mm, 2 mm wide: line integral 1.0.
    vol = impulse((4, 7, 10))
    view = drr.ConeBeam(gantry_angle_deg=0, dim=(48, 64), detector_size_mm=(96, 128),
                        parallel=True, isocenter_mm=world_of((4, 7, 10)))
    with drr.Renderer(vol, algorithm="exact", max_detector=(48, 64)) as r:
        img = r.render(view)
    assert abs(img.max() - 1.0) < 1e-5 and abs(img.sum() - 1.0) < 1e-4
