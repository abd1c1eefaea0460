"""Nerfbusters cube prior: cube data, exact surface voxelisation, the 3D U-Net, the DDPM wrapper and its CLI."""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from scipy import ndimage

from prob3d_plugins.nerfbusters.cube_data import (
    CubeDataConfig,
    CubeSource,
    CubeStream,
    PreparedMesh,
    cut_cube,
    evaluation_cubes,
    random_rotation,
    voxelize_triangles,
)
from prob3d_plugins.nerfbusters.cube_prior import CubePrior, CubePriorConfig, config_to_dict, prior_preset, read_weights
from prob3d_plugins.nerfbusters.unet3d import count_parameters, unet_preset
from prob3d_plugins.scripts import train_cube_prior as cli

pytestmark = pytest.mark.usefixtures("one_torch_thread")


# ----------------------------------------------------------------------------------------------------------------
# voxelisation


def _plane_triangles(normal: np.ndarray, offset: float, size: float = 200.0) -> np.ndarray:
    """Two triangles of the plane n.x = offset, much larger than any grid here."""
    n = normal / np.linalg.norm(normal)
    a = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    c = n * offset
    corners = [c + size * (sa * a + sb * b) for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    return np.array([[corners[0], corners[1], corners[2]], [corners[0], corners[2], corners[3]]])


def test_axis_aligned_plane_is_one_full_layer():
    occ = voxelize_triangles(_plane_triangles(np.array([0, 0, 1.0]), 10.3), 32)
    assert occ.sum() == 32 * 32 and occ[:, :, 10].all()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tilted_plane_is_exactly_the_voxels_it_crosses_and_watertight(seed):
    rng = np.random.default_rng(seed)
    n = rng.normal(size=3)
    n /= np.linalg.norm(n)
    res = 32
    offset = float(n @ np.full(3, res / 2)) + rng.uniform(-3, 3)
    occ = voxelize_triangles(_plane_triangles(n, offset), res)
    # exact: the plane meets a voxel iff |n.(c - p)| <= (|nx| + |ny| + |nz|) / 2 for its centre c
    centres = np.stack(np.meshgrid(*[np.arange(res) + 0.5] * 3, indexing="ij"), axis=-1)
    dist = centres @ n - offset
    assert np.array_equal(occ, np.abs(dist) <= np.abs(n).sum() / 2)
    # thin along the dominant axis: at most 3 voxels per column (the plane's rise over one column is <= 2 voxels),
    # and none missing in columns the plane crosses well inside the grid
    axis = int(np.abs(n).argmax())
    per_column = occ.sum(axis=axis)
    rise = np.take(centres, 0, axis=axis)  # column centres (the dominant coordinate is 0.5 here)
    w_at_column = (offset - (rise @ n - 0.5 * n[axis])) / n[axis]
    assert per_column.max() <= 3 and per_column.mean() < 2.5
    assert per_column[(w_at_column > 3) & (w_at_column < res - 3)].min() >= 1
    # watertight: the two sides are different 6-connected components of the free space
    labels, _ = ndimage.label(~occ)
    above, below = np.unique(labels[dist > 1.0]), np.unique(labels[dist < -1.0])
    assert len(set(above) & set(below)) == 0


def _clip_overlaps(tri: np.ndarray, lo: np.ndarray) -> bool:
    """Independent reference: clip the triangle against the unit box at ``lo`` (Sutherland-Hodgman)."""
    poly = list(tri)
    for axis, sign in itertools.product(range(3), (1, -1)):
        bound = lo[axis] + (1 if sign == 1 else 0)
        inside = lambda p, a=axis, s=sign, b=bound: s * (b - p[a]) >= 0  # noqa: E731
        out = []
        for i, p in enumerate(poly):
            q = poly[(i + 1) % len(poly)]
            if inside(p):
                out.append(p)
            if inside(p) != inside(q):
                t = (bound - p[axis]) / (q[axis] - p[axis])
                out.append(p + t * (q - p))
        poly = out
        if not poly:
            return False
    return True


def test_voxelisation_matches_brute_force_clipping():
    rng = np.random.default_rng(7)
    res = 6
    tris = rng.uniform(-1, res + 1, size=(12, 3, 3))
    expected = np.zeros((res, res, res), bool)
    for tri, idx in itertools.product(tris, itertools.product(range(res), repeat=3)):
        expected[idx] |= _clip_overlaps(tri, np.array(idx, float))
    assert np.array_equal(voxelize_triangles(tris, res), expected)


def _plane_mesh(size: float = 4.0) -> PreparedMesh:
    h = size / 2
    mesh = trimesh.Trimesh([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0], [0, 0, 0.01]], [[0, 1, 2], [0, 2, 3]])
    return PreparedMesh.from_trimesh("plane", mesh)


