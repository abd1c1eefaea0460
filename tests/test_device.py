"""The one device rule (:mod:`prob3d_plugins.common.device`), and that every device choice in prob3d uses it."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
import torch

from prob3d_plugins.common import device as device_mod
from prob3d_plugins.common.device import DeviceError, DeviceUnavailableError, default_device_type, resolve_device
from prob3d_plugins.common.errors import Prob3dError

REPO_ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def no_cuda(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 0)


@pytest.fixture
def two_gpus(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)


@pytest.mark.parametrize("name", [None, "auto", "AUTO", ""])
def test_automatic_choice_is_the_cpu_without_cuda(no_cuda: None, name: str | None) -> None:
    assert resolve_device(name) == torch.device("cpu") and resolve_device(name, local_rank=3).type == "cpu"
    assert default_device_type() == "cpu"


def test_automatic_choice_is_this_ranks_gpu_with_cuda(two_gpus: None) -> None:
    assert resolve_device() == torch.device("cuda", 0) and resolve_device("auto", local_rank=1) == torch.device(
        "cuda", 1
    )
    assert resolve_device("cuda", local_rank=1) == torch.device("cuda", 1)  # no index: this process's device
    assert resolve_device("cuda:0", local_rank=1) == torch.device("cuda", 0)  # an index is kept
    assert default_device_type() == "cuda"
    with pytest.raises(DeviceUnavailableError, match="2 CUDA device"):
        resolve_device("cuda:2")


@pytest.mark.parametrize("name", ["cuda", "cuda:0", torch.device("cuda")])
def test_explicit_cuda_without_cuda_is_one_line_never_the_cpu(no_cuda: None, name: str | torch.device) -> None:
    with pytest.raises(DeviceUnavailableError, match="CUDA is not available") as err:
        resolve_device(name, option="--device")
    message = str(err.value)
    assert isinstance(err.value, Prob3dError) and isinstance(err.value, DeviceError) and "\n" not in message
    assert "--device cpu" in message and torch.__version__ in err.value.reason


def test_the_cpu_and_bad_names(no_cuda: None) -> None:
    assert resolve_device("cpu") == torch.device("cpu") and resolve_device(torch.device("cpu")).type == "cpu"
    with pytest.raises(DeviceError, match="unknown device") as err:
        resolve_device("gpu0", option="--device")
    assert not isinstance(err.value, DeviceUnavailableError) and "'gpu0'" in str(err.value)
    with pytest.raises(DeviceError, match="unsupported device type 'meta'"):
        resolve_device("meta")
    if not torch.backends.mps.is_available():
        with pytest.raises(DeviceUnavailableError, match="MPS is not available"):
            resolve_device("mps")


def test_the_option_is_named_in_the_message(no_cuda: None) -> None:
    with pytest.raises(DeviceUnavailableError, match=r"^--machine\.device-type cuda was asked for") as err:
        resolve_device("cuda", option="--machine.device-type")
    assert "use --machine.device-type cpu" in str(err.value)


def _device_choices(path: Path) -> list[str]:
    """Places in ``path`` that pick a device from ``torch.cuda.is_available()`` themselves."""
    tree = ast.parse(path.read_text())
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.IfExp) and "cuda.is_available" in ast.unparse(node.test):
            found.append(f"{path.relative_to(REPO_ROOT)}:{node.lineno}")
    return found


def test_one_device_resolver_in_the_package() -> None:
    """No ``"cuda" if torch.cuda.is_available() else "cpu"`` outside :mod:`prob3d_plugins.common.device`."""
    here = Path(device_mod.__file__).resolve()
    files = [p for p in (REPO_ROOT / "prob3d_plugins").rglob("*.py") if p.resolve() != here]
    files += sorted((REPO_ROOT / "method_configs").glob("*.py"))
    assert [place for path in files for place in _device_choices(path)] == []
    assert _device_choices(here)  # the rule itself is found by the same search
