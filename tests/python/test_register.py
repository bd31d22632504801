"""drr.register: a pose recovered from DRRs rendered at a known pose (AP and lateral, jointly),
masks that keep burnt-in marks out of the search, the volume pyramid, budgets and stage options
passed through, the results' counts, and bad input named by the keyword it came in."""
import json
import pathlib
import sys

import numpy as np
import pytest

import drr

TRUTH = (2.0, -1.5, 3.0, 4.0, -12.0, 5.0)  # degrees, then mm


@pytest.fixture(scope="module")
def scene():
    vol = drr.Volume.phantom((64, 64, 48))
    r = drr.Renderer(vol, algorithm="trilinear", step=1.0, max_detector=(64, 64))
    # AP (source anterior) and lateral (source on the left): 300 mm at the isocentre.
    views = [drr.ConeBeam(gantry_angle_deg=g, dim=(64, 64), detector_size_mm=(450, 450),
                          isocenter_mm=vol.centre_mm) for g in (90, 0)]
    targets = r.render_batch(views, [TRUTH, TRUTH])
    yield r, views, targets
    r.close()


def test_two_views_recover_the_pose(scene):
    r, views, targets = scene
    res = drr.register(r, targets, views, metric="ncc")
    rot = np.subtract(res.pose[:3], TRUTH[:3])
    trans = np.subtract(res.pose[3:], TRUTH[3:])
    assert res.converged, res.stop
    assert np.abs(rot).max() < 0.3, rot
    assert np.abs(trans).max() < 0.5, trans
    assert res.metric > 0.999 > res.initial_metric
    # Two targets: two images per pose; each stage's counts add up.
    assert res.renders == 2 * res.evaluations
    assert res.evaluations == sum(s["evaluations"] for s in res.stages)
    assert [s["optimizer"] for s in res.stages] == ["cmaes", "nelder-mead"]
    out = json.loads(res.to_json())
    assert out["format"] == "drr registration 1"
    assert out["pose"] == pytest.approx(list(res.pose))
    # The found pose renders what the targets show.
    again = r.render_batch(views, [res.pose, res.pose])
    assert np.abs(again - targets).max() < 0.05 * targets.max()


def test_a_spent_budget_is_reported_not_converged(scene):
    r, views, targets = scene
    stages = [{"optimizer": "cmaes", "population": 6, "sigma": 2.0, "max_evaluations": 13}]
    res = drr.register(r, targets[0], views[0], stages=stages, initial_pose=(1, 0, 0, 0, 0, 0))
    assert not res.converged
    assert res.stop == "not converged: the evaluation budget ran out"
    # The check of the initial pose, then two generations of 6.
    assert (res.evaluations, res.renders) == (13, 13)
    assert res.stages[0]["iterations"] == 2


def test_files_and_masks_are_targets_too(scene, tmp_path):
    r, views, targets = scene
    path = tmp_path / "ap.npy"
    np.save(path, targets[0])
    keep = np.ones((64, 64), dtype=bool)
    keep[:, :8] = False  # a collimator edge
    stages = [{"optimizer": "nelder-mead", "step": 0.5, "max_evaluations": 60}]
    from_file = drr.register(r, path, views[0], masks=keep, stages=stages)
    from_array = drr.register(r, targets[0], views[0], masks=[keep], stages=stages)
    assert from_file.pose == from_array.pose  # a .npy is read as stored
    assert from_file.metric > from_file.initial_metric


def pose_error(pose):
    """(largest rotation error in degrees, largest translation error in mm) against TRUTH."""
    d = np.subtract(pose, TRUTH)
    return np.abs(d[:3]).max(), np.abs(d[3:]).max()


def burnt_in(targets):
    """The targets with a bright box (burnt-in text: three times the image's brightest pixel)
    in the upper left, and masks (bool) that leave it out."""
    marked, masks = targets.copy(), []
    for t in marked:
        t[6:22, 4:30] = 3.0 * t.max()
        keep = np.ones(t.shape, dtype=bool)
        keep[6:22, 4:30] = False
        masks.append(keep)
    return marked, masks


