"""Training on many orchards: several datasets, `--orchards N` simulated ones, and the held-out new orchard."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from orchnet.config import load_config
from orchnet.errors import ConfigError

sys.path.insert(0, str(Path(__file__).parent))
from test_hostile import one_error_line, orchnet  # noqa: E402
from train_toy import write_toy_orchard  # noqa: E402

#: --orchards 2 on the tiny preset in a few seconds: short runs (160 place frames, 2 lanes), coarse rays
FAST_ORCHARDS = {
    "sim": {"max_frames": 160, "n_azimuth": 90, "surround_rows": 0},
    "train": {"orchard_ranges": {"rows_delta": [-1, -1], "row_length_scale": [0.8, 1.0]}},
}


@pytest.fixture(scope="module")
def toys(tmp_path_factory) -> list[Path]:
    """Two toy orchards driven along the SAME coordinates (x 0..60 m, y 0): unrelated trees, equal poses."""
    root = tmp_path_factory.mktemp("toys")
    return [write_toy_orchard(root / f"toy{k}", seed=k) for k in range(2)]


def _twin_orchards(out: Path) -> list[Path]:
    """Two orchards with identical poses; inside each, every pass runs 1.5 m beside the previous one.

    So a frame's closest revisit in its own orchard is >= 1.5 m away, while the other orchard has a
    frame at exactly its position (0 m): a search over both orchards' frames would pair the two."""
    from orchnet.data.native import write_native

    poses = []
    for k in range(3):
        for x in np.linspace(0, 60, 30)[:: 1 if k % 2 == 0 else -1]:
            pose = np.eye(4)
            pose[:3, 3] = [x, 1.5 * k, 0.0]
            poses.append(pose)
    poses = np.stack(poses)
    out_dirs = []
    for seed in range(2):
        rng = np.random.default_rng(seed)
        trees = np.column_stack([rng.uniform(-20, 80, 300), rng.uniform(-12, 15, 300), rng.uniform(0, 3, 300)])
        scans = []
        for pose in poses:
            local = trees - pose[:3, 3]
            local = local[(np.abs(local[:, 0]) < 15) & (np.abs(local[:, 1]) < 15)]
            scans.append(np.column_stack([local, rng.uniform(0, 1, len(local))]).astype(np.float32))
        n = len(poses)
        t = np.arange(n, dtype=np.float64) * 0.5
        out_dirs.append(write_native(out / f"twin{seed}", scans, poses, t, np.zeros(n, np.int64), {"source": "test"}))
    return out_dirs


def _cfg(**train):
    return load_config("tiny", overrides={"gt.window": 10, **{f"train.{k}": v for k, v in train.items()}})


def test_triplets_stay_within_one_orchard(tmp_path):
    from orchnet.data import load_sequence
    from orchnet.groundtruth import ground_truth_for
    from orchnet.train.data import OrchardsSampler, TripletSampler, split_anchors

    cfg = _cfg(negatives=5, anchors_per_step=6, loss="lazy_quadruplet")
    gts = [ground_truth_for(load_sequence(t), cfg.gt) for t in _twin_orchards(tmp_path)]
    splits = [split_anchors(g, cfg.train) for g in gts]
    parts = [TripletSampler(g, s, cfg.train, with_other=True) for g, s in zip(gts, splits)]
    sampler = OrchardsSampler(parts, cfg.train)
    n0 = gts[0].n_frames
    assert list(sampler.offsets) == [0, n0]
    positions = np.concatenate([g.positions for g in gts])
    held = set()
    for k, s in enumerate(splits):
        held |= {int(f) + k * n0 for f in np.concatenate([s.val, s.test])}
    seen = set()
    for step in range(2 * sampler.steps_per_epoch):
        plan = sampler.plan(step)
        assert plan.negatives.shape == (6, 5) and plan.others.shape == (6,)
        assert not (set(plan.frames().tolist()) & held)
        for a, p, negs, o in zip(plan.anchors, plan.positives, plan.negatives, plan.others):
            d = int(a >= n0)
            seen.add(d)
            # the positive, the negatives and the other frame are all frames of the anchor's orchard
            assert {int(p >= n0), int(o >= n0), *(int(x >= n0) for x in negs)} == {d}
            # the positive is the closest usable positive inside its own orchard (independent search)
            g, off = gts[d], d * n0
            pos = g.positives_of(a - off)
            pos = pos[~np.isin(pos + off, list(held))]
            assert p - off == pos[np.argmin(np.linalg.norm(g.positions[pos] - g.positions[a - off], axis=1))]
            # the other orchard has a frame at the anchor's own position, closer than the positive taken (>= 1.5 m):
            # a search over both orchards' frames would have taken that one
            other = np.arange(n0, 2 * n0) if d == 0 else np.arange(n0)
            nearest = np.linalg.norm(positions[other] - positions[a], axis=1).min()
            assert nearest == 0.0 and np.linalg.norm(positions[p] - positions[a]) >= 1.5 - 1e-9
    assert seen == {0, 1}  # both orchards' anchors train
    # the plan is a pure function of (seed, step)
    again = OrchardsSampler([TripletSampler(g, s, cfg.train, with_other=True) for g, s in zip(gts, splits)], cfg.train)
    assert np.array_equal(again.plan(3).frames(), sampler.plan(3).frames())