def test_dilation_grows_occupancy_monotonically():
    mesh = PreparedMesh.from_trimesh("sphere", trimesh.creation.icosphere(subdivisions=3))
    rng = np.random.default_rng(0)
    centre, rotation = mesh.sample_point(rng), random_rotation(rng)
    cubes = [cut_cube(mesh, centre, rotation, side=0.3, dilation=k) for k in range(5)]
    counts = [int(c.sum()) for c in cubes]
    assert all(a < b for a, b in itertools.pairwise(counts)), counts
    assert all((small <= big).all() for small, big in itertools.pairwise(cubes))


def test_rotation_is_uniform_over_so3():
    rng = np.random.default_rng(0)
    rots = np.stack([random_rotation(rng) for _ in range(3000)])
    assert np.allclose(rots @ rots.transpose(0, 2, 1), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(rots), 1.0)
    # Haar measure: E[R] = 0 (a turn about one fixed axis would keep that axis: E[R] != 0)
    assert np.abs(rots.mean(0)).max() < 0.05


def test_cubes_of_an_axis_aligned_plane_take_every_orientation():
    mesh = _plane_mesh()
    rng = np.random.default_rng(1)
    grid = np.stack(np.meshgrid(*[np.arange(32)] * 3, indexing="ij"), -1).reshape(-1, 3)
    normals = []
    for _ in range(40):
        occ = cut_cube(mesh, np.array([0.1, -0.2, 0.0]), random_rotation(rng), side=0.2)
        pts = grid[occ.reshape(-1)].astype(float)
        _, _, vt = np.linalg.svd(pts - pts.mean(0), full_matrices=False)
        normals.append(np.abs(vt[-1]))  # sheet normal in cube coordinates
        labels, count = ndimage.label(~occ)
        assert count >= 2  # still a watertight sheet after rotation
    normals = np.array(normals)
    assert (normals.max(1) < 0.9).mean() > 0.5  # mostly oblique, not axis-aligned
    assert 0.3 < normals[:, 2].mean() < 0.7  # uniform directions: E|n_z| = 1/2


# ----------------------------------------------------------------------------------------------------------------
# cube data


def test_cubes_are_binary_with_the_right_shape():
    cubes, scales = evaluation_cubes(12, seed=5)
    assert cubes.shape == (12, 1, 32, 32, 32) and cubes.dtype == torch.float32
    assert set(torch.unique(cubes).tolist()) <= {-1.0, 1.0}
    assert ((scales >= 0.01) & (scales <= 0.10)).all()
    occupied = (cubes > 0).flatten(1).float().mean(1)
    assert (occupied > 0).sum() >= 8  # nearly all cubes contain surface (a few may be the empty ones)


def test_evaluation_set_is_reproducible():
    a, sa = evaluation_cubes(6, seed=11)
    b, sb = evaluation_cubes(6, seed=11)
    c, _ = evaluation_cubes(6, seed=12)
    assert torch.equal(a, b) and torch.equal(sa, sb)
    assert not torch.equal(a, c)


