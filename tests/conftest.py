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
