"""Nerfbusters NeRF side: cube placement, the visibility loss, and fine-tuning a nerfacto run through the Trainer."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from prob3d_plugins.nerfbusters.cube_sampling import OccupancyGrid, cube_points, cube_sizes, sample_cube_centres
from prob3d_plugins.nerfbusters.losses import visibility_loss
from prob3d_plugins.nerfbusters.pipeline import InitCheckpointError
from prob3d_plugins.protocol.dataparser import NerfbustersDataParserConfig
from prob3d_plugins.protocol.visibility import FrustumCameras, frustum_visibility_counts

BOX = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])


def test_cube_sampler_follows_the_grid():
    grid = OccupancyGrid(BOX, resolution=4, decay=0.5)
    grid.values.zero_()
    grid.values[0, 0, 0] = 3.0
    grid.values[3, 2, 1] = 1.0
    gen = torch.Generator().manual_seed(0)
    pts = grid.sample(20_000, gen)
    idx, inside = grid.cell_index(pts)
    assert bool(inside.all())
    first = ((idx == torch.tensor([0, 0, 0])).all(-1)).float().mean()
    second = ((idx == torch.tensor([3, 2, 1])).all(-1)).float().mean()
    assert float(first) == pytest.approx(0.75, abs=0.02) and float(second) == pytest.approx(0.25, abs=0.02)
    assert float(first + second) == pytest.approx(1.0)
    # half importance, half uniform
    centres = sample_cube_centres(grid, BOX, 1000, importance_fraction=0.5, generator=gen)
    cells, _ = grid.cell_index(centres)
    in_grid_cells = ((cells == torch.tensor([0, 0, 0])).all(-1) | (cells == torch.tensor([3, 2, 1])).all(-1)).float()
    assert 0.5 <= float(in_grid_cells.mean()) < 0.6  # 500 from the grid + ~2/64 of the uniform ones


def test_grid_update_is_an_ema():
    grid = OccupancyGrid(BOX, resolution=2, decay=0.5)
    grid.update(torch.tensor([[0.5, 0.5, 0.5], [0.6, 0.6, 0.6], [5.0, 0, 0]]), torch.tensor([1.0, 2.0, 9.0]))
    assert float(grid.values[1, 1, 1]) == pytest.approx(0.5 + 3.0)  # decayed 1 + both samples; outside ignored
    assert float(grid.values[0, 0, 0]) == pytest.approx(0.5)


def test_cube_points_sizes_and_box():
    sizes = cube_sizes(BOX, 100, (0.01, 0.10), torch.Generator().manual_seed(0))
    assert float(sizes.min()) >= 0.02 - 1e-6 and float(sizes.max()) <= 0.2 + 1e-6
    pts = cube_points(torch.tensor([[0.99, 0.0, 0.0]]), torch.tensor([0.2]), resolution=4, aabb=BOX)
    assert pts.shape == (1, 4, 4, 4, 3)
    assert float(pts[..., 0].max()) <= 1.0 and float(pts[..., 0].max() - pts[..., 0].min()) == pytest.approx(0.15)
    assert float(pts[0, 1, 0, 0, 0] - pts[0, 0, 0, 0, 0]) == pytest.approx(0.05)  # x is the first grid axis


def test_visibility_loss_zero_inside_frustums_positive_outside():
    c2w = torch.eye(4)[None, :3]
    cams = FrustumCameras.from_c2w(c2w, 10.0, 10.0, 5.0, 5.0, 10, 10)
    inside = torch.tensor([[0.0, 0.0, -3.0], [0.5, 0.5, -2.0]])
    outside = torch.tensor([[0.0, 0.0, 3.0], [9.0, 0.0, -1.0]])
    density = torch.tensor([2.0, 4.0], requires_grad=True)
    assert float(visibility_loss(density, frustum_visibility_counts(inside, cams))) == 0.0
    loss = visibility_loss(density, frustum_visibility_counts(outside, cams))
    assert float(loss) == pytest.approx(3.0)
    loss.backward()
    assert torch.all(density.grad > 0)
    mixed = visibility_loss(density, frustum_visibility_counts(torch.stack([inside[0], outside[0]]), cams))
    assert float(mixed) == pytest.approx(4.0)  # only the unseen sample counts


# ---------------------------------------------------------------------------------------------------------------
NB = dict(dataparser=NerfbustersDataParserConfig(), rays=128, camera_optimizer_mode="off", predict_normals=True)
"""Options of the tiny configs of this module: the two-video parser, normals, no camera optimisation."""


@pytest.fixture(scope="module")
def toy(tmp_path_factory, tiny_config):
    from prob3d_plugins.nerfbusters.cube_prior import CubePrior, prior_preset
    from prob3d_plugins.scripts.make_scene import main as make_scene

    root = tmp_path_factory.mktemp("nb")
    scene = root / "scene"
    argv = [
        "static",
        "--output-dir",
        str(scene),
        "--resolution",
        "24",
        "--num-train",
        "6",
        "--num-eval",
        "2",
        "--no-progress",
    ]
    assert make_scene(argv) == 0
    config = tiny_config("nerfacto", scene, root, 2, **NB)
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    trainer.train()
    config.save_config()
    torch.manual_seed(0)
    prior_path = CubePrior(prior_preset("tiny")).save(root / "tiny_prior")
    return {"scene": scene, "root": root, "nerfacto": config.get_base_dir(), "prior": prior_path}


def test_fine_tune_loads_nerfacto_and_adds_both_losses(toy, tmp_path, tiny_config):
    config = tiny_config(
        "nerfbusters-small", toy["scene"], tmp_path, 3, **NB, prior_checkpoint=toy["prior"], num_cubes=2
    )
    config.pipeline.init_checkpoint = toy["nerfacto"]
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    pipeline = trainer.pipeline
    ckpt = torch.load(sorted((toy["nerfacto"] / "nerfstudio_models").glob("*.ckpt"))[-1], map_location="cpu")
    key = next(k for k in ckpt["pipeline"] if k.startswith("_model.field.") and k.endswith("weight"))
    assert torch.equal(pipeline.state_dict()[key], ckpt["pipeline"][key])  # initialised from nerfacto
    assert len(pipeline.model.training_cameras) == 6
    bundle, batch = pipeline.datamanager.next_train(0)
    outputs = pipeline.model(bundle)
    losses = pipeline.model.get_loss_dict(outputs, batch, pipeline.model.get_metrics_dict(outputs, batch))
    assert {"rgb_loss", "visibility_loss", "dsds_loss"} <= set(losses)
    assert all(torch.isfinite(v) for v in losses.values())
    sum(losses.values()).backward()
    trainer.train()
    assert (config.get_checkpoint_dir() / "step-000000002.ckpt").is_file()
    # the prior is not part of the checkpoint
    saved = torch.load(config.get_checkpoint_dir() / "step-000000002.ckpt", map_location="cpu")
    assert not any("prior" in k for k in saved["pipeline"])


@pytest.mark.parametrize(
    "regulariser", ["sds", "sparsity-released", "tv-released", "sparsity", "tv", "regnerf", "none"]
)
def test_ablation_switches(toy, tmp_path, tiny_config, regulariser):
    config = tiny_config(
        "nerfbusters-small", toy["scene"], tmp_path, 1, **NB, cube_regulariser=regulariser, num_cubes=1
    )
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    bundle, batch = trainer.pipeline.datamanager.next_train(0)
    model = trainer.pipeline.model
    outputs = model(bundle)
    losses = model.get_loss_dict(outputs, batch, model.get_metrics_dict(outputs, batch))
    key = f"{regulariser.replace('-', '_')}_loss"
    assert (key in losses) == (regulariser != "none") and "dsds_loss" not in losses
    if regulariser != "none":
        assert torch.isfinite(losses[key])
        # the released sparsity has no gradient (binarised, detached cube); every other regulariser has one
        assert losses[key].requires_grad == (regulariser != "sparsity-released")


def test_bad_checkpoints_and_missing_prior(toy, tmp_path, tiny_config):
    from prob3d_plugins.nerfbusters.model import PriorMissingError

    config = tiny_config("nerfbusters-small", toy["scene"], tmp_path, 1, **NB)
    config.pipeline.init_checkpoint = tmp_path / "nowhere.ckpt"
    with pytest.raises(InitCheckpointError, match="nowhere.ckpt: checkpoint not found"):
        config.setup(local_rank=0, world_size=1).setup()
    kp = tiny_config("nerfbusters-small", toy["scene"], tmp_path, 1, **NB)
    fake = tmp_path / "kp" / "nerfstudio_models"
    fake.mkdir(parents=True)
    (tmp_path / "kp" / "config.yml").write_text("method_name: kplanes-small\n")
    torch.save({"pipeline": {}}, fake / "step-000000001.ckpt")
    kp.pipeline.init_checkpoint = tmp_path / "kp"
    with pytest.raises(InitCheckpointError, match="a 'kplanes-small' checkpoint"):
        kp.setup(local_rank=0, world_size=1).setup()
    missing = tiny_config("nerfbusters-small", toy["scene"], tmp_path, 1, **NB, prior_checkpoint=tmp_path / "none.pt")
    trainer = missing.setup(local_rank=0, world_size=1)
    trainer.setup()
    with pytest.raises(PriorMissingError, match="prob3d-train-cube-prior"):
        trainer.pipeline.model.cube_prior()


# ---------------------------------------------------------------------------------------------------------------
SHIPPED = Path(__file__).resolve().parents[1] / "data" / "cube_prior"


def _sphere_shell(radius: float = 11.0) -> torch.Tensor:
    """(1, 32, 32, 32) occupancy in {-1, 1}: a spherical shell one voxel thick, centred off the cube's middle."""
    g = torch.arange(32, dtype=torch.float32) + 0.5
    x, y, z = torch.meshgrid(g, g, g, indexing="ij")
    r = ((x - 14) ** 2 + (y - 17) ** 2 + (z - 16) ** 2).sqrt()
    return torch.where((r - radius).abs() < 0.75, 1.0, -1.0)[None]


