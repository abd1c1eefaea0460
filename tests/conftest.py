"""Shared fixtures: the shipped demo scene read by the two-video parser."""

from __future__ import annotations

from pathlib import Path

import pytest

DEMO = Path(__file__).resolve().parents[1] / "data" / "demo"


def demo_evaluator(**parser_options):
    """(ProtocolEvaluator over data/demo's evaluation video, its eval InputDataset)."""
    from nerfstudio.data.datasets.base_dataset import InputDataset

    from prob3d_plugins.dataparsers.nerfbusters_data import NerfbustersDataParserConfig
    from prob3d_plugins.evaluation.protocol import ProtocolEvaluator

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
