"""scripts/learning_curves.py: validation curves of training runs, read from their metrics.csv."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).parents[1] / "scripts" / "learning_curves.py"
HEADER = "step,epoch,loss,active,d_ap,d_an,lr,inputs_per_s,val_recall_1,val_recall_1pct,val_chance_1,val_chance_1pct"


def _run(folder: Path, val: dict[int, float], steps: int = 12) -> Path:
    folder.mkdir()
    lines = [HEADER]
    for s in range(1, steps + 1):
        v = val.get(s)
        tail = ",,," if v is None else f"{v},0.9,0.04,0.5"
        lines.append(f"{s},{s / 10},{1.0 / s},1.0,0.3,0.2,0.001,100,{tail}")
    (folder / "metrics.csv").write_text("\n".join(lines) + "\n")
    return folder


def _script(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=120)


def test_best_validation_and_png(tmp_path: Path) -> None:
    a = _run(tmp_path / "a", {4: 0.10, 8: 0.35, 12: 0.20})
    b = _run(tmp_path / "b", {6: 0.05, 12: 0.07})
    out = tmp_path / "img" / "curves.png"
    p = _script(str(a), str(b), "--labels", "first", "second", "--out", str(out), "--window", "4")
    assert p.returncode == 0, p.stderr
    assert "first: best validation R@1 35.0 % at step 8 (chance 4.0 %), last 20.0 % at step 12" in p.stdout
    assert "second: best validation R@1 7.0 % at step 12" in p.stdout
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_errors_name_the_file(tmp_path: Path) -> None:
    p = _script(str(tmp_path / "nothing"), "--out", str(tmp_path / "x.png"))
    assert p.returncode != 0 and "nothing: not found" in p.stderr
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "metrics.csv").write_text("a,b\n1,2\n")
    p = _script(str(bad), "--out", str(tmp_path / "x.png"))
    assert p.returncode != 0 and "expected orchnet's metrics.csv columns" in p.stderr
    a = _run(tmp_path / "a", {4: 0.1})
    p = _script(str(a), "--labels", "x", "y", "--out", str(tmp_path / "x.png"))
    assert p.returncode != 0 and "2 labels for 1 runs" in p.stderr
    assert not (tmp_path / "x.png").exists()