def test_shipped_prior_denoises_a_noised_curved_cube():
    """One-step x0 of a noised one-voxel spherical shell at t = 100: IoU >= 0.85 (we measure 0.91-0.93 for shells of
    radius 6-20 voxels; validation IoU of the fixed evaluation cubes is 0.999 at t = 50 and 0.917 at t = 200)."""
    from prob3d_plugins.nerfbusters.cube_prior import CubePrior

    prior = CubePrior.load(SHIPPED)
    clean = _sphere_shell()[None]  # (1, 1, 32, 32, 32)
    gen = torch.Generator().manual_seed(0)
    t = torch.tensor([100])
    noisy = prior.add_noise(clean, torch.randn(clean.shape, generator=gen), t)
    with torch.no_grad():
        x0 = prior.single_step_denoise(noisy, t)

    def iou(a, b):
        return float(((a > 0) & (b > 0)).sum() / ((a > 0) | (b > 0)).sum())

    assert iou(x0, clean) >= 0.85
    assert iou(x0, clean) > iou(noisy, clean) + 0.3


def test_dsds_gradient_pushes_floaters_down_and_leaves_the_surface():
    from prob3d_plugins.nerfbusters.cube_prior import CubePrior
    from prob3d_plugins.nerfbusters.losses import dsds_loss, dsds_targets

    prior = CubePrior.load(SHIPPED)
    surface = _sphere_shell()[0] > 0
    floaters = torch.zeros_like(surface)
    floaters[2, 3, 28] = floaters[29, 30, 2] = floaters[30, 2, 30] = floaters[2, 29, 3] = True  # far from the shell
    density = torch.where(surface | floaters, 5.0, 0.0)[None].requires_grad_(True)
    x0 = dsds_targets(prior, density, generator=torch.Generator().manual_seed(0))  # the released form
    dsds_loss(density, x0, w=0.01).backward()  # w = tau (the thesis' setting) exercises the push-up term too
    grad = density.grad[0]
    assert bool((grad[floaters] > 0).all())  # gradient descent lowers the floaters' density
    assert float((grad[surface] == 0).float().mean()) > 0.95  # the surface is left alone


