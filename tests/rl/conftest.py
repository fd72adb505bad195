"""Shared set-up of the connav_rl tests: without the ``rl`` extra they are not collected.

`pip install "connav_env[dev]"` without ``[rl]`` has no torch; the environment's tests
must still run there, so this folder is left out instead of failing at import.
"""

from __future__ import annotations

import importlib.util
from importlib.util import find_spec
from pathlib import Path

import pytest

_RL_MODULES = ("torch", "torchrl", "tensordict", "hydra")

collect_ignore_glob = [] if all(find_spec(m) is not None for m in _RL_MODULES) else ["test_*.py"]


@pytest.fixture(scope="module")
def one_torch_thread():
    """Tiny tensors: intra-op threads only add synchronisation (and slow down shared CI)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _experiment_script(name: str):
    """``experiments/<name>.py`` imported as a module (a script, not part of a package)."""
    path = Path(__file__).resolve().parents[2] / "experiments" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def experiment_script():
    """A loader of the scripts under ``experiments/``: ``experiment_script("compare_runs")``."""
    return _experiment_script