def test_stream_batches_depend_only_on_seed_rank_and_step():
    config = CubeDataConfig()
    from_start = iter(CubeStream(config, batch_size=2, seed=3))
    next(from_start)
    second = next(from_start)
    resumed = next(iter(CubeStream(config, batch_size=2, seed=3, start_step=1)))
    assert second["step"] == resumed["step"] == 1
    assert torch.equal(second["cubes"], resumed["cubes"])
    other_rank = next(iter(CubeStream(config, batch_size=2, seed=3, rank=1, start_step=1)))
    assert not torch.equal(other_rank["cubes"], resumed["cubes"])


def test_sources_include_sample_meshes_primitives_and_composites():
    source = CubeSource(CubeDataConfig(num_composites=3))
    names = [m.name for m in source.meshes]
    assert {"bunny", "cow", "box", "torus", "composite-0"} <= set(names)
    for mesh in source.meshes:
        lo, hi = mesh.triangles.reshape(-1, 3).min(0), mesh.triangles.reshape(-1, 3).max(0)
        assert np.isclose((hi - lo).max(), 2.0) and np.allclose((hi + lo) / 2, 0, atol=1e-9)


def test_user_mesh_folder(tmp_path):
    nested = tmp_path / "a" / "b"
    nested.mkdir(parents=True)
    trimesh.creation.box().export(nested / "box.STL")
    (tmp_path / "broken.obj").write_text("this is not a mesh\n")
    with pytest.warns(UserWarning, match="skipped 1"):
        source = CubeSource(CubeDataConfig(mesh_dirs=(tmp_path,), sample_meshes=(), num_composites=0))
    assert [Path(m.name).name for m in source.groups[0]] == ["box.STL"]


# ----------------------------------------------------------------------------------------------------------------
# U-Net and prior


def test_unet_shapes_and_parameter_counts():
    paper = count_parameters(unet_preset("paper").setup())
    small = count_parameters(unet_preset("small").setup())
    print(f"U-Net parameters: paper {paper / 1e6:.3f} M, small {small / 1e6:.3f} M")
    assert abs(paper - 7.2e6) / 7.2e6 < 0.10
    assert 0.4e6 < small < 1.0e6
    net = unet_preset("small").setup()
    x = torch.randn(2, 1, 32, 32, 32)
    out = net(x, torch.tensor([3, 900]))
    assert out.shape == x.shape
    assert out.abs().max() == 0  # zero-initialised output conv
    conditioned = unet_preset("paper").setup()
    with pytest.raises(ValueError, match="scale"):
        conditioned(x[:1], 5)


def test_scheduler_matches_the_released_model():
    prior = CubePrior(prior_preset("tiny"))
    cfg = prior.scheduler.config
    assert cfg.num_train_timesteps == 1000 and cfg.beta_schedule == "linear" and cfg.prediction_type == "epsilon"
    assert prior.scheduler.betas[0].item() == pytest.approx(0.0015)
    assert prior.scheduler.betas[-1].item() == pytest.approx(0.05)
    assert prior.alphas_cumprod[10].item() == pytest.approx(0.981, abs=1e-3)
    assert prior.alphas_cumprod[50].item() == pytest.approx(0.871, abs=1e-3)


def _randomised(prior: CubePrior, seed: int = 0) -> CubePrior:
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in prior.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.1)
    return prior


def test_single_step_denoise_matches_diffusers_step():
    prior = _randomised(CubePrior(prior_preset("tiny"))).eval()
    x_t = torch.randn(2, 1, 32, 32, 32)
    ours = prior.single_step_denoise(x_t, 37)
    with torch.no_grad():
        theirs = prior.scheduler.step(prior(x_t, 37), 37, x_t).pred_original_sample
    assert torch.allclose(ours, theirs, atol=1e-5)
    per_cube = prior.single_step_denoise(x_t, torch.tensor([37, 500]))
    assert torch.allclose(per_cube[0], ours[0], atol=1e-6) and not torch.allclose(per_cube[1], ours[1])