def test_train_on_two_datasets_through_the_cli(toys, tmp_path):
    import torch

    conf = tmp_path / "c.yaml"
    conf.write_text(yaml.safe_dump({"gt": {"window": 10}, "train": {"anchors_per_step": 4}}))
    run = tmp_path / "run"
    args = ["train", "--preset", "tiny", "--config", conf, "--dataset", toys[0], "--dataset", toys[1]]
    proc = orchnet(*args, "--out", run, "--max-steps", "3", "--no-progress")
    assert proc.returncode == 0, proc.stderr
    meta = torch.load(run / "last.pt", weights_only=True)["meta"]
    assert meta["datasets"] == [str(t.resolve()) for t in toys] and meta["dataset"] == str(toys[0].resolve())
    assert len(meta["splits"]) == 2 and meta["split"] == meta["splits"][0] and meta["orchards"] == []
    summary = json.loads((run / "train_summary.json").read_text())
    assert summary["datasets"] == meta["datasets"] and summary["steps"] == 3
    # a resumed run keeps its datasets
    line = one_error_line(orchnet("train", "--resume", run, "--dataset", toys[0], "--max-steps", "4"))
    assert "was trained on" in line and str(toys[1].resolve()) in line
    proc = orchnet("train", "--resume", run, "--max-steps", "4", "--no-progress")
    assert proc.returncode == 0, proc.stderr
    assert torch.load(run / "last.pt", weights_only=True)["step"] == 4
    # `eval --anchors test` on either training dataset queries that dataset's own held-out anchors (the second
    # one was refused before: only the first dataset's split was looked up)
    for k, toy in enumerate(toys):
        proc = orchnet("eval", "--checkpoint", run, "--dataset", toy, "--anchors", "test", "--window", "10", "--json")
        assert proc.returncode == 0, proc.stderr
        res = json.loads(proc.stdout)
        n_test = len(meta["splits"][k]["test"])
        assert res["meta"]["queries"] == "test anchors" and res["meta"]["dataset"] == str(toy)
        assert res["n_queries"] == n_test - res["meta"].get("test_anchors_not_anchors", 0) > 0