def test_a_mask_keeps_burnt_in_text_from_pulling_the_pose_off(scene):
    r, views, targets = scene
    marked, masks = burnt_in(targets)
    start = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # 3 degrees and 12 mm from TRUTH at most
    found = drr.register(r, marked, views, masks=masks, metric="ncc", initial_pose=start)
    rot, mm = pose_error(found.pose)
    assert rot < 0.3 and mm < 0.5, found
    # Without the masks the box pulls the search away (so the masks are what made it work).
    pulled = drr.register(r, marked, views, metric="ncc", initial_pose=start)
    rot, mm = pose_error(pulled.pose)
    assert rot > 1.0 or mm > 2.0, pulled


def test_masked_pixels_and_the_border_take_no_part(scene):
    r, views, targets = scene
    marked, masks = burnt_in(targets[:1])
    marked[0][:, :3] = marked[0][:, -3:] = 5.0 * targets[0].max()  # a hot collimator edge
    stages = [{"optimizer": "nelder-mead", "step": 0.5, "max_evaluations": 40}]
    for metric in ("ncc", "gradncc", "mncc", "mi"):
        run = lambda t, m: drr.register(r, t, views[0], masks=m, mask_border=3, metric=metric,  # noqa: E731
                                        stages=stages).pose
        # uint8 0/255 weighs as bool: value over the mask's largest.
        as_u8 = [masks[0].astype(np.uint8) * 255]
        assert run(marked[0], masks) == run(targets[0], as_u8), metric


def test_a_volume_pyramid_registers_two_views(scene):
    r, views, targets = scene
    res = drr.register(r, targets, views, metric="ncc", pyramid=[2, 1])
    # CMA-ES on the volume halved (level 1: factors 1 and 2, finest first), Nelder-Mead on the
    # full one.
    assert [s["level"] for s in res.stages] == [1, 0]
    rot, mm = pose_error(res.pose)
    assert res.converged, res.stop
    assert rot < 0.3 and mm < 0.5, res
    # The CLI's form is the same pyramid.
    stages = [{"optimizer": "cmaes", "population": 6, "max_evaluations": 25},
              {"optimizer": "nelder-mead", "max_evaluations": 20}]
    a = drr.register(r, targets[0], views[0], stages=stages, pyramid="4, 2")
    b = drr.register(r, targets[0], views[0], stages=stages, pyramid=(4, 2))
    assert a.pose == b.pose and [s["level"] for s in a.stages] == [1, 0]
    # Factor 1 is the renderer itself; factor 4 renders another (coarser) volume.
    one = stages[:1]
    full = drr.register(r, targets[0], views[0], stages=one)
    assert drr.register(r, targets[0], views[0], stages=one, pyramid=[1]).pose == full.pose
    assert drr.register(r, targets[0], views[0], stages=one, pyramid=[4]).metric != full.metric