def test_training_loss_decreases():
    torch.manual_seed(0)
    # 16^3 cubes keep this fast; the network and loss are the same as at 32^3
    prior = CubePrior(CubePriorConfig(unet=dataclasses.replace(unet_preset("tiny"), resolution=16)))
    cubes, _ = evaluation_cubes(4, seed=2, config=CubeDataConfig(resolution=16))
    gen = torch.Generator().manual_seed(0)
    t_fixed = torch.tensor([50, 300, 600, 900])
    noise_fixed = torch.randn(cubes.shape, generator=gen)

    def held_out_loss() -> float:
        with torch.no_grad():
            x_t = prior.add_noise(cubes, noise_fixed, t_fixed)
            return torch.nn.functional.mse_loss(prior(x_t, t_fixed), noise_fixed).item()

    before = held_out_loss()
    optimizer = torch.optim.Adam(prior.parameters(), lr=3e-3)
    for _ in range(30):
        loss = prior.training_loss(cubes, generator=gen)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    after = held_out_loss()
    print(f"held-out diffusion loss {before:.3f} -> {after:.3f} after 30 steps")
    assert before == pytest.approx(1.0, abs=0.1)  # eps_theta = 0 at initialisation
    assert after < 0.8 * before, (before, after)


def test_save_load_round_trip_in_diffusers_format_without_pickle(tmp_path, monkeypatch):
    from diffusers import DDPMScheduler

    from prob3d_plugins.common.files import CheckpointError
    from prob3d_plugins.nerfbusters.unet3d import UNet3D

    prior = _randomised(CubePrior(prior_preset("tiny")), seed=4).eval()
    folder = prior.save_pretrained(tmp_path / "prior", meta={"step": 7})
    names = {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()}
    assert names == {
        "prob3d_cube_prior.json",
        "unet/config.json",
        "unet/diffusion_pytorch_model.safetensors",
        "scheduler/scheduler_config.json",
    }
    assert json.loads((folder / "unet" / "config.json").read_text())["channel_mults"] == [1, 2, 4]

    def no_pickle(*args, **kwargs):
        raise AssertionError("torch.load called")

    monkeypatch.setattr(torch, "load", no_pickle)
    loaded = CubePrior.load(folder)
    assert CubePrior.from_pretrained(folder)[1] == {"step": 7}
    x_t = torch.randn(1, 1, 32, 32, 32)
    # the weights round-trip bit for bit; the outputs to float rounding (the CPU's kernels may take another path
    # for the loaded tensors' memory: 8e-8 apart on one AMD EPYC)
    saved, back = prior.state_dict(), loaded.state_dict()
    assert saved.keys() == back.keys() and all(torch.equal(saved[k], back[k]) for k in saved)
    a, b = prior.single_step_denoise(x_t, 20), loaded.single_step_denoise(x_t, 20)
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert a.abs().sum() > 0
    assert loaded.config == prior.config
    assert not loaded.training and not any(p.requires_grad for p in loaded.parameters())  # frozen for DSDS
    # the parts are what a diffusers user expects
    unet = UNet3D.from_pretrained(folder, subfolder="unet")
    assert all(torch.equal(v, prior.unet.state_dict()[k]) for k, v in unet.state_dict().items())
    torch.testing.assert_close(unet(x_t, 20), prior(x_t, 20), rtol=1e-5, atol=1e-6)
    scheduler = DDPMScheduler.from_pretrained(folder, subfolder="scheduler")
    assert scheduler.config.beta_end == 0.05 and scheduler.config.prediction_type == "epsilon"
    # saving again replaces the folder; a folder that is not a prior is refused
    prior.save_pretrained(folder, meta={"step": 8})
    assert CubePrior.from_pretrained(folder)[1] == {"step": 8}
    other = tmp_path / "other"
    other.mkdir()
    with pytest.raises(CheckpointError, match="not a cube-prior folder"):
        prior.save_pretrained(other)
    (folder / "unet" / "diffusion_pytorch_model.safetensors").write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="cannot read the U-Net") as err:
        CubePrior.load(folder)
    assert "\n" not in str(err.value)