# ---------------------------------------------------------------------------------------------------------------
# the K-Planes base: nerfbusters-kplanes fine-tunes a kplanes-small run as nerfbusters fine-tunes nerfacto
KP = dict(dataparser=NerfbustersDataParserConfig(), rays=128)


def test_fine_tune_loads_a_kplanes_run_and_logs_the_dsds_activity(toy, tmp_path, tiny_config):
    base = tiny_config("kplanes-small", toy["scene"], tmp_path / "base", 2, **KP)
    trainer = base.setup(local_rank=0, world_size=1)
    trainer.setup()
    trainer.train()
    base.save_config()
    config = tiny_config(
        "nerfbusters-kplanes-small", toy["scene"], tmp_path, 3, **KP, prior_checkpoint=toy["prior"], num_cubes=2
    )
    config.pipeline.init_checkpoint = base.get_base_dir()
    fine = config.setup(local_rank=0, world_size=1)
    fine.setup()
    pipeline = fine.pipeline
    ckpt = torch.load(sorted((base.get_base_dir() / "nerfstudio_models").glob("*.ckpt"))[-1], map_location="cpu")
    keys = [k for k in ckpt["pipeline"] if k.startswith(("_model.field.", "_model.proposal_networks."))]
    assert keys and all(torch.equal(pipeline.state_dict()[k], ckpt["pipeline"][k]) for k in keys)
    assert len(pipeline.model.training_cameras) == 6
    bundle, batch = pipeline.datamanager.next_train(0)
    outputs = pipeline.model(bundle)
    metrics = pipeline.model.get_metrics_dict(outputs, batch)
    losses = pipeline.model.get_loss_dict(outputs, batch, metrics)
    assert {"rgb", "plane_tv", "visibility_loss", "dsds_loss"} <= set(losses)
    assert all(torch.isfinite(v) for v in losses.values())
    # the DSDS activity of the step: shares of the cube voxels, consistent with each other
    activity = pipeline.model.dsds_activity[-1]
    assert {"dsds_below_tau", "dsds_pushed_down", "dsds_occupied_deleted"} <= set(metrics)
    assert 0 <= activity["dsds_occupied_deleted"] <= activity["dsds_pushed_down"] <= activity["dsds_predicted_empty"]
    assert activity["dsds_occupied_deleted"] <= 1 - activity["dsds_below_tau"] + 1e-6
    sum(losses.values()).backward()
    field_grads = [p.grad for p in pipeline.model.field.parameters() if p.grad is not None]
    assert field_grads and any(float(g.abs().sum()) > 0 for g in field_grads)
    fine.train()
    assert (config.get_checkpoint_dir() / "step-000000002.ckpt").is_file()
    # the 3D floater metrics of a trained pipeline (exact mesh of the toy scene)
    from prob3d_plugins.protocol.floaters import floater_metrics_of_pipeline

    pipeline.eval()
    m = floater_metrics_of_pipeline(pipeline, grid=12, samples_per_ray=16, pixel_stride=6, surface_points=500)
    for key in ("floater_weight_seen", "floater_weight_all", "surface_kept", "surface_kept_object"):
        assert 0.0 <= m[key] <= 1.0, key
    assert m["floater_weight_seen"] <= m["floater_weight_all"] + 1e-9 and m["floater_volume"] >= 0


def test_kplanes_fine_tune_refuses_a_nerfacto_run(toy, tmp_path, tiny_config):
    config = tiny_config("nerfbusters-kplanes-small", toy["scene"], tmp_path, 1, **KP)
    config.pipeline.init_checkpoint = toy["nerfacto"]
    with pytest.raises(InitCheckpointError, match="a 'nerfacto' checkpoint; this Nerfbusters model fine-tunes kplanes"):
        config.setup(local_rank=0, world_size=1).setup()
