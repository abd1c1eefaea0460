"""The 2D removal baselines (issue 34): scikit-image's biharmonic inpainting beside opencv's Telea and Navier-Stokes,
against exact ground truth on an image whose fill is known: a linear ramp, which solves the biharmonic equation, so
the biharmonic fill gives it back inside the hole; Telea's fast marching does not."""

from __future__ import annotations

import numpy as np
import pytest

from prob3d_plugins.disentangle.removal_metrics import inpaint_frames


def _ramp() -> tuple[np.ndarray, np.ndarray]:
    ys, xs = np.mgrid[0:32, 0:32]
    value = (4 * xs + 2 * ys).astype(np.float32) / 255.0  # exact 8-bit levels, linear in x and y
    image = np.stack([value, value[::-1], 0.5 * value], axis=-1)
    hole = np.zeros((32, 32), bool)
    hole[10:20, 12:22] = True
    painted = image.copy()
    painted[hole] = [1.0, 0.0, 1.0]  # an object the inpainting must not see
    return image, painted, hole


def test_biharmonic_fill_gives_back_a_linear_ramp_and_keeps_the_rest():
    truth, image, hole = _ramp()
    (bi,) = inpaint_frames([image], [hole], "biharmonic", dilate=0)
    (telea,) = inpaint_frames([image], [hole], "telea", dilate=0)
    assert bi.shape == truth.shape and bi.dtype == np.float32
    np.testing.assert_array_equal(bi[~hole], image[~hole])
    assert float(np.abs(bi[hole] - truth[hole]).max()) < 2e-3
    assert float(np.abs(telea[hole] - truth[hole]).max()) > 5e-3  # the baseline it adds to is not exact here


def test_unknown_inpainting_method_is_a_one_line_error():
    _, image, hole = _ramp()
    with pytest.raises(ValueError, match="unknown inpainting method 'lama'; choose telea, ns or biharmonic"):
        inpaint_frames([image], [hole], "lama")  # type: ignore[arg-type]


def test_the_foreground_only_copy_inverts_the_training_masks_only(tmp_path):
    """Fig. 6.9 (b): the copy's training masks are the complement of the scene's (so the background volume of a
    run on it learns only the object's pixels); evaluation masks and images are the scene's."""
    import json

    from prob3d_plugins.disentangle.dataparser import MaskedSceneDataParserConfig, read_mask
    from prob3d_plugins.disentangle.scene_copies import make_foreground_only_scene
    from prob3d_plugins.scripts.make_scene import main as make_scene

    scene = tmp_path / "scene"
    argv = ["object-removal", "--output-dir", str(scene), "--resolution", "24", "--num-train", "3"]
    assert make_scene([*argv, "--num-eval", "1", "--no-edit", "--no-progress"]) == 0
    copy = make_foreground_only_scene(scene, tmp_path / "copy")
    frames = json.loads((scene / "transforms.json").read_text())["frames"]
    for f in frames:
        before, after = read_mask(scene / f["foreground_mask_path"]), read_mask(copy / f["foreground_mask_path"])
        assert before.any() and (~before).any()
        expected = ~before if f["split"] == "train" else before
        np.testing.assert_array_equal(after, expected)
        assert (copy / f["file_path"]).read_bytes() == (scene / f["file_path"]).read_bytes()
    outputs = MaskedSceneDataParserConfig(data=copy).setup().get_dataparser_outputs("train")
    assert len(outputs.image_filenames) == 3
