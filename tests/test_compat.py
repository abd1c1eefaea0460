"""Tests of :mod:`prob3d_plugins.common.compat` (CPU only, no network)."""

from __future__ import annotations

import ast
import contextlib
import dataclasses
import hashlib
import inspect
import json
import math
import os
import pickle
import pickletools
import socket
import subprocess
import sys
import urllib.request
import warnings
import zipfile
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Iterator

import imageio.v2 as imageio
import numpy as np
import pytest
import torch
from nerfstudio.configs.base_config import LocalWriterConfig, LoggingConfig, MachineConfig
from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManager, VanillaDataManagerConfig
from nerfstudio.data.dataparsers.blender_dataparser import BlenderDataParserConfig
from nerfstudio.data.scene_box import SceneBox
from nerfstudio.engine.optimizers import AdamOptimizerConfig
from nerfstudio.engine.schedulers import ExponentialDecaySchedulerConfig
from nerfstudio.engine.trainer import TrainerConfig
from nerfstudio.models.nerfacto import NerfactoModelConfig
from nerfstudio.pipelines.base_pipeline import VanillaPipeline, VanillaPipelineConfig

from prob3d_plugins.common import compat
from prob3d_plugins.common.device import resolve_device
from prob3d_plugins.common.errors import Prob3dError

REPO_ROOT = Path(__file__).resolve().parents[1]
ALEXNET_FILE = "alexnet-owt-7be5be79.pth"

compat.apply()


# ----------------------------------------------------------------------------------------------------------------------
# helpers and fixtures
# ----------------------------------------------------------------------------------------------------------------------


def _block_network(mp: pytest.MonkeyPatch) -> list:
    attempts: list = []

    def refuse(*args: Any, **kwargs: Any) -> None:
        attempts.append(args)
        raise OSError("network access blocked by test")

    mp.setattr(socket.socket, "connect", refuse)
    mp.setattr(socket, "create_connection", refuse)
    mp.setattr(urllib.request, "urlopen", refuse)
    mp.setattr(torch.hub, "urlopen", refuse)  # torch.hub binds urlopen at import
    mp.setattr(torch.hub, "download_url_to_file", refuse)
    return attempts


