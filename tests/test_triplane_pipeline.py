"""The triplane-latent pipeline end to end on a tiny collection: nerfstudio training (registry, trainer, ns-eval),
the prior CLI (one process and two gloo processes), the posterior CLI for every observation kind, and bad input."""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
from pathlib import Path

import imageio.v2 as imageio
import pytest
import torch
from nerfstudio.configs.method_configs import all_methods
from prob3d_plugins.method_configs import triplane_latent as tl

from prob3d_plugins.scripts.make_scene import main as make_scene
from prob3d_plugins.scripts.posterior import main as posterior
from prob3d_plugins.scripts.train_latent_prior import main as train_prior
from prob3d_plugins.triplane.dataparser import CollectionDataParserConfig, instance_names
from prob3d_plugins.triplane.latent_prior import LatentPrior, prior_preset
from prob3d_plugins.triplane.model import TriplaneLatentModelConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")
PRIOR_FAST = ["--model", "tiny", "--batch-size", "4", "--num-views", "1", "--sample-steps", "3", "--no-progress"]


def test_methods_and_dataparser_are_registered():
    from nerfstudio.data.dataparsers.base_dataparser import DataParserConfig  # noqa: F401
    from nerfstudio.plugins.registry_dataparser import discover_dataparsers

    for name in ("triplane-latent", "triplane-latent-small"):
        assert isinstance(all_methods[name].pipeline.model, TriplaneLatentModelConfig), name
    groups = all_methods["triplane-latent"].optimizers
    assert set(groups) == {"latents", "decoders"}
    assert groups["latents"]["optimizer"].lr != groups["decoders"]["optimizer"].lr
    assert "prob3d-collection" in discover_dataparsers()[0]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A tiny collection (2 training + 1 held-out instance, 16 px) and a 60-step auto-decoder run on it."""
    root = tmp_path_factory.mktemp("triplane")
    data = root / "collection"
    args = ["collection", "--output-dir", str(data), "--num-instances", "3", "--num-heldout", "1", "--num-train", "4"]
    assert make_scene([*args, "--num-eval", "1", "--resolution", "16", "--no-progress"]) == 0
    config = copy.deepcopy(tl.triplane_latent_small_method.config)
    config.pipeline.datamanager.data = data
    config.pipeline.datamanager.dataparser = CollectionDataParserConfig(data=data)
    config.pipeline.datamanager.train_num_rays_per_batch = 256
    config.pipeline.model.num_samples = 16
    config.max_num_iterations = 60
    config.steps_per_save = 60
    config.steps_per_eval_batch = 10_000
    config.machine.device_type = "cpu"
    config.vis = "tensorboard"
    config.output_dir = root / "outputs"
    config.set_timestamp()
    # as ns-train does before it builds the trainer (python, numpy and torch): the loss check must not depend on the
    # draw, nor on what earlier tests in the same process drew
    from nerfstudio.scripts.train import _set_random_seed

    _set_random_seed(config.machine.seed)
    torch.manual_seed(0)  # the decoders' and latents' initialisation too
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    model = trainer.pipeline.model
    torch.manual_seed(0)
    bundle, batch = trainer.pipeline.datamanager.next_train(0)
    scene = bundle.metadata["scene_index"].reshape(-1)

    def per_scene_loss() -> list[float]:
        model.eval()
        with torch.no_grad():
            rgb = model(bundle)["rgb"]
        model.train()
        err = (rgb - batch["image"][:, :3]).square().mean(-1)
        return [float(err[scene == s].mean()) for s in range(2)]

    before = per_scene_loss()
    trainer.train()
    after = per_scene_loss()
    config.save_config()
    return {
        "root": root,
        "data": data,
        "config": config.get_base_dir() / "config.yml",
        "before": before,
        "after": after,
        "trainer": trainer,
    }


def test_auto_decoding_two_scenes_lowers_both_losses_and_never_loads_heldout(run):
    assert all(a < 0.9 * b for a, b in zip(run["after"], run["before"], strict=True)), (run["before"], run["after"])
    pipeline = run["trainer"].pipeline
    heldout = instance_names(run["data"], "heldout")[0]
    for dataset in (pipeline.datamanager.train_dataset, pipeline.datamanager.eval_dataset):
        assert not any(heldout in str(p) for p in dataset.image_filenames)
        assert dataset.metadata["scene_names"] == instance_names(run["data"], "train")
    assert set(pipeline.datamanager.train_dataset.cameras.metadata["scene_index"].reshape(-1).tolist()) == {0, 1}
    ckpt = next((run["config"].parent / "nerfstudio_models").glob("step-*.ckpt"))
    state = torch.load(ckpt, map_location="cpu", weights_only=True)["pipeline"]
    assert state["_model.latents.weight"].shape == (2, 8 * 8 * 8)


def test_ns_eval_reports_psnr(run, tmp_path):
    from nerfstudio.scripts.eval import ComputePSNR

    out = tmp_path / "eval.json"
    ComputePSNR(load_config=run["config"], output_path=out).main()
    results = json.loads(out.read_text())
    assert results["method_name"] == "triplane-latent-small" and 3.0 < results["results"]["psnr"] < 60.0


@pytest.fixture(scope="module")
def prior_path(run):
    out = run["root"] / "prior"
    assert (
        train_prior(
            [
                "--load-config",
                str(run["config"]),
                "--output-dir",
                str(out),
                "--steps",
                "20",
                "--num-samples",
                "2",
                *PRIOR_FAST,
            ]
        )
        == 0
    )
    assert (out / "samples.png").is_file() and (out / "latest.pt").is_file()
    return out / "final"


def test_prior_cli_resume_and_errors(run, prior_path, capsys):
    out = prior_path.parent
    assert json.loads((out / "run.json").read_text())["step"] == 20
    assert (
        train_prior(
            [
                "--load-config",
                str(run["config"]),
                "--output-dir",
                str(out),
                "--steps",
                "25",
                "--resume",
                "--num-samples",
                "0",
                *PRIOR_FAST,
            ]
        )
        == 0
    )
    assert json.loads((out / "run.json").read_text())["step"] == 25
    capsys.readouterr()
    assert (
        train_prior(["--load-config", str(run["config"]), "--output-dir", str(out), "--steps", "5", *PRIOR_FAST]) == 2
    )
    assert "pass --resume" in capsys.readouterr().err
    assert (
        train_prior(
            ["--load-config", str(run["root"] / "nope.yml"), "--output-dir", str(run["root"] / "p2"), *PRIOR_FAST]
        )
        == 2
    )
    assert "--load-config" in (err := capsys.readouterr().err) and "nope.yml: not found" in err


@pytest.mark.parametrize(
    "observe",
    [
        ["views:k=1"],
        ["pixels:frac=0.2,views=2"],
        ["depth:n=4,views=2"],
        ["noisy:sigma=0.1,k=2"],
        ["views:k=1", "depth:n=2"],
    ],
)
def test_posterior_cli_every_observation_kind(run, prior_path, tmp_path, observe):
    out = tmp_path / "post"
    args = [
        "--load-config",
        str(run["config"]),
        "--prior",
        str(prior_path),
        "--scene",
        instance_names(run["data"], "heldout")[0],
    ]
    for spec in observe:
        args += ["--observe", spec]
    args += ["--num-samples", "2", "--steps", "3", "--map-steps", "3", "--nerf-steps", "3", "--output-dir", str(out)]
    args += ["--rerun", "--finetune-steps", "2"] if len(observe) == 2 else ["--finetune-steps", "0"]
    assert posterior(args) == 0
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["observations"] == observe
    post = doc["posterior"]
    for key in ("psnr_mean", "psnr_best_of_n", "mean_std", "ause_rmse", "nll", "spearman", "seconds_per_sample"):
        assert key in post
    assert set(doc["baselines"]) == {"max-likelihood", "nerf", "prior"}
    assert (out / "std_frame_eval_00000.png").is_file() and (out / "sample01_frame_eval_00000_depth.png").is_file()
    assert (out / "posterior.rrd").is_file() == (len(observe) == 2)
    std_png = imageio.imread(out / "std_frame_eval_00000.png")
    render = imageio.imread(out / "mean_frame_eval_00000.png")
    assert std_png.shape[1] > std_png.shape[0] and std_png.shape[0] > render.shape[0]  # a figure with a colour bar


@pytest.mark.parametrize("sampler", ["guided-finetune", "dps"])
def test_prior_baseline_starts_from_the_posterior_noise(run, prior_path, monkeypatch, sampler):
    from prob3d_plugins.triplane import samplers
    from prob3d_plugins.triplane.autodecoder import load_autodecoder
    from prob3d_plugins.triplane.latent_prior import LatentPrior as Prior
    from prob3d_plugins.triplane.observations import parse_observation
    from prob3d_plugins.triplane.posterior_run import PosteriorSettings, run_posterior

    ad = load_autodecoder(run["config"])
    prior = Prior.load(prior_path, expected_shape=tuple(ad.latents.shape[1:]))
    seen = []
    original_sample, original_ddim, original_dps = Prior.sample, samplers.ddim_sample, samplers.dps_sample

    def recording(self, n, steps=50, generator=None, guidance=None, noise=None, callback=None):
        seen.append(("prior", guidance is not None, noise.clone()))
        return original_sample(self, n, steps, generator, guidance, noise, callback)

    def recording_ddim(prior, noise, steps, guidance, generator, callback=None):
        seen.append(("posterior", guidance is not None, noise.clone()))
        return original_ddim(prior, noise, steps, guidance, generator, callback)

    def recording_dps(prior, noise, steps, guidance, generator, callback=None):
        seen.append(("posterior", guidance is not None, noise.clone()))
        return original_dps(prior, noise, steps, guidance, generator, callback)

    monkeypatch.setattr(Prior, "sample", recording)
    monkeypatch.setattr(samplers, "ddim_sample", recording_ddim)
    monkeypatch.setattr(samplers, "dps_sample", recording_dps)
    settings = PosteriorSettings(
        sampler=sampler, num_samples=2, steps=2, finetune_steps=0, baselines=("prior",), progress=False
    )
    heldout = instance_names(run["data"], "heldout")[0]
    run_posterior(ad, prior, heldout, [parse_observation("views:k=1")], settings, query_views=1)
    (kind, guided, posterior_noise), (base, unguided, prior_noise) = seen
    assert (kind, base) == ("posterior", "prior") and guided and not unguided and posterior_noise.shape[0] == 2
    assert torch.equal(posterior_noise, prior_noise)


def test_posterior_cli_bad_input(run, prior_path, tmp_path, capsys):
    base = [
        "--load-config",
        str(run["config"]),
        "--prior",
        str(prior_path),
        "--output-dir",
        str(tmp_path / "p"),
        "--steps",
        "2",
    ]
    heldout = instance_names(run["data"], "heldout")[0]
    train_scene = instance_names(run["data"], "train")[0]
    other = tmp_path / "other_prior"
    LatentPrior(prior_preset("tiny", (4, 4, 4))).save(other)
    cases = [
        (["--scene", "instance_09999", "--observe", "views:k=1"], "not in the collection"),
        (["--scene", train_scene, "--observe", "views:k=1"], "is a 'train' instance"),
        (["--scene", heldout, "--observe", "views:k=5"], "asks for 5 views; the instance has 4"),
        (["--scene", heldout, "--observe", "pixels:frac=0.1,views=9"], "asks for 9 views"),
        (["--scene", heldout, "--observe", "depth:n=100000"], "depth points"),
        (["--scene", heldout, "--observe", "noisy:sigma=0"], "sigma must be > 0"),
        (["--scene", heldout], "at least one --observe"),
    ]
    for extra, message in cases:
        assert posterior([*base, *extra]) == 2, extra
        err = capsys.readouterr().err.strip()
        assert err.startswith("prob3d-posterior: error:") and message in err and "\n" not in err, err
    args = ["--load-config", str(run["config"]), "--prior", str(other), "--scene", heldout, "--observe", "views:k=1"]
    assert posterior(args) == 2
    assert "trained on latents of shape (4, 4, 4)" in capsys.readouterr().err
    earlier = tmp_path / "earlier"
    earlier.mkdir()
    (earlier / "metrics.json").write_text("{}")
    args = [
        "--load-config",
        str(run["config"]),
        "--prior",
        str(prior_path),
        "--scene",
        heldout,
        "--observe",
        "views:k=1",
    ]
    assert posterior([*args, "--output-dir", str(earlier)]) == 2
    assert "pass --overwrite" in capsys.readouterr().err and (earlier / "metrics.json").read_text() == "{}"


def test_prior_trains_with_two_gloo_processes(run, tmp_path):
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    cmd += [
        "-m",
        "prob3d_plugins.scripts.train_latent_prior",
        "--load-config",
        str(run["config"]),
        "--output-dir",
        str(out),
        "--steps",
        "3",
    ]
    cmd += [*PRIOR_FAST, "--num-samples", "0", "--device", "cpu", "--write-state-hash"]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    hashes = [(out / f"state_hash_rank{r}.txt").read_text().strip() for r in range(2)]
    assert hashes[0] == hashes[1]
    assert json.loads((out / "run.json").read_text())["world_size"] == 2
    assert (out / "final" / "unet" / "diffusion_pytorch_model.safetensors").is_file()


def test_auto_decoder_trains_with_two_gloo_processes(run, tmp_path):
    """nerfstudio's multi-device path (``--machine.num-devices 2``) with its own Trainer: each rank holds half of the
    latent table and trains only its scenes, the decoders stay identical (DDP all-reduce), and the posterior side
    merges the two latent shards."""
    from prob3d_plugins.triplane.autodecoder import load_autodecoder

    out = tmp_path / "ddp"
    out.mkdir()
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    worker = Path(__file__).with_name("ddp_autodecoder_worker.py")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", str(worker)]
    done = subprocess.run(
        [*cmd, str(run["data"]), str(out)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        cwd=Path(__file__).parents[1],
    )
    assert done.returncode == 0, done.stderr[-3000:]
    ranks = [json.loads((out / f"rank{r}.json").read_text()) for r in range(2)]
    assert [r["owned"] for r in ranks] == [[0], [1]] and all(r["rows"] == 1 for r in ranks)
    assert all(r["latent_change"] > 0 for r in ranks)
    assert ranks[0]["decoder_sha"] == ranks[1]["decoder_sha"]
    # wrapped by the pipeline's own CPU-aware DDP; nerfstudio's module-level DDP name is left as it was
    assert all(r["wrapped_in"] == "CpuAwareDDP" and r["module_ddp_untouched"] for r in ranks)
    ad = load_autodecoder(out / "collection" / "triplane-latent-small" / "ddp" / "config.yml")
    assert ad.latents.shape[0] == 2 and torch.isfinite(ad.latents).all()