def test_orchards_records_seeds_and_layouts(tmp_path):
    import torch

    from orchnet.train.orchards import draw_orchards

    conf = tmp_path / "fast.yaml"
    conf.write_text(yaml.safe_dump(FAST_ORCHARDS))
    run = tmp_path / "run"
    args = ["train", "--preset", "tiny", "--config", conf, "--orchards", "2", "--out", run, "--max-steps", "2"]
    proc = orchnet(*args, "--no-progress")
    assert proc.returncode == 0, proc.stderr
    records = json.loads((run / "orchards.json").read_text())
    assert len(records) == 2 and records[0]["seed"] != records[1]["seed"]
    assert json.loads((run / "train_summary.json").read_text())["orchards"] == records
    meta = torch.load(run / "best.pt", weights_only=True)["meta"]
    assert meta["orchards"] == records and meta["datasets"] == [r["dataset"] for r in records]
    tiny = load_config("tiny", conf)
    for r in records:
        # each dataset is the simulation the record names (its own meta.yaml), under the run's cache folder
        ds = Path(r["dataset"])
        assert ds.is_relative_to(run / "cache")
        sim_meta = yaml.safe_load((ds / "meta.yaml").read_text())
        assert sim_meta["seed"] == r["seed"]
        assert {k: sim_meta["sim"][k] for k in r["layout"]} == r["layout"]
        lay = r["layout"]
        assert lay["rows"] == tiny.sim.rows - 1
        assert 0.8 * tiny.sim.row_length_m <= lay["row_length_m"] <= 1.0 * tiny.sim.row_length_m
        assert 2.8 <= lay["row_spacing_m"] <= 5.5
        assert 0.7 * 0.95 - 1e-9 <= lay["tree_spacing_min_m"] < lay["tree_spacing_max_m"] <= 2.0 * 1.05 + 1e-9
    # the draw is a pure function of the config (the same orchards again, without simulating)
    cfg = load_config("tiny", conf, {"train.orchards": 2})
    assert [(o.seed, o.layout) for o in draw_orchards(cfg)] == [(r["seed"], r["layout"]) for r in records]
    other = load_config("tiny", conf, {"train.orchards": 2, "train.orchard_seed": 7})
    assert {o.seed for o in draw_orchards(other)}.isdisjoint({r["seed"] for r in records})


def test_orchard_ranges_are_checked():
    with pytest.raises(ConfigError, match="orchard_ranges"):
        load_config("tiny", overrides={"train.orchard_ranges.row_spacing_m": [5.0, 3.0]})
    from orchnet.train.orchards import draw_orchards

    cfg = load_config("tiny", overrides={"train.orchards": 1, "train.orchard_ranges.tree_height_m": [7.0, 8.0]})
    with pytest.raises(ConfigError, match="tree_height_m"):
        draw_orchards(cfg)


def _fake_dataset(folder: Path, seed: int, sim: dict) -> Path:
    folder.mkdir(parents=True)
    (folder / "meta.yaml").write_text(yaml.safe_dump({"seed": seed, "source": "orchnet-sim", "sim": sim}))
    return folder


def test_held_out_check_refuses_overlap(tmp_path):
    from orchnet.train.experiments import Orchard, check_new_orchard, new_orchard_config
    from orchnet.train.orchards import draw_orchards, layout_of

    cfg = load_config("tiny", overrides={"train.orchards": 3})
    drawn = draw_orchards(cfg)
    record = check_new_orchard(cfg, 0, None, None, 1000)
    assert record["test"]["seed"] == 1000 and record["test"]["layout"]["rows"] == cfg.sim.rows + 1
    assert [t["seed"] for t in record["training"]] == [0] + [o.seed for o in drawn]
    assert "differ" in record["held_out"]
    with pytest.raises(ConfigError, match="same simulator seed as the training bench orchard"):
        check_new_orchard(cfg, 0, None, None, 0)
    with pytest.raises(ConfigError, match=f"same simulator seed as the training {drawn[1].name}"):
        check_new_orchard(cfg, 0, None, None, drawn[1].seed)
    # a dataset with another seed but the bench orchard's layout is not a new orchard either
    same_layout = _fake_dataset(tmp_path / "b", 77, cfg.sim.model_dump(mode="json"))
    with pytest.raises(ConfigError, match="same layout"):
        check_new_orchard(cfg, 0, None, Orchard(same_layout, None), None)
    # nor is the bench's own autumn folder (recorded data: no seed, known by its folder)
    real = tmp_path / "real"
    real.mkdir()
    with pytest.raises(ConfigError, match="same dataset folder"):
        check_new_orchard(cfg, 0, real, Orchard(real, None), None)
    new = _fake_dataset(tmp_path / "n", 5, layout_of(new_orchard_config(cfg).sim))
    assert check_new_orchard(cfg, 0, None, Orchard(new, None), None)["test"]["seed"] == 5


def test_bench_refuses_a_new_orchard_seed_used_for_training(tmp_path):
    line = one_error_line(
        orchnet("bench", "--preset", "tiny", "--seed", "3", "--new-orchard-seed", "3", "--out", tmp_path / "b")
    )
    assert "new orchard (seed 3;" in line and "same simulator seed as the training bench orchard (seed 3;" in line
    assert not (tmp_path / "b").exists()  # refused before anything was simulated or written