@pytest.mark.parametrize("kwargs, error", [
    (dict(metric="ssd"), 'metric: "ssd" is none of'),
    (dict(stages=[{"optimizer": "cmaes", "sigmaa": 1.0}]), "stages[0]: unknown field `sigmaa`"),
    (dict(stages=[{"optimizer": "lbfgs"}]), 'stages[0].optimizer: "lbfgs" is none of'),
    (dict(stages=[{"optimizer": "cmaes", "level": 1}]),
     "stages[0].level: 1, but 1 renderer(s) were given"),
    (dict(initial_pose=(0, 0, 0, 0, 0, float("nan"))), "initial_pose: "),
    (dict(radius_mm=0.0), "radius_mm: 0 must be positive"),
    (dict(intensity="log"), 'intensity: "log" is none of'),
    (dict(masks=[np.ones((8, 8))]), "masks[0]: 8x8 pixels, its target targets[0] is 64x64"),
    (dict(masks=np.zeros((64, 64), dtype=bool)), "masks[0]: needs finite values and some above 0"),
    (dict(masks=[np.full((64, 64), np.nan)]), "masks[0]: needs finite values"),
    (dict(mask_border=32), "mask_border: 32 leaves no pixel of the 64x64 target targets[0]"),
    (dict(pyramid=[2]), "pyramid: 1 factor(s) for 2 stage(s); give one per stage"),
    (dict(pyramid=[0, 1]), "pyramid: 0: a volume factor is 1 to 16"),
    (dict(pyramid="2,x"), "pyramid: 2,x is not a sequence of whole numbers"),
    (dict(pyramid=[]), "pyramid: names no factor"),
    (dict(pyramid=[2, 1], stages=[{"optimizer": "cmaes", "level": 0}]),
     "pyramid: makes the levels from one renderer"),
])
def test_bad_input_names_the_keyword(scene, kwargs, error):
    r, views, targets = scene
    with pytest.raises(ValueError) as e:
        drr.register(r, targets[0], views[0], **kwargs)
    assert error in str(e.value)


def test_targets_views_and_renderers_must_agree(scene):
    r, views, targets = scene
    with pytest.raises(ValueError, match="2 targets and 1 views"):
        drr.register(r, targets, views[0])
    with pytest.raises(ValueError, match=r"targets\[0\] is 32x64 pixels but its projection's"):
        drr.register(r, targets[0][:32], views[0])
    with pytest.raises(ValueError, match=r"targets\[0\]: .*constant"):
        drr.register(r, np.zeros((64, 64)), views[0])
    with pytest.raises(ValueError, match="the same renderer twice"):
        drr.register([r, r], targets[0], views[0])
    big = drr.ConeBeam(dim=(128, 128))
    with pytest.raises(ValueError, match=r"larger than renderer\[0\]'s max_detector"):
        drr.register(r, np.ones((128, 128)), big)
    with pytest.raises(FileNotFoundError):
        drr.register(r, "no/such/xray.png", views[0])
    # The volume out of view: the DRR at the initial pose is empty where the target is not.
    with pytest.raises(ValueError, match="initial_pose: the DRR of targets"):
        drr.register(r, targets[0], views[0], initial_pose=(0, 0, 0, 2000, 0, 0))


def test_a_closed_renderer_is_a_render_error(phantom):
    r = drr.Renderer(phantom, max_detector=(16, 16))
    r.close()
    with pytest.raises(drr.RenderError, match="closed"):
        drr.register(r, np.random.default_rng(0).random((16, 16)), drr.ConeBeam(dim=(16, 16)))


def test_the_peers_ct_like_volume_is_drr_benchs():
    # tests/peers/diffdrr_register.py --case ct registers drr bench's CT-like volume; on a GPU
    # machine whose drr module predates Volume.ct_like, peer_env rebuilds it in NumPy.
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "peers"))
    import peer_env

    dims = (40, 36, 11)  # x, y, z: unequal, so that an axis order mix-up shows
    ours = drr.Volume.ct_like(dims)
    clean = drr.Volume.phantom(dims, extent_mm=(340.0, 340.0, 27.5)).to_numpy()
    rebuilt = clean + peer_env.splitmix_noise_hu(clean.size).reshape(clean.shape)
    assert np.array_equal(ours.to_numpy(), rebuilt)
    noise = ours.to_numpy() - clean
    assert 14.0 < np.abs(noise).max() <= 15.0 and abs(noise.mean()) < 0.5
    assert ours.spacing_mm == pytest.approx((8.5, 340.0 / 36, 2.5))
    hu, _, _, _, how = peer_env.ct_like_hu(dims)
    assert how.startswith("drr.Volume.ct_like") and np.array_equal(hu, rebuilt)
