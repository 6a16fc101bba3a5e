import numpy as np
import pytest

from recon.core.checks import ShapeError
from recon.pipeline import ReconstructionConfig, reconstruct, sky_mask
from recon.testing.example import example_scene
from recon.testing.quality import mesh_fscore
from recon.testing.synthetic import tilt_normals


@pytest.fixture(scope="module", params=["room", "floor", "object"])
def scene(request):
    return example_scene(192, 144, scene=request.param)


def test_exact_cues_fscore_at_least_095(scene):
    result = reconstruct(
        scene.image,
        depth=scene.depth_true,
        normal=scene.normals_cv,
        intrinsics=scene.intrinsics,
        config=ReconstructionConfig(domain=scene.domain, depth_kind="metric"),
    )
    assert result.camera_source == "given" and result.fit is None
    assert mesh_fscore(result.mesh, result.depth, scene.depth_true, scene.intrinsics, samples=30_000).fscore >= 0.95


def test_degraded_cues_fscore_at_least_080_and_better_than_naive(scene):
    from recon.core.camera import Intrinsics
    from recon.core.mesh import depth_to_mesh

    noisy = tilt_normals(scene.normals_cv.astype(np.float64), 3.0, seed=1).astype(np.float32)
    noisy[~np.isfinite(scene.depth_true)] = 0
    result = reconstruct(
        scene.image, depth=scene.depth_affine, normal=noisy, config=ReconstructionConfig(domain=scene.domain)
    )
    assert result.camera_source == "estimated"
    ours = mesh_fscore(result.mesh, result.depth, scene.depth_true, scene.intrinsics, samples=30_000).fscore
    naive_depth = scene.depth_affine.astype(np.float64)
    naive = depth_to_mesh(naive_depth, Intrinsics.from_focal(192, 144, 500.0))
    baseline = mesh_fscore(naive, naive_depth, scene.depth_true, scene.intrinsics, samples=30_000).fscore
    assert ours >= 0.80 and ours > baseline + 0.3


def test_sky_is_removed_for_outdoor_scenes_only():
    scene = example_scene(96, 72, scene="floor")
    depth = scene.depth_affine.copy()
    normals = scene.normals_cv.copy()
    depth[:10] = 1.0
    normals[:10] = (0, 0, -1)  # GeoWizard's sky: far, facing the camera
    outdoor = reconstruct(scene.image, depth=depth, normal=normals, config=ReconstructionConfig(domain="outdoor"))
    assert not outdoor.mask[:10].any() and outdoor.mask[20:].any()
    kept = reconstruct(
        scene.image, depth=depth, normal=normals, config=ReconstructionConfig(domain="outdoor", keep_background=True)
    )
    assert kept.mask[:10].all()
    assert sky_mask(depth, normals, ReconstructionConfig())[:10].all()


def test_alpha_channel_is_the_mask():
    scene = example_scene(64, 48, scene="object")
    rgba = np.concatenate([scene.image, np.zeros((48, 64, 1), np.uint8)], axis=2)
    rgba[10:40, 10:50, 3] = 255
    result = reconstruct(
        rgba, depth=scene.depth_affine, normal=scene.normals_cv, config=ReconstructionConfig(domain="object")
    )
    assert not result.mask[:10].any() and result.mask[10:40, 10:50].any()


def test_mismatched_cue_sizes_fail_before_any_work():
    scene = example_scene(64, 48)
    with pytest.raises(ShapeError, match="depth is 32x48 but the image is 64x48"):
        reconstruct(scene.image, depth=scene.depth_affine[:, :32], normal=scene.normals_cv)


@pytest.mark.slow
def test_crab_sample_reconstructs():
    from recon.core.conventions import convert_normals
    from tests.conftest import shared_path

    folder = shared_path("geowizard_samples", "crab")
    normal = convert_normals(np.load(folder / "normal_pred.npy"), "geowizard", "opencv")
    result = reconstruct(
        folder / "mask.png",
        depth=np.load(folder / "depth_pred.npy"),
        normal=normal,
        config=ReconstructionConfig(domain="object"),
    )
    assert result.mask.sum() > 80_000 and len(result.mesh.faces) > 100_000
    assert np.isfinite(result.mesh.vertices).all() and result.mesh.colors is not None
    assert 40 < result.intrinsics.fov_x_deg < 110


def test_sky_specks_switch_sides():
    depth = np.full((72, 96), 0.5)
    normals = np.broadcast_to(np.array([0.0, -0.6, -0.8]), (72, 96, 3)).copy()  # a floor: never sky
    depth[:20], normals[:20] = 1.0, (0, 0, -1)  # the sky: far, facing the camera
    depth[5:7, 40:42] = 0.5  # two-by-two specks of "scene" in the sky ...
    depth[50:52, 30:32], normals[50:52, 30:32] = 1.0, (0, 0, -1)  # ... and of "sky" in the scene
    sky = sky_mask(depth, normals, ReconstructionConfig())
    assert sky[:20].all() and not sky[20:].any()
    big = sky_mask(depth, normals, ReconstructionConfig(sky_min_piece=0.0))  # no cleaning: the specks stay
    assert not big[5:7, 40:42].any() and big[50:52, 30:32].all()


def test_sky_cleaning_equals_scikit_image_morphology():
    """The speck removal is scikit-image's remove_small_objects then remove_small_holes (4-connected, ≤ size)."""
    morphology = pytest.importorskip("skimage.morphology", reason="the comparison needs scikit-image")
    from recon.pipeline import _without_small_pieces

    rng = np.random.default_rng(3)
    for fill in (0.3, 0.5, 0.7):
        mask = rng.random((60, 80)) < fill
        for size in (1, 4, 30):
            expected = morphology.remove_small_objects(mask, max_size=size)
            np.testing.assert_array_equal(_without_small_pieces(mask, size), expected)
            holes = morphology.remove_small_holes(mask, max_size=size)
            np.testing.assert_array_equal(~_without_small_pieces(~mask, size), holes)


def test_step_reports_each_bini_iteration_of_the_integration(scene):
    steps, stages = [], []
    result = reconstruct(
        scene.image,
        depth=scene.depth_affine,
        normal=scene.normals_cv,
        intrinsics=scene.intrinsics,
        config=ReconstructionConfig(domain=scene.domain),
        stage=stages.append,
        step=lambda done, total: steps.append((stages[-1], done, total)),
    )
    total = ReconstructionConfig().bini_max_iter
    assert steps == [("integrate", i, total) for i in range(1, result.bini.iterations + 1)]


def test_a_terminal_gets_a_bar_for_the_iterations_of_a_step():
    import io

    from recon.cli.common import Progress

    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    stream = Terminal()
    progress = Progress("recon-mesh", ["scale/shift", "integrate", "mesh"], stream=stream)
    progress.stage("integrate")
    for done in range(1, 38):
        progress.step(done, 150)
    assert (progress.inner.n, progress.inner.total) == (37, 150)  # tqdm redraws at most every 0.1 s
    progress.stage("mesh")  # the next step closes the iterations' bar
    assert progress.inner is None
    progress.close()
    shown = stream.getvalue()
    assert "/150" in shown and "recon-mesh: integrate" in shown and "recon-mesh: mesh" in shown
    logged = io.StringIO()  # a log (not a terminal) keeps its stage lines only
    quiet_bar = Progress("recon-mesh", ["integrate"], stream=logged)
    quiet_bar.stage("integrate")
    quiet_bar.step(5, 150)
    assert logged.getvalue() == "recon-mesh: integrate (1/1)\n"
