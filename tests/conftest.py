"""Shared fixtures: the shipped demo scene read by the two-video parser."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import pytest

DEMO = Path(__file__).resolve().parents[1] / "data" / "demo"


def demo_evaluator(**parser_options):
    """(ProtocolEvaluator over data/demo's evaluation video, its eval InputDataset)."""
    from nerfstudio.data.datasets.base_dataset import InputDataset

    from prob3d_plugins.protocol.dataparser import NerfbustersDataParserConfig
    from prob3d_plugins.protocol.evaluate import ProtocolEvaluator

    parser = NerfbustersDataParserConfig(data=DEMO, **parser_options).setup()
    dataset = InputDataset(parser.get_dataparser_outputs("test"))
    return ProtocolEvaluator(dataset, "cpu", use_lpips=False), dataset


@pytest.fixture(scope="session")
def demo_protocol():
    """The frustum-count (paper) evaluator of the demo scene."""
    return demo_evaluator()


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch thread for a module: on a busy 2-core machine OpenMP's spinning threads slow small convolutions
    down ~10x."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# ----------------------------------------------------------------------------------------------------------------------
# The `slow` marker: tests that run a nerfstudio Trainer, a subprocess or torchrun. The marker is put on at collection
# from what the test and the fixtures it uses (transitively) call, so a new test is marked as soon as it does one of
# these things. `pytest -m "not slow"` is the quick development loop; the README's test command runs everything.
# ----------------------------------------------------------------------------------------------------------------------

import inspect  # noqa: E402
import re  # noqa: E402

SLOW_CALLS = re.compile(
    r"subprocess\.(run|Popen|check_call|check_output)|torch\.distributed\.run|torchrun|train_loop\(|"
    r"\bTrainer\b|\.setup\(local_rank|trainer\.train\(|\btrainer\.setup\(|nerfstudio\.scripts\.train import"
)
"""What makes a test slow: a nerfstudio Trainer (built, set up or run, also through ns-train's ``main``), a subprocess,
torchrun. Other slow tests (pycolmap reconstructions, the end-to-end recipe) carry ``@pytest.mark.slow`` themselves."""


def _source(func) -> str:
    try:
        return inspect.getsource(func)
    except (OSError, TypeError):
        return ""


def _is_slow(item) -> bool:
    seen: set = set()
    todo = [getattr(item, "function", None)]
    info = getattr(item, "_fixtureinfo", None)
    defs = dict(info.name2fixturedefs) if info is not None else {}
    for name in getattr(info, "names_closure", ()):
        for fixturedef in defs.get(name, ()):
            todo.append(fixturedef.func)
    module = inspect.getmodule(getattr(item, "function", None))
    while todo:
        func = todo.pop()
        if func is None or id(func) in seen:
            continue
        seen.add(id(func))
        src = _source(func)
        if SLOW_CALLS.search(src):
            return True
        # helpers of the test module that the function calls (e.g. `_run(...)` building a Trainer)
        for called in re.findall(r"\b(_?[A-Za-z]\w*)\(", src):
            helper = getattr(module, called, None)
            if inspect.isfunction(helper) and inspect.getmodule(helper) is module:
                todo.append(helper)
    return False


def pytest_configure(config) -> None:
    config.addinivalue_line("markers", "slow: runs a nerfstudio Trainer, a subprocess or torchrun")


def pytest_collection_modifyitems(config, items) -> None:
    for item in items:
        if item.get_closest_marker("slow") is None and _is_slow(item):
            item.add_marker(pytest.mark.slow)


# ----------------------------------------------------------------------------------------------------------------------
# Tiny training configs: one factory for the tests that train a method for a few steps on a toy scene.
# ----------------------------------------------------------------------------------------------------------------------


def _tiny_config(
    method,
    data: Path,
    out: Path,
    iterations: int,
    *,
    dataparser=None,
    rays: int = 256,
    eval_rays: Optional[int] = -1,
    eval_chunk: Optional[int] = 4096,
    torch_implementation: bool = True,
    camera_optimizer_mode: Optional[str] = None,
    mixed_precision: Optional[bool] = False,
    experiment_name: Optional[str] = "toy",
    **model,
):
    """A copy of ``method`` (a registered method name or a ``TrainerConfig``) that trains ``iterations`` steps on the
    CPU on ``data``, writing under ``out``: ``rays`` rays per training batch (``eval_rays`` per evaluation batch; -1:
    the same, None: the method's), no intermediate evaluation, TensorBoard logging. ``eval_chunk`` rays per chunk of
    a full-image render and ``mixed_precision`` (None: the method's); ``torch_implementation`` picks the pure-torch
    hash grids of models that have an ``implementation`` field; ``camera_optimizer_mode`` sets the model's camera
    optimiser mode (None: the method's). Other keywords set fields of the model config."""
    import copy

    from nerfstudio.configs.method_configs import all_methods

    config = copy.deepcopy(all_methods[method] if isinstance(method, str) else method)
    dm = config.pipeline.datamanager
    if dataparser is not None:
        dm.dataparser = copy.deepcopy(dataparser)
    dm.data = data
    dm.train_num_rays_per_batch = rays
    if eval_rays is not None:
        dm.eval_num_rays_per_batch = rays if eval_rays == -1 else eval_rays
    model_config = config.pipeline.model
    if torch_implementation and hasattr(model_config, "implementation"):
        model_config.implementation = "torch"
    if eval_chunk is not None:
        model_config.eval_num_rays_per_chunk = eval_chunk
    if camera_optimizer_mode is not None:
        model_config.camera_optimizer.mode = camera_optimizer_mode
    for key, value in model.items():
        if not hasattr(model_config, key):
            raise AttributeError(f"{type(model_config).__name__} has no field {key!r}")
        setattr(model_config, key, value)
    config.max_num_iterations = config.steps_per_save = iterations
    config.steps_per_eval_batch = config.steps_per_eval_image = config.steps_per_eval_all_images = 10_000
    config.machine.device_type = "cpu"
    config.vis = "tensorboard"
    if mixed_precision is not None:
        config.mixed_precision = mixed_precision
    config.output_dir = out
    if experiment_name is not None:
        config.experiment_name = experiment_name
    config.set_timestamp()
    return config


@pytest.fixture(scope="session")
def tiny_config():
    """The tiny-config factory :func:`_tiny_config`: ``tiny_config("nerfacto", data, out, 2, rays=128, ...)``."""
    return _tiny_config
