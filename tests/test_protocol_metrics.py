"""Protocol metrics against hand-computed values on tiny arrays, and the evaluator on exact ground truth."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from prob3d_plugins.protocol import metrics as pm


def test_masked_psnr_is_per_channel_then_averaged_and_ignores_unmasked_pixels():
    gt = torch.zeros(2, 2, 3)
    pred = torch.zeros(2, 2, 3)
    pred[0, 0] = pred[0, 1] = torch.tensor([0.1, 0.01, 0.001])  # channel MSEs 1e-2, 1e-4, 1e-6 -> 20, 40, 60 dB
    pred[1] = 1.0  # outside the mask: ignored
    mask = torch.tensor([[True, True], [False, False]])
    assert pm.masked_psnr(pred, gt, mask) == pytest.approx(40.0, abs=1e-3)
    assert math.isnan(pm.masked_psnr(pred, gt, torch.zeros(2, 2, dtype=torch.bool)))
    # plain PSNR over everything: MSE = (2*(1e-2+1e-4+1e-6) + 2*3) / 12
    mse = (2 * (1e-2 + 1e-4 + 1e-6) + 6) / 12
    assert pm.psnr(pred, gt) == pytest.approx(-10 * math.log10(mse), abs=1e-4)


def test_coverage_zero_for_infinite_depth_and_one_for_perfect_depth():
    visibility = torch.tensor([[1, 3], [0, 2]])
    gt_depth = torch.tensor([[0.5, 1.0], [0.7, 1.9]])
    visible = visibility >= 1
    inf = torch.full((2, 2), float("inf"))
    assert pm.coverage(pm.protocol_mask(visibility, inf, 2.0), visible) == 0.0
    assert pm.coverage(pm.protocol_mask(visibility, gt_depth, 2.0), visible) == 1.0
    half = torch.tensor([[0.5, 5.0], [0.7, 1.9]])  # one of three visible pixels beyond the threshold
    assert pm.coverage(pm.protocol_mask(visibility, half, 2.0), visible) == pytest.approx(2 / 3)
    # min_views: two views needed -> only the pixels seen 3 and 2 times
    assert pm.protocol_mask(visibility, gt_depth, 2.0, min_views=2).tolist() == [[False, True], [False, True]]


def test_depth_and_disparity_errors_by_hand():
    depth = torch.tensor([[1.0, 2.0], [4.0, 9.0]])
    gt = torch.tensor([[2.0, 2.0], [2.0, 1.0]])
    mask = torch.tensor([[True, True], [True, False]])
    assert pm.depth_mse(depth, gt, mask) == pytest.approx((1 + 0 + 4) / 3)
    assert pm.disparity_error(depth, gt, mask) == pytest.approx((0.5 + 0 + 0.25) / 3)
    assert pm.depth_mse(depth[..., None], gt[..., None], mask) == pytest.approx(5 / 3)  # (H, W, 1) accepted


def test_normal_metrics_by_hand():
    angles = torch.deg2rad(torch.tensor([10.0, 20.0, 60.0, 80.0]))
    gt = torch.tensor([[0.0, 0.0, 1.0]]).repeat(4, 1).reshape(2, 2, 3)
    normals = torch.stack([torch.sin(angles), torch.zeros(4), torch.cos(angles)], dim=-1).reshape(2, 2, 3) * 3.0
    mask = torch.tensor([[True, True], [True, False]])  # the 80 degree pixel is masked out
    out = pm.normal_metrics(normals, gt, mask)
    assert out["normals_mean"] == pytest.approx(30.0, abs=1e-3)
    assert out["normals_median"] == pytest.approx(20.0, abs=1e-3)
    assert out["normals_11.25"] == pytest.approx(1 / 3)
    assert out["normals_22.5"] == pytest.approx(2 / 3)
    assert out["normals_30"] == pytest.approx(2 / 3)


def _depth_normals_by_hand(depth, origins, directions):
    """The depth normals as first written (before kornia's spatial_gradient): replicated border, central differences."""
    pts = origins + directions * depth
    pad = torch.nn.functional.pad(pts.permute(2, 0, 1)[None], (1, 1, 1, 1), mode="replicate")[0].permute(1, 2, 0)
    dx = pad[1:-1, 2:] - pad[1:-1, :-2]
    dy = pad[2:, 1:-1] - pad[:-2, 1:-1]
    n = torch.nn.functional.normalize(torch.cross(dx, dy, dim=-1), dim=-1)
    return torch.where((n * directions).sum(dim=-1, keepdim=True) > 0, -n, n)


def test_depth_normals_match_the_hand_written_differences_and_face_the_camera():
    from prob3d_plugins.protocol.evaluate import depth_normals

    gen = torch.Generator().manual_seed(0)
    h, w = 24, 32
    v, u = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    cam = torch.stack([(u - w / 2) / 20.0, -(v - h / 2) / 20.0, -torch.ones_like(u)], dim=-1)  # OpenGL: looks along -z
    directions = torch.nn.functional.normalize(cam, dim=-1)
    origins = torch.zeros(h, w, 3) + torch.tensor([0.1, -0.2, 0.3])
    # the tilted plane n . p = -2, n = (0.5, 0, 1), in front of the camera (ray distances t), then a step and noise
    n = torch.tensor([0.5, 0.0, 1.0])
    t = (-2.0 - origins @ n)[..., None] / (directions @ n)[..., None]
    depth = t + (u[..., None] > w * 0.7) * 0.3 + 0.01 * torch.rand(h, w, 1, generator=gen)
    ours = depth_normals(depth, origins, directions)
    assert ours.shape == (h, w, 3)
    assert torch.allclose(ours, _depth_normals_by_hand(depth, origins, directions), atol=1e-6)
    assert ((ours * directions).sum(-1) <= 0).all()  # facing the camera
    plane = depth_normals(t, origins, directions)
    assert torch.allclose(plane, torch.nn.functional.normalize(n, dim=0).expand_as(plane), atol=1e-4)


def test_ssim_and_lpips_are_masked_means_of_their_maps():
    gen = torch.Generator().manual_seed(0)
    gt = torch.rand(16, 16, 3, generator=gen)
    mask = torch.zeros(16, 16, dtype=torch.bool)
    mask[4:12, 4:12] = True
    assert pm.masked_ssim(gt, gt, mask) == pytest.approx(1.0, abs=1e-5)
    noisy = (gt + 0.3 * torch.rand(16, 16, 3, generator=gen)).clamp(0, 1)
    assert pm.masked_ssim(noisy, gt, mask) < 0.95
    assert pm.ssim_in_context(noisy, gt, mask) == pytest.approx(float(pm.ssim_map(noisy, gt)[mask].mean()))

    def fake_lpips(a, b):  # a per-pixel map: 1 on the left half, 3 on the right half
        out = torch.ones(1, 1, 16, 16)
        out[..., 8:] = 3.0
        return out

    assert pm.masked_lpips(noisy, gt, mask, fake_lpips) == pytest.approx(2.0)


def test_aggregate_skips_nan_and_gives_std():
    rows = [{"psnr": 10.0, "coverage": 0.0}, {"psnr": 20.0, "coverage": 1.0}, {"psnr": float("nan"), "coverage": 0.5}]
    agg = pm.aggregate(rows)
    assert agg["psnr"] == pytest.approx(15.0)
    assert agg["psnr_std"] == pytest.approx(float(np.std([10.0, 20.0], ddof=1)))
    assert agg["coverage"] == pytest.approx(0.5)
    assert set(agg) == {"psnr", "psnr_std", "coverage", "coverage_std"}


def test_image_metrics_keys_and_perfect_prediction():
    gen = torch.Generator().manual_seed(1)
    rgb = torch.rand(8, 8, 3, generator=gen)
    depth = 0.5 + torch.rand(8, 8, 1, generator=gen)
    normals = torch.nn.functional.normalize(torch.randn(8, 8, 3, generator=gen), dim=-1)
    vis = torch.ones(8, 8, dtype=torch.int32)
    metrics, mask = pm.image_metrics(rgb, depth, normals, rgb, depth, normals, vis, spatial_lpips=None)
    assert list(metrics) == [k for k in pm.PROTOCOL_KEYS if not k.startswith("lpips")]
    assert bool(mask.all())
    assert metrics["psnr"] > 90 and metrics["depth_mse"] == 0.0 and metrics["disparity"] == 0.0
    assert metrics["normals_mean"] < 0.1 and metrics["normals_30"] == 1.0 and metrics["coverage"] == 1.0


def test_exact_ground_truth_round_trips_through_the_parser_frame(demo_protocol):
    """GT points in the parser's frame map back onto the toy renderer's own back-projection of the z-depth."""
    from prob3d_plugins.scenes.cameras import Camera

    evaluator, dataset = demo_protocol
    gt = evaluator.ground_truth(0)
    points = (gt["origins"] + gt["directions"] * gt["depth"]).reshape(-1, 3)
    transform = dataset._dataparser_outputs.dataparser_transform.float()
    original = (points / evaluator.scale - transform[:3, 3]) @ transform[:3, :3]  # inverse of p' = s (R p + t)
    import json

    meta = json.loads((dataset.image_filenames[0].parent.parent / "transforms.json").read_text())
    frame = next(f for f in meta["frames"] if f["file_path"].endswith(dataset.image_filenames[0].name))
    cam = Camera(
        np.array(frame["transform_matrix"]),
        frame["fl_x"],
        frame["fl_y"],
        frame["cx"],
        frame["cy"],
        frame["w"],
        frame["h"],
    )
    z = np.load(evaluator.meta["depth_filenames"][0])
    expected = cam.backproject(z)
    hit = z.reshape(-1) > 0
    assert np.abs(original.numpy()[hit] - expected[hit]).max() < 1e-3
    # normals rotate with the frame and stay unit length where there is a surface
    norms = gt["normals"].reshape(-1, 3)[torch.from_numpy(hit)].norm(dim=-1)
    assert torch.allclose(norms, torch.ones_like(norms), atol=1e-4)


def test_evaluator_scores_the_ground_truth_as_perfect(demo_protocol):
    evaluator, dataset = demo_protocol
    gt = evaluator.ground_truth(1)
    outputs = {"rgb": dataset[1]["image"][..., :3], "depth": gt["depth"], "normals": (gt["normals"] + 1) / 2}
    metrics, arrays = evaluator.evaluate_image(1, outputs, dataset[1]["image"])
    assert metrics["depth_mse"] < 1e-10 and metrics["normals_mean"] < 0.5 and metrics["psnr"] > 60
    assert 0.5 < metrics["coverage"] <= 1.0
    assert arrays["rgb"].dtype == np.uint8 and arrays["mask"].shape == arrays["visibility"].shape
    # without a normals output, normals come from the depth map: close to the truth on this planar-heavy scene
    metrics2, _ = evaluator.evaluate_image(1, {"rgb": outputs["rgb"], "depth": gt["depth"]}, dataset[1]["image"])
    assert metrics2["normals_median"] < 10.0


# ------------------------------------------------------------------------------------------------------------------
# the released metric definitions (launch_nerf.py Metrics + the nerfbusters-changes SSIMModule / LPIPSModule)


def _released_ssim(pred, gt, mask):
    """Re-implementation: multiply both images by the mask, torchmetrics' full SSIM image, channel mean, masked mean."""
    from torchmetrics.functional.image import structural_similarity_index_measure

    m = mask[None, None].float()
    p, g = pred.permute(2, 0, 1)[None] * m, gt.permute(2, 0, 1)[None] * m
    _, image = structural_similarity_index_measure(
        preds=p, target=g, reduction="none", data_range=1.0, return_full_image=True
    )
    image = image.mean(1)
    return float((image * m[:, 0]).sum() / m.sum())


def _neighbourhood_lpips(a, b):
    """A stand-in spatial LPIPS whose value at a pixel depends on its neighbours (like the real network)."""
    diff = torch.nn.functional.avg_pool2d((a - b).abs() + 0.1 * a, 3, stride=1, padding=1)
    return diff.mean(dim=1, keepdim=True)


def test_ssim_and_lpips_are_the_released_mask_first_definitions():
    gen = torch.Generator().manual_seed(0)
    gt = torch.rand(24, 24, 3, generator=gen)
    pred = (gt + 0.2 * torch.randn(24, 24, 3, generator=gen)).clamp(0, 1)
    mask = torch.zeros(24, 24, dtype=torch.bool)
    mask[5:17, 3:20] = True
    mask[8:10, 8:10] = False
    ssim = pm.masked_ssim(pred, gt, mask)
    assert ssim == pytest.approx(_released_ssim(pred, gt, mask), abs=1e-6)
    assert abs(ssim - pm.ssim_in_context(pred, gt, mask)) > 1e-3  # the two definitions differ near the mask border
    # LPIPS: the map of the zeroed images, averaged over the mask
    m = mask[..., None].float()
    zeroed = _neighbourhood_lpips((pred * m).permute(2, 0, 1)[None], (gt * m).permute(2, 0, 1)[None])[0, 0]
    assert pm.masked_lpips(pred, gt, mask, _neighbourhood_lpips) == pytest.approx(float(zeroed[mask].mean()))
    ctx = _neighbourhood_lpips(pred.permute(2, 0, 1)[None], gt.permute(2, 0, 1)[None])[0, 0]
    assert pm.lpips_in_context(pred, gt, mask, _neighbourhood_lpips) == pytest.approx(float(ctx[mask].mean()))
    metrics, _ = pm.image_metrics(
        pred, torch.ones(24, 24, 1), torch.ones(24, 24, 3), gt, torch.ones(24, 24, 1), torch.ones(24, 24, 3),
        mask.int(), spatial_lpips=_neighbourhood_lpips,
    )  # fmt: skip
    assert metrics["ssim"] == pytest.approx(ssim) and metrics["ssim_in_context"] != pytest.approx(ssim)
    assert metrics["lpips"] == pytest.approx(float(zeroed[mask].mean()))
    assert metrics["lpips_in_context"] == pytest.approx(float(ctx[mask].mean()))
    # PSNR is per channel over the masked pixels, unchanged by zeroing the rest
    mse = ((pred[mask] - gt[mask]) ** 2).mean(dim=0)
    assert metrics["psnr"] == pytest.approx(float((10 * torch.log10(1 / mse)).mean()), abs=1e-4)


def test_json_safe_turns_nan_into_null():
    import json

    data = pm.json_safe({"psnr": float("nan"), "rows": [1.0, float("nan")], "ok": 2.0})
    text = json.dumps(data, allow_nan=False)
    assert json.loads(text) == {"psnr": None, "rows": [1.0, None], "ok": 2.0}


def test_coverage_rule_is_the_same_for_every_model_an_empty_model_covers_nothing(demo_protocol):
    """An empty model whose depth output is an expected depth (accumulation-normalised, clipped into the sampled
    range, like K-Planes') must not count as covered: depth is far where accumulation < 0.5, for every model."""
    evaluator, dataset = demo_protocol
    gt = evaluator.ground_truth(1)
    image = dataset[1]["image"]
    empty = {
        "rgb": torch.zeros_like(image[..., :3]),
        "depth": torch.full_like(gt["depth"], 0.3),  # inside the threshold, as an expected depth of an empty ray
        "accumulation": torch.zeros_like(gt["depth"]),
    }
    metrics, arrays = evaluator.evaluate_image(1, empty, image)
    assert metrics["coverage"] == 0.0 and not arrays["mask"].any()
    assert math.isnan(metrics["psnr"]) and math.isnan(metrics["depth_mse"])
    full = {**empty, "depth": gt["depth"], "accumulation": torch.ones_like(gt["depth"])}
    assert evaluator.evaluate_image(1, full, image)[0]["coverage"] > 0.5


def test_downscale_factor_evaluates_at_half_resolution(demo_protocol):
    from prob3d_plugins.protocol.evaluate import ProtocolEvaluator, block_mean, camera_rays

    _, dataset = demo_protocol
    half = ProtocolEvaluator(dataset, "cpu", use_lpips=False, downscale_factor=2)
    full_gt = ProtocolEvaluator(dataset, "cpu", use_lpips=False).ground_truth(1)
    gt = half.ground_truth(1)
    h, w = full_gt["depth"].shape[:2]
    assert gt["depth"].shape[:2] == (h // 2, w // 2) and int(half.camera(1).height) == h // 2
    # GT colours are 2 x 2 block means; a perfect half-resolution render scores as perfect
    image = dataset[1]["image"]
    rgb = block_mean(image[..., :3].float(), 2)
    out = {"rgb": rgb, "depth": gt["depth"], "normals": (gt["normals"] + 1) / 2}
    metrics, arrays = half.evaluate_image(1, out, image)
    assert arrays["rgb"].shape[:2] == (h // 2, w // 2)
    assert metrics["psnr"] > 60 and metrics["depth_mse"] < 1e-10 and metrics["coverage"] > 0.5
    # depth: block means of z where the whole block has a surface
    z = torch.from_numpy(np.load(half.meta["depth_filenames"][1])).float()
    _, _, norm = camera_rays(half.camera(1), 0)
    blocks = z[: 2 * (h // 2), : 2 * (w // 2)].reshape(h // 2, 2, w // 2, 2)
    i, j = (int(v) for v in torch.nonzero((blocks > 0).all(dim=3).all(dim=1))[0])
    expected = blocks[i, :, j, :].mean() * half.scale * norm[i, j, 0]
    assert float(gt["depth"][i, j, 0]) == pytest.approx(float(expected), rel=1e-5)
    with pytest.raises(Exception, match="downscale factor"):
        ProtocolEvaluator(dataset, "cpu", use_lpips=False, downscale_factor=0)


def test_ns_eval_gets_null_for_undefined_metrics_and_the_trainer_keeps_floats(monkeypatch, capsys):
    """``ns-eval`` (no step) dumps the pipeline's dict with ``json.dumps``: undefined metrics must be None, and one line
    says why; the Trainer (with a step) logs floats, so it keeps NaN."""
    import json
    import math

    from prob3d_plugins.protocol import pipeline as protocol_pipeline

    undefined = {"psnr": float("nan"), "psnr_std": float("nan"), "coverage": 0.0}
    monkeypatch.setattr(protocol_pipeline, "uses_two_video_protocol", lambda pipeline: True)
    monkeypatch.setattr(protocol_pipeline, "evaluate_pipeline", lambda pipeline, **kw: dict(undefined))
    pipeline = protocol_pipeline.ProtocolPipeline.__new__(protocol_pipeline.ProtocolPipeline)
    pipeline.config = protocol_pipeline.ProtocolPipelineConfig()
    for_ns_eval = pipeline.get_average_eval_image_metrics(get_std=True)
    assert for_ns_eval == {"psnr": None, "psnr_std": None, "coverage": 0.0}
    json.dumps({"results": for_ns_eval}, allow_nan=False)  # valid JSON
    printed = capsys.readouterr().out
    assert "null: psnr undefined because no evaluation pixel was covered" in " ".join(printed.split())
    for_trainer = pipeline.get_average_eval_image_metrics(step=10)
    assert math.isnan(for_trainer["psnr"]) and for_trainer["coverage"] == 0.0
