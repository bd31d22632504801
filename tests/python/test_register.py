"""drr.register: a pose recovered from DRRs rendered at a known pose (AP and lateral, jointly),
budgets and stage options passed through, the results' counts, and bad input named by the
keyword it came in."""
import json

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


@pytest.mark.parametrize("kwargs, error", [
    (dict(metric="ssd"), 'metric: "ssd" is none of'),
    (dict(stages=[{"optimizer": "cmaes", "sigmaa": 1.0}]), "stages[0]: unknown field `sigmaa`"),
    (dict(stages=[{"optimizer": "lbfgs"}]), 'stages[0].optimizer: "lbfgs" is none of'),
    (dict(stages=[{"optimizer": "cmaes", "level": 1}]),
     "stages[0].level: 1, but 1 renderer(s) were given"),
    (dict(initial_pose=(0, 0, 0, 0, 0, float("nan"))), "initial_pose: "),
    (dict(radius_mm=0.0), "radius_mm: 0 must be positive"),
    (dict(intensity="log"), 'intensity: "log" is none of'),
    (dict(masks=[np.ones((8, 8))]), "masks[0]"),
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