@pytest.fixture
def offline(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> SimpleNamespace:
    """No network, an empty TORCH_HOME, and a fresh once-per-process LPIPS warning."""
    attempts = _block_network(monkeypatch)
    home = tmp_path / "torch_home"
    monkeypatch.setenv("TORCH_HOME", str(home))
    monkeypatch.setattr(compat, "_WARNED_LPIPS", set())
    return SimpleNamespace(attempts=attempts, checkpoints=home / "hub" / "checkpoints")


def _make_blender_scene(root: Path, size: int = 16) -> Path:
    rng = np.random.default_rng(0)
    (root / "imgs").mkdir(parents=True)
    for split in ("train", "val", "test"):
        frames = []
        for i in range(2):
            angle = 2 * np.pi * i / 2 + 0.3
            pos = np.array([3 * np.cos(angle), 3 * np.sin(angle), 0.5])
            z = pos / np.linalg.norm(pos)
            x = np.cross([0.0, 0.0, 1.0], z)
            x /= np.linalg.norm(x)
            c2w = np.eye(4)
            c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = x, np.cross(z, x), z, pos
            img = (rng.random((size, size, 4)) * 255).astype(np.uint8)
            img[..., 3] = 255
            name = f"imgs/{split}_{i}"
            imageio.imwrite(root / f"{name}.png", img)
            frames.append({"file_path": f"./{name}", "transform_matrix": c2w.tolist()})
        (root / f"transforms_{split}.json").write_text(json.dumps({"camera_angle_x": 0.8, "frames": frames}))
    return root


def _tiny_nerfacto(**overrides: Any) -> NerfactoModelConfig:
    kwargs: dict = dict(
        implementation="torch",
        eval_num_rays_per_chunk=512,
        num_proposal_samples_per_ray=(8, 8),
        num_nerf_samples_per_ray=8,
        hidden_dim=16,
        hidden_dim_color=16,
        num_levels=4,
        log2_hashmap_size=10,
    )
    kwargs.update(overrides)
    return NerfactoModelConfig(**kwargs)


@pytest.fixture(scope="session")
def trained_run(tmp_path_factory: pytest.TempPathFactory) -> SimpleNamespace:
    """Train nerfstudio's nerfacto for 2 iterations on CPU, offline, and return its config and checkpoint."""
    from nerfstudio.scripts.train import train_loop

    root = tmp_path_factory.mktemp("nerfacto_run")
    data = _make_blender_scene(root / "data")
    with pytest.MonkeyPatch.context() as mp:
        _block_network(mp)
        mp.setenv("TORCH_HOME", str(root / "torch_home"))
        sched = {"optimizer": AdamOptimizerConfig(lr=1e-2, eps=1e-15)}
        config = TrainerConfig(
            method_name="nerfacto",
            experiment_name="exp",
            output_dir=root / "outputs",
            max_num_iterations=2,
            steps_per_save=1000,
            steps_per_eval_batch=1000,
            steps_per_eval_image=1000,
            steps_per_eval_all_images=100000,
            mixed_precision=True,
            vis="tensorboard",
            machine=MachineConfig(device_type="cpu"),
            logging=LoggingConfig(local_writer=LocalWriterConfig(enable=False)),
            pipeline=VanillaPipelineConfig(
                datamanager=VanillaDataManagerConfig(
                    dataparser=BlenderDataParserConfig(data=data),
                    train_num_rays_per_batch=64,
                    eval_num_rays_per_batch=64,
                ),
                model=_tiny_nerfacto(),
            ),
            optimizers={
                name: {**sched, "scheduler": ExponentialDecaySchedulerConfig(lr_final=1e-4, max_steps=100)}
                for name in ("proposal_networks", "fields", "camera_opt")
            },
        )
        config.set_timestamp()
        config.save_config()  # as ns-train does before training
        train_loop(local_rank=0, world_size=0, config=config)
    run_dir = config.get_base_dir()
    (ckpt,) = sorted((run_dir / "nerfstudio_models").glob("step-*.ckpt"))
    return SimpleNamespace(config=run_dir / "config.yml", ckpt=ckpt, root=root)


@contextlib.contextmanager
def _without_allowlist() -> Iterator[None]:
    saved = torch.serialization.get_safe_globals()
    torch.serialization.clear_safe_globals()
    try:
        yield
    finally:
        torch.serialization.clear_safe_globals()
        torch.serialization.add_safe_globals(saved)


def _pickle_globals(ckpt: Path) -> set:
    with zipfile.ZipFile(ckpt) as zf:
        data = zf.read(next(n for n in zf.namelist() if n.endswith("data.pkl")))
    ops = list(pickletools.genops(data))
    names = set()
    for i, (op, arg, _) in enumerate(ops):
        if op.name == "GLOBAL":
            names.add(arg.replace(" ", "."))
        elif op.name == "STACK_GLOBAL":
            names.add(f"{ops[i - 2][1]}.{ops[i - 1][1]}")
    return names


def _np1_scalar(*args: Any) -> None:  # pickled under this name, then renamed to numpy 1's name in the bytes
    raise AssertionError("never called")


class _Numpy1Scalar:
    """Pickles like a numpy-1 float64 scalar (``numpy.core.multiarray.scalar``) once the bytes are renamed."""

    def __init__(self, value: float) -> None:
        self.value = np.float64(value)

    def __reduce__(self) -> tuple:
        return (_np1_scalar, (self.value.dtype, self.value.tobytes()))


@pytest.fixture(scope="session")
def both_names_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A legacy-format checkpoint holding numpy scalars under both the numpy-2 and the numpy-1 global names."""
    path = tmp_path_factory.mktemp("ckpt") / "both_names.ckpt"
    state = {
        "step": 3,
        "schedulers": {"fields": {"_last_lr": [np.float64(0.25)]}},
        "optimizers": {"fields": {"param_groups": [{"lr": _Numpy1Scalar(0.75)}]}},
        "w": torch.arange(4.0),
    }
    torch.save(state, path, _use_new_zipfile_serialization=False)  # protocol-2 GLOBAL opcodes, plain bytes
    placeholder = f"{_np1_scalar.__module__}\n{_np1_scalar.__qualname__}\n".encode()
    raw = path.read_bytes()
    assert raw.count(placeholder) == 1
    path.write_bytes(raw.replace(placeholder, b"numpy.core.multiarray\nscalar\n"))
    return path


# ----------------------------------------------------------------------------------------------------------------------
# (a) torch_load
# ----------------------------------------------------------------------------------------------------------------------


def test_real_checkpoint_needs_exactly_the_allowlisted_numpy_globals(trained_run: SimpleNamespace) -> None:
    numpy_globals = {g for g in _pickle_globals(trained_run.ckpt) if g.startswith("numpy")}
    assert numpy_globals == {"numpy._core.multiarray.scalar", "numpy.dtype"}
    allowed = {name for entry in compat.torch_load_safe_globals() if isinstance(entry, tuple) for name in entry[1:]}
    assert numpy_globals - {"numpy.dtype"} <= allowed
    assert np.dtypes.Float64DType in compat.torch_load_safe_globals()  # BUILD of the float64 dtype needs it


def test_real_checkpoint_loads_only_with_the_fix(trained_run: SimpleNamespace) -> None:
    with _without_allowlist(), pytest.raises(pickle.UnpicklingError, match=r"numpy\._core\.multiarray\.scalar"):
        torch.load(trained_run.ckpt, map_location="cpu")
    compat.apply()
    state = torch.load(trained_run.ckpt, map_location="cpu")
    assert state["step"] == 1
    assert set(state) == {"step", "pipeline", "optimizers", "schedulers", "scalers"}
    last_lr = state["schedulers"]["fields"]["_last_lr"][0]
    assert isinstance(last_lr, np.float64) and 0 < last_lr < 1e-2
    assert any(k.startswith("_model.field") for k in state["pipeline"])


def test_numpy1_and_numpy2_scalar_names_both_load(both_names_ckpt: Path) -> None:
    raw = both_names_ckpt.read_bytes()
    assert b"numpy._core.multiarray\nscalar" in raw and b"numpy.core.multiarray\nscalar" in raw
    with _without_allowlist(), pytest.raises(pickle.UnpicklingError, match="numpy"):
        torch.load(both_names_ckpt, map_location="cpu")
    state = torch.load(both_names_ckpt, map_location="cpu")
    new, old = state["schedulers"]["fields"]["_last_lr"][0], state["optimizers"]["fields"]["param_groups"][0]["lr"]
    assert type(new) is np.float64 and new == 0.25
    assert type(old) is np.float64 and old == 0.75
    assert torch.equal(state["w"], torch.arange(4.0))


class _Evil:
    def __reduce__(self) -> tuple:
        return (os.getcwd, ())


def test_weights_only_is_still_enforced(tmp_path: Path) -> None:
    path = tmp_path / "evil.ckpt"
    torch.save({"step": 1, "x": _Evil()}, path)
    with pytest.raises(pickle.UnpicklingError, match="getcwd"):
        torch.load(path, map_location="cpu")


def test_eval_setup_loads_real_checkpoint_and_drops_lpips(trained_run: SimpleNamespace, offline: Any) -> None:
    from nerfstudio.utils.eval_utils import eval_setup

    def in_process_datamanager(config: TrainerConfig) -> TrainerConfig:
        # eval_setup swaps in the registered nerfacto's ParallelDataManager (worker processes): keep it in-process
        config.pipeline.datamanager._target = VanillaDataManager
        return config

    # eval_setup -> eval_load_checkpoint -> torch.load(path, map_location="cpu"), as in ns-eval / ns-render
    config, pipeline, ckpt_path, step = eval_setup(trained_run.config, update_config_callback=in_process_datamanager)
    assert ckpt_path == trained_run.ckpt and step == 1
    assert pipeline.model.lpips.is_placeholder
    reference = torch.load(trained_run.ckpt, map_location="cpu")["pipeline"]
    for key, value in pipeline.state_dict().items():
        if key in reference and key.startswith("_model.field"):
            assert torch.equal(value, reference[key]), key

    metrics, images = pipeline.get_eval_image_metrics_and_images(step=step)
    assert "psnr" in metrics and "img" in images and not any("lpips" in k for k in metrics)
    averaged = pipeline.get_average_eval_image_metrics(step=step, get_std=True)
    assert math.isfinite(averaged["psnr"]) and "psnr_std" in averaged
    assert not any("lpips" in k for k in averaged)
    assert offline.attempts == []


# ----------------------------------------------------------------------------------------------------------------------
# (b) lpips
# ----------------------------------------------------------------------------------------------------------------------


def _fake_eval_pipeline(model: Any, size: int = 64) -> SimpleNamespace:
    """The attributes VanillaPipeline.get_eval_image_metrics_and_images uses, around a real model."""
    gen = torch.Generator().manual_seed(0)
    rand = lambda *shape: torch.rand(*shape, generator=gen)  # noqa: E731
    outputs = {"rgb": rand(size, size, 3), "accumulation": rand(size, size, 1), "depth": rand(size, size, 1)}
    outputs.update({f"prop_depth_{i}": rand(size, size, 1) for i in range(2)})
    batch = {"image": rand(size, size, 3)}
    camera = SimpleNamespace(height=torch.tensor([[size]]), width=torch.tensor([[size]]), size=1)
    model.get_outputs_for_camera = lambda camera: outputs
    return SimpleNamespace(
        model=model,
        datamanager=SimpleNamespace(next_eval_image=lambda step: (camera, batch)),
        eval=lambda: None,
        train=lambda: None,
        outputs=outputs,
        batch=batch,
    )


def test_nerfacto_builds_offline_with_one_warning_and_no_lpips_metric(offline: Any) -> None:
    scene_box = SceneBox(aabb=torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        models = [NerfactoModelConfig(implementation="torch").setup(scene_box=scene_box, num_train_data=2)]
        models.append(_tiny_nerfacto().setup(scene_box=scene_box, num_train_data=2))
    lpips_warnings = [w for w in caught if issubclass(w.category, compat.LPIPSUnavailableWarning)]
    assert len(lpips_warnings) == 1
    message = str(lpips_warnings[0].message)
    assert ALEXNET_FILE in message and str(offline.checkpoints) in message
    assert f"https://download.pytorch.org/models/{ALEXNET_FILE}" in message
    assert offline.attempts == [] and not offline.checkpoints.exists()
    assert not compat.lpips_available()

    model = models[1]
    from torchmetrics.image.lpip import LearnedPerceptualImagePatchSimilarity

    # a subclass of torchmetrics' class, so isinstance checks on nerfstudio's models keep working offline
    assert model.lpips.is_placeholder and isinstance(model.lpips, compat._real_lpips_class())
    assert isinstance(model.lpips, LearnedPerceptualImagePatchSimilarity)
    assert not any(isinstance(m, torch.nn.Conv2d) for m in model.lpips.modules())  # no backbone was built
    fake = _fake_eval_pipeline(model)
    raw_metrics, _ = model.get_image_metrics_and_images(fake.outputs, fake.batch)
    assert math.isnan(raw_metrics["lpips"]) and math.isfinite(raw_metrics["psnr"])
    metrics, _ = VanillaPipeline.get_eval_image_metrics_and_images(fake, step=0)  # type: ignore[arg-type]
    assert "lpips" not in metrics and {"psnr", "ssim", "num_rays"} <= set(metrics)


def _write_fake_alexnet(path: Path) -> None:
    """Random AlexNet features; the classifier (unused by LPIPS) as stride-0 zeros to keep the file small."""
    import torchvision

    with torch.device("meta"):
        shapes = {k: v.shape for k, v in torchvision.models.alexnet().state_dict().items()}
    gen = torch.Generator().manual_seed(0)
    state = {
        k: torch.randn(shape, generator=gen) * 0.05 if k.startswith("features") else torch.zeros(1).expand(shape)
        for k, shape in shapes.items()
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(state, path)


def test_real_lpips_when_weights_are_cached(offline: Any) -> None:
    from torchmetrics.image.lpip import LearnedPerceptualImagePatchSimilarity

    weights = offline.checkpoints / ALEXNET_FILE
    assert compat.lpips_weights_path("alex") == weights
    _write_fake_alexnet(weights)
    assert hashlib.sha256(weights.read_bytes()).hexdigest()[:8] != "7be5be79"  # torchvision does not re-check it
    assert compat.lpips_available("alex") and not compat.lpips_available("vgg")

    scene_box = SceneBox(aabb=torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = _tiny_nerfacto().setup(scene_box=scene_box, num_train_data=2)
    assert not any(issubclass(w.category, compat.LPIPSUnavailableWarning) for w in caught)
    real_cls = compat._real_lpips_class()
    assert LearnedPerceptualImagePatchSimilarity is compat.offline_lpips_class()
    assert issubclass(compat.offline_lpips_class(), real_cls) and real_cls is not compat.offline_lpips_class()
    assert isinstance(model.lpips, real_cls) and not model.lpips.is_placeholder

    fake = _fake_eval_pipeline(model)
    metrics, _ = VanillaPipeline.get_eval_image_metrics_and_images(fake, step=0)  # type: ignore[arg-type]
    assert math.isfinite(metrics["lpips"]) and metrics["lpips"] > 0
    same = model.lpips(fake.batch["image"].permute(2, 0, 1)[None], fake.batch["image"].permute(2, 0, 1)[None])
    assert abs(float(same)) < 1e-6
    assert offline.attempts == []


# ----------------------------------------------------------------------------------------------------------------------
# (c) device
# ----------------------------------------------------------------------------------------------------------------------


def test_default_device_is_cuda_when_available_else_cpu(monkeypatch: pytest.MonkeyPatch) -> None:
    here = resolve_device().type
    assert here == ("cuda" if torch.cuda.is_available() else "cpu") == compat.default_device_type()
    assert MachineConfig().device_type == here
    assert dataclasses.fields(MachineConfig)[-1].name == "device_type"
    assert {f.name: f.default for f in dataclasses.fields(MachineConfig)}["device_type"] == here  # what tyro shows
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert MachineConfig().device_type == "cpu" and MachineConfig(seed=1).device_type == "cpu"
    # an explicit device is the user's choice: kept as given (checked where the Trainer uses it), never changed
    assert MachineConfig(device_type="cuda").device_type == "cuda"
    assert MachineConfig(42, 1, 1, 0, "auto", "cuda").device_type == "cuda"
    assert MachineConfig(device_type="mps").device_type == "mps"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert MachineConfig().device_type == "cuda" and compat.default_device_type() == "cuda"


def _trainer_config(tmp_path: Path, machine: MachineConfig) -> TrainerConfig:
    return TrainerConfig(method_name="prob3d-device-test", output_dir=tmp_path / "outputs", machine=machine)


@pytest.mark.parametrize("argv", [["ns-train", "nerfacto"], ["ns-train", "nerfacto", "--machine.device-type", "cpu"]])
def test_explicit_cuda_without_cuda_raises_in_process(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, argv: list
) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(sys, "argv", argv)  # the command line is never read: same rule in a notebook and in ns-train
    config = _trainer_config(tmp_path, MachineConfig(device_type="cuda"))
    assert config.machine.device_type == "cuda"
    with pytest.raises(compat.DeviceUnavailableError, match="CUDA is not available") as err:
        config.setup(local_rank=0, world_size=1)
    message = str(err.value)
    assert isinstance(err.value, Prob3dError) and "\n" not in message
    assert "'cuda'" in message and "--machine.device-type cpu" in message
    assert config.machine.device_type == "cuda" and not (tmp_path / "outputs").exists()
    config.machine.device_type = "cuda:0"  # set after construction (or read from a config.yml): checked the same way
    with pytest.raises(compat.DeviceUnavailableError):
        config.setup(local_rank=0, world_size=1)


def test_default_device_reaches_the_trainer(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    trainer = _trainer_config(tmp_path, MachineConfig()).setup(local_rank=0, world_size=1)
    assert trainer.device == "cpu" and trainer.mixed_precision is False
    assert _trainer_config(tmp_path, MachineConfig(device_type="cpu")).setup().device == "cpu"


def test_compat_and_device_never_read_the_command_line() -> None:
    from prob3d_plugins.common import device

    for module in (compat, device):
        tree = ast.parse(inspect.getsource(module))
        names = {node.attr for node in ast.walk(tree) if isinstance(node, ast.Attribute)}
        names |= {node.id for node in ast.walk(tree) if isinstance(node, ast.Name)}
        assert "argv" not in names and "orig_argv" not in names, module.__name__


def test_explicit_cuda_through_real_ns_train_exits_with_one_line(tmp_path: Path) -> None:
    if torch.cuda.is_available():
        pytest.skip("checks a machine without CUDA")
    ns_train = Path(sys.executable).with_name("ns-train")
    proc = subprocess.run(
        [str(ns_train), "kplanes-small", "--machine.device-type", "cuda", "--data", "/nonexistent-prob3d"],
        capture_output=True,
        text=True,
        timeout=300,
        env=dict(os.environ, PROB3D_TRACEBACK="0"),
        cwd=tmp_path,
    )
    assert proc.returncode != 0
    lines = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and "CUDA is not available" in lines[0], proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr


def test_registered_method_configs_and_cli_defaults() -> None:
    import tyro
    from nerfstudio.configs import method_configs as mc

    expected = compat.default_device_type()
    assert {cfg.machine.device_type for cfg in mc.method_configs.values()} == {expected}
    assert mc.all_methods["nerfacto"].machine.device_type == expected
    assert mc.all_methods["kplanes-small"].machine.device_type == expected
    assert tyro.cli(mc.AnnotatedBaseConfigUnion, args=["nerfacto"]).machine.device_type == expected
    for device in ("cpu", "cuda"):  # an explicit flag reaches the config as given
        args = ["nerfacto", "--machine.device-type", device]
        assert tyro.cli(mc.AnnotatedBaseConfigUnion, args=args).machine.device_type == device


# ----------------------------------------------------------------------------------------------------------------------
# one-line errors
# ----------------------------------------------------------------------------------------------------------------------


def test_hook_prints_one_line_only_for_the_prob3d_error_itself(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    from prob3d_plugins.common import errors

    seen: list = []
    monkeypatch.delenv(errors.TRACEBACK_ENV_VAR, raising=False)
    monkeypatch.setattr(sys, "excepthook", lambda *exc: seen.append(exc[1]))
    assert errors.install_one_line_errors()
    ours = compat.DeviceUnavailableError("machine.device_type is 'cuda', but CUDA is not available")
    sys.excepthook(type(ours), ours, None)
    assert capsys.readouterr().err == f"error: {ours} (set {errors.TRACEBACK_ENV_VAR}=1 for the traceback)\n"
    try:
        try:
            raise ours
        except Prob3dError:
            {}["missing"]  # an unrelated bug while the prob3d error is being handled
    except KeyError as unrelated:
        assert unrelated.__context__ is ours
        sys.excepthook(type(unrelated), unrelated, unrelated.__traceback__)
    try:
        raise RuntimeError("a caller's wrapper") from ours
    except RuntimeError as wrapped:
        sys.excepthook(type(wrapped), wrapped, wrapped.__traceback__)
    assert capsys.readouterr().err == ""  # both went to the previous hook, which prints their tracebacks
    assert [type(e) for e in seen] == [KeyError, RuntimeError]


def test_hook_is_installed_in_nerfstudio_commands_only() -> None:
    code = (
        "import sys; from prob3d_plugins.common import compat; before = compat.in_nerfstudio_command(); "
        "compat.apply(); plain = getattr(sys.excepthook, '_prob3d_one_line_errors', False); "
        "import nerfstudio.scripts.eval; compat.apply(); "
        "print('RESULT', before, plain, compat.in_nerfstudio_command(), "
        "getattr(sys.excepthook, '_prob3d_one_line_errors', False))"
    )
    env = dict(os.environ)
    env.pop("PROB3D_TRACEBACK", None)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = next(line for line in proc.stdout.splitlines() if line.startswith("RESULT"))
    assert result.split()[1:] == ["False", "False", "True", "True"]


# ----------------------------------------------------------------------------------------------------------------------
# docs/compat.md lists every fix
# ----------------------------------------------------------------------------------------------------------------------


def test_docs_list_every_fix_and_how_to_turn_it_off() -> None:
    text = (REPO_ROOT / "docs" / "compat.md").read_text()
    headings = {line.strip("# `").split("`")[0] for line in text.splitlines() if line.startswith("## ")}
    for name in compat.FIX_NAMES:
        assert f"`{name}`" in text and name in headings, name
        assert f"{compat.DISABLE_ENV_VAR}={name}" in text, name
    assert "moved_modules" in text and compat.DISABLE_ENV_VAR in text


# ----------------------------------------------------------------------------------------------------------------------
# switches and idempotency
# ----------------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        ("", set()),
        ("0", set()),
        ("all", {"torch_load", "lpips", "device"}),
        ("1", {"torch_load", "lpips", "device"}),
        ("lpips", {"lpips"}),
        (" torch_load , device ", {"torch_load", "device"}),
    ],
)
def test_disable_env_var_parsing(monkeypatch: pytest.MonkeyPatch, value: str, expected: set) -> None:
    monkeypatch.setenv(compat.DISABLE_ENV_VAR, value)
    assert compat.disabled_fixes() == expected


@pytest.mark.parametrize("name", compat.FIX_NAMES)
def test_env_var_skips_each_fix(monkeypatch: pytest.MonkeyPatch, name: str) -> None:
    called: list = []
    for fix in compat.FIX_NAMES:
        monkeypatch.setattr(compat, f"_fix_{fix}", lambda fix=fix: called.append(fix))
    monkeypatch.setenv(compat.DISABLE_ENV_VAR, name)
    result = compat.apply()
    assert result == {fix: fix != name for fix in compat.FIX_NAMES}
    assert sorted(called) == sorted(set(compat.FIX_NAMES) - {name})


_PROBE = r"""
import json, pickle, sys, torch
from prob3d_plugins.common import compat
compat.apply()  # before nerfstudio is imported: the pipeline patch must be deferred
from nerfstudio.configs.base_config import MachineConfig
from nerfstudio.pipelines.base_pipeline import VanillaPipeline
import torchmetrics.image.lpip as lpip
compat.offline_lpips(normalize=True)
out = {"device": MachineConfig().device_type,
       "lpips": lpip.LearnedPerceptualImagePatchSimilarity is compat.offline_lpips_class(),
       "pipeline": getattr(VanillaPipeline.get_average_eval_image_metrics, "_prob3d_compat_patched", False)}
for key, path in (("ckpt", sys.argv[1]), ("both_names", sys.argv[2])):
    try:
        torch.load(path, map_location="cpu")
        out[key] = "ok"
    except pickle.UnpicklingError as err:
        out[key] = "numpy" if "numpy" in str(err) else str(err)
print("RESULT" + json.dumps(out))
"""


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the CPU fallback")
def test_env_var_in_fresh_processes(trained_run: SimpleNamespace, both_names_ckpt: Path, tmp_path: Path) -> None:
    cases = {"all": None, "torch_load": None, "lpips,device": None}
    procs = {}
    for value in cases:
        env = dict(os.environ, PROB3D_DISABLE_COMPAT=value, TORCH_HOME=str(tmp_path / "th"))
        env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT), env.get("PYTHONPATH", "")])
        cmd = [sys.executable, "-c", _PROBE, str(trained_run.ckpt), str(both_names_ckpt)]
        procs[value] = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for value, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=120)
        assert proc.returncode == 0, stderr[-2000:]
        cases[value] = json.loads(next(line for line in stdout.splitlines() if line.startswith("RESULT"))[6:])
    assert cases["all"] == {
        "device": "cuda",
        "lpips": False,
        "pipeline": False,
        "ckpt": "numpy",
        "both_names": "numpy",
    }
    assert cases["torch_load"] == {
        "device": "cpu",
        "lpips": True,
        "pipeline": True,
        "ckpt": "numpy",
        "both_names": "numpy",
    }
    assert cases["lpips,device"] == {
        "device": "cuda",
        "lpips": False,
        "pipeline": False,
        "ckpt": "ok",
        "both_names": "ok",
    }


def test_apply_is_idempotent() -> None:
    import torchmetrics.image
    import torchmetrics.image.lpip

    compat.apply()
    names = ("get_eval_image_metrics_and_images", "get_average_image_metrics", "get_average_eval_image_metrics")
    before = (
        MachineConfig.__init__,
        [vars(VanillaPipeline)[n] for n in names],
        len(torch.serialization.get_safe_globals()),
    )
    assert compat.apply() == compat.apply() == {name: True for name in compat.FIX_NAMES}
    after = (
        MachineConfig.__init__,
        [vars(VanillaPipeline)[n] for n in names],
        len(torch.serialization.get_safe_globals()),
    )
    assert before == after
    from nerfstudio.engine.trainer import Trainer

    assert getattr(Trainer.__init__, compat._MARK) and not getattr(Trainer.__init__.__wrapped__, compat._MARK, False)
    for func in [MachineConfig.__init__, *before[1]]:
        assert getattr(func, compat._MARK) and not getattr(func.__wrapped__, compat._MARK, False)  # wrapped once
    assert torchmetrics.image.LearnedPerceptualImagePatchSimilarity is compat.offline_lpips_class()
    assert torchmetrics.image.lpip.LearnedPerceptualImagePatchSimilarity is compat.offline_lpips_class()
    assert MachineConfig().device_type == compat.default_device_type()