def _old_format_file(path: Path) -> tuple[CubePrior, Path]:
    """A random-init tiny prior written as the single-file ``torch.save`` dict of earlier versions."""
    from prob3d_plugins.common.files import atomic_save

    prior = _randomised(CubePrior(prior_preset("tiny")), seed=5).eval()
    state = {k: v.detach().cpu() for k, v in prior.state_dict().items()}
    old = {"format": "prob3d-cube-prior", "version": 1, "config": config_to_dict(prior.config)}
    old.update(state_dict=state, meta={"step": 3, "metrics": {"iou_t50": 0.5}})
    return prior, atomic_save(old, path)


def test_old_single_file_checkpoints_load_and_convert(tmp_path, capsys):
    prior, old = _old_format_file(tmp_path / "old.pt")
    x_t = torch.randn(2, 1, 32, 32, 32, generator=torch.Generator().manual_seed(1))
    t = torch.tensor([10, 200])
    expected = prior.single_step_denoise(x_t, t)
    assert torch.equal(CubePrior.load(old).single_step_denoise(x_t, t), expected)  # still loads
    new = tmp_path / "new"
    assert _run(["--convert", str(old), "--output-dir", str(new)]) == 0
    converted, meta = CubePrior.from_pretrained(new)
    assert torch.equal(converted.single_step_denoise(x_t, t), expected)
    assert cli.state_hash(converted) == cli.state_hash(prior)
    assert meta == {"step": 3, "metrics": {"iou_t50": 0.5}, "converted_from": "old.pt"}
    capsys.readouterr()
    assert _run(["--convert", str(old), "--output-dir", str(new)]) == 2  # no silent overwrite
    err = capsys.readouterr().err.strip()
    assert "exists" in err and "--overwrite" in err and "\n" not in err
    assert _run(["--convert", str(old), "--output-dir", str(new), "--overwrite"]) == 0
    (tmp_path / "junk.pt").write_bytes(b"junk")
    assert _run(["--convert", str(tmp_path / "junk.pt"), "--output-dir", str(tmp_path / "x")]) == 2
    assert "cannot read checkpoint" in capsys.readouterr().err and not (tmp_path / "x").exists()


class _Oracle(torch.nn.Module):
    """The exact noise predictor for a data set holding one cube: eps = (x_t - sqrt(ab_t) x*) / sqrt(1 - ab_t)."""

    def __init__(self, cube: torch.Tensor, alphas_cumprod: torch.Tensor) -> None:
        super().__init__()
        self.cube, self.ab = cube, alphas_cumprod

    def forward(self, x, t, scale=None):
        ab = self.ab[torch.as_tensor(t).long().reshape(-1)].reshape(-1, 1, 1, 1, 1)
        return (x - ab.sqrt() * self.cube) / (1 - ab).sqrt()


def test_samplers_recover_the_only_cube_of_an_oracle():
    prior = CubePrior(prior_preset("tiny")).eval()
    cube, _ = evaluation_cubes(1, seed=9)
    prior.unet = _Oracle(cube, prior.alphas_cumprod)
    gen = torch.Generator().manual_seed(0)
    for method, steps in (("ddim", 5), ("ddpm", 20)):
        x = prior.sample(2, steps=steps, method=method, generator=gen)
        assert x.shape == (2, 1, 32, 32, 32)
        assert torch.equal(x > 0, (cube > 0).expand_as(x)), method


# ----------------------------------------------------------------------------------------------------------------
# CLI

FAST = ["--model", "tiny", "--batch-size", "2", "--eval-cubes", "2", "--eval-samples", "0", "--no-progress"]


def _run(args: list[str]) -> int:
    return cli.main(args)


