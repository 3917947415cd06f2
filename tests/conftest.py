from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
REALDATA = REPO.parent / "shared" / "realdata"


@pytest.fixture(scope="session")
def realdata() -> Path:
    if not REALDATA.is_dir():
        pytest.skip(f"real sample data not found at {REALDATA}")
    return REALDATA


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    """Tests run two workers on two cores and use tiny tensors: one intra-op thread each avoids
    OpenMP spin-waiting (up to 5x faster on a busy machine). Subprocesses keep torch's default."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


def run_cli(args: list[str]):
    """Run the orchnet CLI in-process like a user would; returns (exit code, stdout, stderr)."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "orchnet", *args], capture_output=True, text=True)
    return proc.returncode, proc.stdout, proc.stderr


@pytest.fixture(scope="session")
def tiny_orchard(tmp_path_factory) -> dict[str, Path]:
    """Both seasons of the simulator's `tiny` preset, seed 0: {"autumn": DIR, "summer": DIR}."""
    from orchnet.sim import simulate

    out = tmp_path_factory.mktemp("tiny_orchard")
    return simulate(out, preset="tiny", season="both", seed=0)
