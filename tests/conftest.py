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
def load_script():
    """Import a repository script (benchmarks/ or scripts/, not a package) by its path relative to the repository."""
    import importlib.util

    repo = Path(__file__).resolve().parents[1]

    def load(relpath: str):
        path = repo / relpath
        spec = importlib.util.spec_from_file_location(path.stem, path)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod

    return load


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


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    """An untrained model of the `tiny` config (torch seed 0) saved as a checkpoint: a detector's weights for tests."""
    import torch

    from orchnet.config import load_config
    from orchnet.models import build_model_from_config
    from orchnet.train.checkpoint import save_checkpoint

    cfg = load_config("tiny")
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("tiny_checkpoint") / "tiny.pt"
    save_checkpoint(path, build_model_from_config(cfg.model), cfg)
    return path


@pytest.fixture(scope="module")
def trained_run(tiny_orchard, tmp_path_factory) -> Path:
    """A finished two-step tiny run on the tiny autumn dataset, trained through the installed `orchnet`."""
    import subprocess
    import sys

    run = tmp_path_factory.mktemp("runs") / "run"
    cmd = [str(Path(sys.executable).with_name("orchnet")), "train", "--dataset", str(tiny_orchard["autumn"])]
    cmd += ["--out", str(run), "--preset", "tiny", "--max-steps", "2", "--no-progress"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return run


@pytest.fixture
def run_copy(trained_run, tmp_path) -> Path:
    """A copy of trained_run that a test may change."""
    import shutil

    return Path(shutil.copytree(trained_run, tmp_path / "run"))