def test_cli_train_resume_and_sample(tmp_path, capsys):
    run = tmp_path / "run"
    assert _run(["--output-dir", str(run), "--steps", "3", "--checkpoint-every", "2", *FAST]) == 0
    assert {"run.json", "latest.pt", "final", "tb"} <= {p.name for p in run.iterdir()}
    assert read_weights(run / "latest.pt")["meta"]["step"] == 3
    assert (run / "final" / "unet" / "diffusion_pytorch_model.safetensors").is_file()
    assert CubePrior.from_pretrained(run / "final")[1]["step"] == 3
    # a second start into the same folder is refused unless resumed
    assert _run(["--output-dir", str(run), "--steps", "5", *FAST]) == 2
    assert "pass --resume" in capsys.readouterr().err
    assert _run(["--output-dir", str(run), "--steps", "5", "--resume", *FAST]) == 0
    record = json.loads((run / "run.json").read_text())
    assert record["step"] == 5 and CubePrior.from_pretrained(run / "final")[1]["step"] == 5
    assert {"iou_t50", "f1_t50", "iou_t200", "f1_t200"} <= set(record["metrics"])
    # resuming continues exactly: the weights equal those of an uninterrupted 5-step run
    straight = tmp_path / "straight"
    assert _run(["--output-dir", str(straight), "--steps", "5", *FAST]) == 0
    assert cli.state_hash(CubePrior.load(straight / "final")) == cli.state_hash(CubePrior.load(run / "final"))
    # sampling
    samples = tmp_path / "samples"
    assert (
        _run(["--output-dir", str(samples), "--sample", "2", "--sample-steps", "2", "--checkpoint", str(run / "final")])
        == 0
    )
    assert (samples / "samples.png").stat().st_size > 0
    plys = sorted(samples.glob("sample_*.ply"))
    assert plys and len(trimesh.load(plys[0]).faces) > 0


def test_cli_init_weights_continues_a_saved_prior_from_its_step(tmp_path, capsys):
    """``--init-weights`` starts from a saved prior's weights and step (a prior without its ``latest.pt``, like the
    shipped one): at that step it is unchanged, beyond it it trains on, and another preset is a one-line error."""
    first = tmp_path / "first"
    assert _run(["--output-dir", str(first), "--steps", "3", *FAST]) == 0
    source = cli.state_hash(CubePrior.load(first / "final"))
    same = tmp_path / "same"
    assert _run(["--output-dir", str(same), "--steps", "3", "--init-weights", str(first / "final"), *FAST]) == 0
    assert cli.state_hash(CubePrior.load(same / "final")) == source
    more = tmp_path / "more"
    assert _run(["--output-dir", str(more), "--steps", "5", "--init-weights", str(first / "final"), *FAST]) == 0
    record = json.loads((more / "run.json").read_text())
    meta = CubePrior.from_pretrained(more / "final")[1]
    assert record["step"] == 5 and record["init_step"] == 3 and meta["step"] == 5 and meta["init_step"] == 3
    assert cli.state_hash(CubePrior.load(more / "final")) != source
    fresh = tmp_path / "fresh"
    assert _run(["--output-dir", str(fresh), "--steps", "2", *FAST]) == 0
    assert cli.state_hash(CubePrior.load(fresh / "final")) != cli.state_hash(CubePrior.load(more / "final"))
    small = [a if a != "tiny" else "small" for a in FAST]
    assert (
        _run(["--output-dir", str(tmp_path / "x"), "--steps", "4", "--init-weights", str(first / "final"), *small]) == 2
    )
    err = capsys.readouterr().err.strip()
    assert "not the --model preset's" in err and "\n" not in err
    assert _run(["--output-dir", str(tmp_path / "y"), "--init-weights", str(tmp_path / "nope"), *FAST]) == 2
    assert "not found" in capsys.readouterr().err


def test_cli_one_line_errors(tmp_path, capsys):
    cases = [
        (
            ["--output-dir", str(tmp_path / "a"), "--mesh-dir", str(tmp_path / "missing"), *FAST],
            "mesh folder not found",
        ),
        (["--output-dir", str(tmp_path / "b"), "--mesh-dir", str(tmp_path), *FAST], "no meshes"),
        (
            ["--output-dir", str(tmp_path / "c"), "--sample", "1", "--checkpoint", str(tmp_path / "nope.pt")],
            "not found",
        ),
    ]
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    cases.append(
        (
            ["--output-dir", str(tmp_path / "d"), "--sample", "1", "--checkpoint", str(tmp_path / "bad.pt")],
            "cannot read",
        )
    )
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    cases.append((["--output-dir", str(foreign), *FAST], "holds no prob3d-train-cube-prior run"))
    for args, message in cases:
        assert _run(args) == 2, args
        err = capsys.readouterr().err.strip()
        assert err.startswith("prob3d-train-cube-prior: error:") and message in err and "\n" not in err, err
    assert (foreign / "notes.txt").read_text() == "keep me"


