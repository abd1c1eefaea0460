"""K-Planes on a scene in nerfstudio's own layout (auto-scaled poses: cameras at the unit box's edge, a floor reaching
past them): the contraction is picked from the data, both settings train, and contracted samples stay in the box."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import torch

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def orbit(tmp_path_factory) -> Path:
    from prob3d_plugins.scenes.orbit import OrbitOptions, make_orbit_scene

    out = tmp_path_factory.mktemp("orbit") / "scene"
    make_orbit_scene(OrbitOptions(out=out, resolution=24, num_train=12, num_eval=2))
    return out


@pytest.fixture
def contraction_config(tiny_config):
    """``contraction_config(data, out, iterations, contracted)``: the shared tiny config of ``kplanes-small`` on an
    orbit scene read by nerfstudio's own parser, with ``is_contracted`` set (None: picked from the data)."""
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    def make(data: Path, out: Path, iterations: int, contracted):
        parser = NerfstudioDataParserConfig(eval_mode="filename")
        options = dict(eval_rays=None, eval_chunk=None, torch_implementation=False, mixed_precision=None)
        options.update(experiment_name=None)
        return tiny_config(
            "kplanes-small", data, out, iterations, dataparser=parser, **options, is_contracted=contracted
        )

    return make


def _loss(pipeline, bundle, batch) -> float:
    pipeline.eval()
    with torch.no_grad():
        loss = pipeline.model.get_loss_dict(pipeline.model(bundle), batch)["rgb"]
    pipeline.train()
    return float(loss)


def test_contraction_is_picked_from_the_data_and_said(orbit, tmp_path, capsys, contraction_config):
    from nerfstudio.data.scene_box import SceneBox

    trainer = contraction_config(orbit, tmp_path, 1, None).setup(local_rank=0, world_size=1)
    trainer.setup()
    out = " ".join(capsys.readouterr().out.split())
    assert trainer.pipeline.model.config.is_contracted is True
    assert "contracting the scene" in out and "is-contracted False" in out
    # bounded object data (cameras outside the box) stays bounded, and says so
    model_cfg = copy.deepcopy(trainer.config.pipeline.model)
    model_cfg.is_contracted = None
    far = torch.tensor([[3.0, 0.0, 0.0], [0.0, -3.0, 0.5]])
    box = SceneBox(aabb=torch.tensor([[-1.0] * 3, [1.0] * 3]))
    model = model_cfg.setup(scene_box=box, num_train_data=2, metadata={"train_camera_origins": far})
    assert model.config.is_contracted is False
    assert "bounded scene" in capsys.readouterr().out
    # a parser that marks its scene bounded (prob3d-scene toy rooms) keeps it bounded whatever the cameras
    model = model_cfg.setup(
        scene_box=box, num_train_data=2, metadata={"train_camera_origins": far * 0.1, "bounded_scene": True}
    )
    assert model.config.is_contracted is False and "the parser marks it bounded" in " ".join(
        capsys.readouterr().out.split()
    )
    # an explicit False on unbounded data keeps the warning, whose advice is the default
    trainer = contraction_config(orbit, tmp_path, 1, False).setup(local_rank=0, world_size=1)
    trainer.setup()
    out = " ".join(capsys.readouterr().out.split())
    assert trainer.pipeline.model.config.is_contracted is False and "unbounded capture" in out


@pytest.mark.parametrize("contracted", [None, False])
def test_both_settings_lower_the_loss_and_contracted_samples_stay_in_the_box(
    orbit, tmp_path, contracted, contraction_config
):
    from nerfstudio.field_components.spatial_distortions import SceneContraction

    from prob3d_plugins.kplanes.field import kplanes_inputs

    torch.manual_seed(0)
    trainer = contraction_config(orbit, tmp_path, 40, contracted).setup(local_rank=0, world_size=1)
    trainer.setup()
    pipeline = trainer.pipeline
    bundle, batch = pipeline.datamanager.next_train(0)
    before = _loss(pipeline, bundle, batch)
    trainer.train()
    after = _loss(pipeline, bundle, batch)
    assert after < 0.7 * before, (before, after)
    model = pipeline.model
    if model.config.is_contracted:
        model.eval()
        with torch.no_grad():
            ray_bundle = model.collider(bundle)
            samples, _, _ = model.proposal_sampler(ray_bundle, density_fns=model._density_fns(ray_bundle))
        positions = samples.frustums.get_positions()
        contracted_pos = SceneContraction(order=float("inf"))(positions)
        assert float(contracted_pos.abs().max()) < 2.0
        _, inside = kplanes_inputs(positions, None, model.scene_box.aabb, model.field.spatial_distortion, 3)
        assert bool(inside.all())
        # the near plane does not cut the object away: most rays start well before the first surface (~1 unit)
        assert float(ray_bundle.nears.max()) < 0.1
