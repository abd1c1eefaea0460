"""One persistence base and one trainer for both diffusion priors (``prob3d_plugins.common.diffusion_prior``,
``prob3d_plugins.common.prior_trainer``): both priors save and load through the same code, round-trip bit for bit,
refuse each other's files, and train, checkpoint and resume through the same loop."""

from __future__ import annotations

import json

import pytest
import torch

from prob3d_plugins.common.diffusion_prior import DiffusionPrior
from prob3d_plugins.common.files import CheckpointError
from prob3d_plugins.common.prior_trainer import LATEST, PriorTrainer, state_hash, step_seed
from prob3d_plugins.nerfbusters.cube_prior import CubePrior
from prob3d_plugins.nerfbusters.cube_prior import prior_preset as cube_preset
from prob3d_plugins.triplane.latent_prior import LatentPrior
from prob3d_plugins.triplane.latent_prior import prior_preset as latent_preset

SHAPE = (4, 4, 4)


def _randomised(prior: DiffusionPrior, seed: int) -> DiffusionPrior:
    """The U-Nets zero-initialise their output layers; random weights make a round trip meaningful."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in prior.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.05)
    return prior


def _priors() -> list[DiffusionPrior]:
    return [_randomised(CubePrior(cube_preset("tiny")), 1), _randomised(LatentPrior(latent_preset("tiny", SHAPE)), 2)]


def test_both_priors_persist_through_the_same_base():
    for cls in (CubePrior, LatentPrior):
        assert issubclass(cls, DiffusionPrior)
        for name in (
            "save",
            "save_pretrained",
            "from_pretrained",
            "load_with_meta",
            "read_weights",
            "weights",
            "convert",
        ):
            assert name in vars(DiffusionPrior) and name not in vars(cls), (cls, name)  # the base's code, not a copy
    assert CubePrior.format != LatentPrior.format and CubePrior.pretrained_file != LatentPrior.pretrained_file


@pytest.mark.parametrize("index", [0, 1])
def test_folder_and_single_file_round_trips_are_bit_for_bit(tmp_path, index):
    prior = _priors()[index].eval()
    cls = type(prior)
    folder = prior.save(tmp_path / "prior", meta={"step": 3, "note": "x"})
    names = {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()}
    assert names == {
        prior.pretrained_file,
        "unet/config.json",
        "unet/diffusion_pytorch_model.safetensors",
        "scheduler/scheduler_config.json",
    }
    assert sorted(p.name for p in tmp_path.iterdir()) == ["prior"]  # no temporary folder left behind
    doc = json.loads((folder / prior.pretrained_file).read_text())
    assert doc["format"] == cls.format and doc["version"] == 2 and doc["meta"] == {"step": 3, "note": "x"}
    loaded, meta = cls.load_with_meta(folder)
    assert meta == {"step": 3, "note": "x"} and loaded.config == prior.config
    assert state_hash(loaded) == state_hash(prior)
    assert torch.equal(loaded.alphas_cumprod, prior.alphas_cumprod)
    frozen = cls.load(folder)
    assert not frozen.training and not any(p.requires_grad for p in frozen.parameters())
    single = tmp_path / "old.pt"
    torch.save(prior.weights({"step": 4}), single)
    again, meta = cls.load_with_meta(single)
    assert meta == {"step": 4} and state_hash(again) == state_hash(prior)
    converted = cls.convert(single, tmp_path / "converted")
    assert state_hash(cls.load(converted)) == state_hash(prior)


def test_priors_refuse_each_others_files(tmp_path):
    cube, latent = _priors()
    cube_dir, latent_dir = cube.save(tmp_path / "cube"), latent.save(tmp_path / "latent")
    with pytest.raises(CheckpointError, match="cannot read latent-prior folder"):
        LatentPrior.load(cube_dir)
    with pytest.raises(CheckpointError, match="cannot read cube-prior folder"):
        CubePrior.load(latent_dir)
    with pytest.raises(CheckpointError, match="not a cube-prior folder"):
        cube.save(latent_dir)  # never overwrites the other prior's folder
    torch.save(latent.weights(), tmp_path / "latent.pt")
    with pytest.raises(CheckpointError, match="is not a prob3d-cube-prior weights file"):
        CubePrior.load(tmp_path / "latent.pt")
    assert state_hash(LatentPrior.load(latent_dir)) == state_hash(latent)


def _trainer(prior: LatentPrior, out, steps: int, data: torch.Tensor, checkpoint_every: int = 2) -> PriorTrainer:
    def loss(step, seed, net):
        gen = torch.Generator().manual_seed(seed)
        return prior.training_loss(data[torch.randint(0, len(data), (4,), generator=gen)], generator=gen, net=net)

    return PriorTrainer(
        prior, loss, out, steps=steps, lr=1e-3, seed=0, seed_salt=7, checkpoint_every=checkpoint_every, progress=False
    )


def test_trainer_checkpoints_and_resumes_exactly(tmp_path):
    data = torch.tanh(torch.randn(8, *SHAPE, generator=torch.Generator().manual_seed(0)))
    torch.manual_seed(0)
    start = LatentPrior(latent_preset("tiny", SHAPE))
    initial = state_hash(start)

    def fresh() -> LatentPrior:
        prior = LatentPrior(latent_preset("tiny", SHAPE))
        prior.load_state_dict(start.state_dict())
        return prior

    straight = _trainer(fresh(), tmp_path / "straight", 5, data)
    result = straight.run()
    assert result.step == 5 and result.loss == result.loss and state_hash(straight.prior) != initial
    first = _trainer(fresh(), tmp_path / "run", 3, data)
    first.run()
    meta = LatentPrior.read_weights(tmp_path / "run" / LATEST)["meta"]
    assert meta["step"] == 3 and set(meta) == {"step", "train_seconds", "loss", "metrics"}
    resumed = _trainer(fresh(), tmp_path / "run", 5, data)
    assert resumed.resume()["step"] == 3 and resumed.start_step == 3
    assert resumed.run().step == 5
    assert state_hash(resumed.prior) == state_hash(straight.prior)  # as if never interrupted
    other = _trainer(LatentPrior(latent_preset("small", SHAPE)), tmp_path / "run", 5, data)
    with pytest.raises(CheckpointError, match="was written for another prior configuration"):
        other.resume()
    assert step_seed(0, 0, 1, 7) != step_seed(0, 1, 1, 7) != step_seed(0, 0, 2, 7)