def test_cli_two_processes_with_gloo_end_with_identical_weights(tmp_path):
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    cmd += [
        "-m",
        "prob3d_plugins.scripts.train_cube_prior",
        "--output-dir",
        str(out),
        "--steps",
        "2",
        "--write-state-hash",
    ]
    cmd += [*FAST, "--device", "cpu"]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    hashes = [(out / f"state_hash_rank{r}.txt").read_text().strip() for r in range(2)]
    assert hashes[0] == hashes[1]
    assert json.loads((out / "run.json").read_text())["world_size"] == 2
    torch.manual_seed(0)  # the run's initial weights (seed 0): training must have changed them
    assert cli.state_hash(CubePrior(prior_preset("tiny"))) != hashes[0]
    assert cli.state_hash(CubePrior.load(out / "final")) == hashes[0]


# ----------------------------------------------------------------------------------------------------------------
# the shipped prior

SHIPPED = Path(__file__).resolve().parents[1] / "data" / "cube_prior"
SHIPPED_STATE_HASH = "2c008e21da246c00b2f82deb335d8b5d561df0ad33a3a05eb14f8328db65806b"
"""``state_hash`` of the shipped 1265-step prior."""


def test_shipped_prior_is_the_continued_run_and_denoises_better_than_its_input():
    """The shipped prior is the 1265-step continuation (``--init-weights``) of the 419-step prior converted from
    ``cube_prior.pt`` (its exact weights), and its one-step x0 from t = 200 recovers held-out cubes far better than
    thresholding the noisy input (the criterion it was shipped on, ``compare-priors``)."""
    from prob3d_plugins.nerfbusters.cube_data import evaluation_cubes

    prior, meta = CubePrior.from_pretrained(SHIPPED)
    assert cli.state_hash(prior) == SHIPPED_STATE_HASH
    assert meta["step"] == 1265 and meta["init_step"] == 419 and meta["model"] == "small"
    cubes, scales = evaluation_cubes(8, seed=4321)
    scores, _ = cli.validate(prior.eval(), cubes, scales, (200,), seed=4321)
    assert scores["iou_t200"] > 0.85 and scores["iou_t200"] > scores["iou_t200_input"] + 0.4


def test_shipped_prior_deletes_floaters_and_keeps_a_surface():
    from prob3d_plugins.nerfbusters.losses import NOISED_DSDS, RELEASED_DSDS, THESIS_DSDS, dsds_targets

    prior = CubePrior.load(SHIPPED)
    assert CubePrior.from_pretrained(SHIPPED)[1]["model"] == "small"
    density = torch.zeros(2, 32, 32, 32)
    density[:, :, :, 14:16] = 1.0  # a sheet two voxels thick
    rng = np.random.default_rng(0)
    floaters = torch.zeros_like(density, dtype=torch.bool)
    for i in range(2):
        for x, y, z in zip(rng.integers(0, 32, 12), rng.integers(0, 32, 12), rng.integers(0, 10, 12), strict=True):
            floaters[i, x, y, z] = True  # isolated voxels away from the sheet
    density[floaters] = 1.0
    sheet = (density > 0.5) & ~floaters
    for settings in (RELEASED_DSDS, THESIS_DSDS, NOISED_DSDS):
        kwargs = {k: v for k, v in settings.items() if k != "w"}
        x0 = dsds_targets(prior, density, generator=torch.Generator().manual_seed(0), **kwargs)
        assert (x0[floaters] > 0).float().mean() < 0.25, settings  # the prior calls most floaters empty
        assert (x0[sheet] > 0).float().mean() > 0.95, settings  # and keeps the surface
        assert ((x0 > 0) & (density < 0.5)).float().mean() < 0.01, settings  # without inventing occupancy
