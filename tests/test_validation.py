"""The held-out validation loss: which demos are held out, the loss, the best policy, resume, errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

import prism
from _features_helpers import write_demo_file
from prism.config import ConfigError
from prism.data.sampler import HistoryDataset
from prism.run_config import RunConfig
from prism.train import BEST_POLICY, VALIDATION_FILE, Trainer, train
from prism.training.validation import held_out_demos, validation_loss

LENGTHS = (14, 11, 9, 12, 10, 13)
DATA = dict(encoder_id="patch4", memory_steps=4, memory_stride=2, chunk_size=3, text_dim=16)


def _config(tmp_path: Path, demos: Path, name: str = "val", **train_fields) -> RunConfig:
    return RunConfig.from_dict({
        "name": name, "output_dir": str(tmp_path / "runs"), "seed": 1,
        "model": {"policy": "prism", "d_model": 16, "n_layers": 3, "n_heads": 2, "head_hidden": 32,
                  "memory_steps": 4},
        "data": {"path": str(demos), "encoder_id": "patch4", "memory_stride": 2, "chunk_size": 3, "text_dim": 16,
                 "val_demos": 2},
        "train": {"max_steps": 12, "batch_size": 4, "lr": 3e-3, "warmup_steps": 1, "log_every": 4,
                  "checkpoint_every": 3, "keep_checkpoints": 10, "val_every": 2, "progress": False,
                  "tensorboard": False, "device": "cpu", "threads": 1, "augment": {"proprio_noise_std": 0.01},
                  **train_fields}})


def _with(cfg: RunConfig, name: str | None = None, **sections) -> RunConfig:
    d = cfg.to_dict()
    for section, values in sections.items():
        d[section] = {**d[section], **values}
    if name is not None:
        d["name"] = name
    return RunConfig.from_dict(d)


@pytest.fixture
def demos(tmp_path) -> Path:
    return write_demo_file(tmp_path / "demos.hdf5", lengths=LENGTHS, textured=True)


def test_held_out_demos_are_spread_evenly_and_never_all_of_them():
    keys = [f"demo_{i}" for i in range(10)]
    assert held_out_demos(keys, 0) == []
    assert held_out_demos(keys, 1) == ["demo_5"]
    assert held_out_demos(keys, 2) == ["demo_2", "demo_7"]
    assert held_out_demos(keys, 5) == ["demo_1", "demo_3", "demo_5", "demo_7", "demo_9"]
    assert len(set(held_out_demos(keys, 9))) == 9
    with pytest.raises(ValueError, match="at least one must stay for training"):
        held_out_demos(keys, 10)


def test_a_dataset_reads_only_the_demos_it_is_given(demos):
    full = HistoryDataset(demos, **DATA)
    part = HistoryDataset(demos, **DATA, demos=["demo_4", "demo_1"])
    assert part.demo_keys == ["demo_1", "demo_4"]  # the file's order
    assert len(part) == LENGTHS[1] + LENGTHS[4] and len(full) == sum(LENGTHS)
    assert {part.window(i)[0] for i in range(len(part))} == {"demo_1", "demo_4"}
    # actions encode the demo index: the statistics are the subset's own
    assert part.stats["action"]["mean"][1] == pytest.approx((LENGTHS[1] * 1 + LENGTHS[4] * 4) / len(part), rel=1e-5)
    with pytest.raises(ValueError, match=r"demos \['demo_9'\] are not in the file"):
        HistoryDataset(demos, **DATA, demos=["demo_1", "demo_9"])
    with pytest.raises(ValueError, match="selects no demonstration"):
        HistoryDataset(demos, **DATA, demos=[])


def test_training_validates_on_held_out_demos_and_keeps_the_best_policy(tmp_path, demos):
    cfg = _config(tmp_path, demos)
    policy_dir = train(cfg)
    run = cfg.run_dir
    info = json.loads((run / "run_info.json").read_text())
    assert info["validation_demos"] == ["demo_1", "demo_4"]
    assert info["dataset_windows"] == sum(LENGTHS) - LENGTHS[1] - LENGTHS[4]  # trained on the other four
    assert info["validation_windows"] == LENGTHS[1] + LENGTHS[4]

    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [2, 4, 6, 8, 10, 12]
    assert all("val_loss" in x for x in lines) and [("loss" in x) for x in lines] == [False, True] * 3
    val = {x["step"]: x["val_loss"] for x in lines}
    best_step = min(val, key=val.get)

    record = json.loads((run / BEST_POLICY / VALIDATION_FILE).read_text())
    assert record["step"] == best_step and record["val_loss"] == pytest.approx(val[best_step])
    assert record["held_out_demos"] == ["demo_1", "demo_4"]
    # the recorded loss is the saved weights' loss on exactly those demos
    held = HistoryDataset(demos, **DATA, demos=["demo_1", "demo_4"])
    best = prism.load_policy(run / BEST_POLICY)
    assert validation_loss(best, held, batch_size=5)["loss"] == pytest.approx(val[best_step], rel=1e-5)
    final = prism.load_policy(policy_dir)
    assert validation_loss(final, held)["loss"] == pytest.approx(val[12], rel=1e-5)
    assert json.loads((policy_dir / VALIDATION_FILE).read_text())["step"] == 12
    assert json.loads((policy_dir / "training_data.json").read_text())["validation_demos"] == ["demo_1", "demo_4"]
    # normalisation comes from the training demos only (actions encode the demo index)
    train_part = HistoryDataset(demos, **DATA, demos=["demo_0", "demo_2", "demo_3", "demo_5"])
    assert torch.allclose(final.normalizer.action_mean,
                          torch.tensor(train_part.stats["action"]["mean"], dtype=torch.float32))


def test_validation_does_not_change_training_and_resumes_exactly(tmp_path, demos):
    """Validation forks the RNG: the weights equal a run that validates more often; a run resumed
    from a mid-run checkpoint ends with the same final policy, best policy and log."""
    cfg = _with(_config(tmp_path, demos, name="whole"), model={"dropout": 0.1, "attn_token_drop": 0.1})
    reference = load_file(str(train(cfg) / "model.safetensors"))
    ref_log = [json.loads(x) for x in (cfg.run_dir / "metrics.jsonl").read_text().splitlines()]
    ref_best = json.loads((cfg.run_dir / BEST_POLICY / VALIDATION_FILE).read_text())

    often = _with(cfg, name="often", train={"val_every": 1})
    weights = load_file(str(train(often) / "model.safetensors"))
    assert all(torch.equal(weights[k], reference[k]) for k in reference)
    assert len((often.run_dir / "metrics.jsonl").read_text().splitlines()) == 12

    # cut a copy back to its step-6 checkpoint, as a kill after step 7 would leave it, and resume
    resumed = _with(cfg, name="resumed")
    shutil.copytree(cfg.run_dir, resumed.run_dir)
    (resumed.run_dir / "config.yaml").write_text(resumed.to_yaml())
    ck = resumed.run_dir / "checkpoints"
    for later in ("step_9", "step_12"):
        shutil.rmtree(ck / later)
    (ck / "last").write_text("step_6")
    shutil.rmtree(resumed.run_dir / "policy")
    if ref_best["step"] > 6:  # written after the checkpoint: the resumed run must write it again
        shutil.rmtree(resumed.run_dir / BEST_POLICY)
    train(resumed)
    final = load_file(str(resumed.run_dir / "policy" / "model.safetensors"))
    assert all(torch.equal(final[k], reference[k]) for k in reference)
    lines = [json.loads(x) for x in (resumed.run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [x["step"] for x in ref_log]
    assert [x["val_loss"] for x in lines] == [x["val_loss"] for x in ref_log]
    best = json.loads((resumed.run_dir / BEST_POLICY / VALIDATION_FILE).read_text())
    assert (best["step"], best["val_loss"]) == (ref_best["step"], ref_best["val_loss"])


def test_bad_validation_settings_fail_before_training(tmp_path, demos):
    with pytest.raises(ConfigError, match=r"cannot hold out 6 of 6 .*data.val_demos must be below 6"):
        Trainer(_with(_config(tmp_path, demos), data={"val_demos": 6}))
    tiny = Path(__file__).parents[1] / "configs" / "tiny_cpu.yaml"
    with pytest.raises(ConfigError, match="data.val_demos must be an integer >= 0"):
        RunConfig.load(tiny, ["data.val_demos=-1"])
    with pytest.raises(ConfigError, match="train.val_every must be a positive integer"):
        RunConfig.load(tiny, ["train.val_every=0"])
    # a custom dataset that cannot read a subset of the demos
    custom = _with(_config(tmp_path, demos), data={"dataset": "_validation_helpers:AllDemosDataset"})
    with pytest.raises(ConfigError, match="does not take demos="):
        Trainer(custom)
    assert not (tmp_path / "runs").exists()


def test_max_demos_trains_on_the_first_demos_and_holds_out_of_them(tmp_path, demos):
    """data.max_demos: one big collection serves a demonstration-count study (the first N, in order)."""
    trainer = Trainer(_with(_config(tmp_path, demos), data={"max_demos": 4, "val_demos": 1}))
    assert trainer.val_demos == ["demo_2"]  # held out of the first four, not of all six
    assert trainer.dataset.demo_keys == ["demo_0", "demo_1", "demo_3"]
    assert len(trainer.dataset) == LENGTHS[0] + LENGTHS[1] + LENGTHS[3]
    only = _with(_config(tmp_path, demos, name="first3"), data={"max_demos": 3, "val_demos": 0})
    policy_dir = train(only)
    assert json.loads((only.run_dir / "run_info.json").read_text())["dataset_windows"] == sum(LENGTHS[:3])
    saved = json.loads((policy_dir / "training_data.json").read_text())
    assert saved["demos"] == 3 and "validation_demos" not in saved
    # normalisation comes from those three only (actions encode the demo index)
    first3 = HistoryDataset(demos, **DATA, demos=["demo_0", "demo_1", "demo_2"])
    assert torch.allclose(prism.load_policy(policy_dir).normalizer.action_mean,
                          torch.tensor(first3.stats["action"]["mean"], dtype=torch.float32))
    with pytest.raises(ConfigError, match=r"data.max_demos=7 but .* holds 6 demonstrations: collect more"):
        Trainer(_with(_config(tmp_path, demos), data={"max_demos": 7}))
    with pytest.raises(ConfigError, match=r"data.val_demos=2 holds out all of data.max_demos=2"):  # at config time
        _with(_config(tmp_path, demos), data={"max_demos": 2, "val_demos": 2})
    tiny = Path(__file__).parents[1] / "configs" / "tiny_cpu.yaml"
    with pytest.raises(ConfigError, match="data.max_demos must be a positive integer or null"):
        RunConfig.load(tiny, ["data.max_demos=0"])


def _ddp_validate(rank: int, world: int, port: int, cfg_dict: dict, out_dir: str) -> None:
    import os

    import torch.distributed as dist

    from prism.training.distributed import DistInfo

    torch.set_num_threads(1)
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), PRISM_TEXT_ENCODER="hash")
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        trainer = Trainer(RunConfig.from_dict(cfg_dict), dist_info=DistInfo(rank, world, 0, False))
        torch.save(trainer.validate(), os.path.join(out_dir, f"val{rank}.pt"))
        trainer.release_process_group()
        assert trainer.model is trainer.policy
    finally:
        dist.destroy_process_group()


def test_two_gloo_processes_validate_like_one(tmp_path, demos):
    """Each rank scores every other held-out window; the all-reduced mean is the one-process mean."""
    import socket

    import torch.multiprocessing as mp

    cfg = _config(tmp_path, demos)
    HistoryDataset(demos, **DATA)  # build the feature cache once, before two processes need it
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mp.spawn(_ddp_validate, args=(2, port, cfg.to_dict(), str(tmp_path)), nprocs=2, join=True)
    ranks = [torch.load(tmp_path / f"val{r}.pt", weights_only=True) for r in range(2)]
    single = Trainer(cfg).validate()
    assert ranks[0] == ranks[1]
    assert set(single) == {"val_loss", "val_bc_loss", "val_action_l1"} == set(ranks[0])
    for k, v in single.items():
        assert ranks[0][k] == pytest.approx(v, rel=1e-5), k


def test_validation_loss_study_scores_every_kept_checkpoint_on_another_file(tmp_path, demos):
    from _benchmark_helpers import load_benchmark

    study = load_benchmark("validation_loss_study")

    cfg = _with(_config(tmp_path, demos), data={"val_demos": 0}, train={"max_steps": 6})
    policy_dir = train(cfg)
    other = tmp_path / "held_out"
    other.mkdir()
    write_demo_file(other / demos.name, lengths=(9, 12), textured=True, seed=5)
    row = study.score_run(cfg.run_dir, other, batch_size=4)
    assert [p["step"] for p in row["checkpoints"]] == [3, 6] and row["held_out_demos"] == 2
    held = HistoryDataset(other / demos.name, **DATA)
    expected = validation_loss(prism.load_policy(policy_dir), held)["loss"]
    assert row["checkpoints"][-1]["held_out_loss"] == pytest.approx(expected, abs=1e-5)
    assert row["checkpoints"][-1]["training_loss_logged"] is not None
    with pytest.raises(FileNotFoundError, match="no held-out demonstrations"):
        study.score_run(cfg.run_dir, tmp_path / "nowhere", batch_size=4)
    # the decision-step error is the L1 loss restricted to the flagged steps: all flagged, it is the whole loss
    import numpy as np

    policy = prism.load_policy(policy_dir)
    whole = validation_loss(policy, held)["bc_loss"]
    every = study.decision_error(policy, held, {d: np.ones(n, bool) for d, n in (("demo_0", 9), ("demo_1", 12))})
    assert every["decision_l1"] == pytest.approx(whole, rel=1e-5) and np.isnan(every["other_l1"])
    assert every["decision_entries"] == sum(int((~held[i]["action_is_pad"]).sum()) for i in range(len(held)))
    # one flagged step (demo_0, t=4) is memory step 4 of the windows ending at t = 4, 6, 8 (stride 2),
    # each with its 3 chunk entries inside the demo
    one = study.decision_error(policy, held, {"demo_0": np.arange(9) == 4, "demo_1": np.zeros(12, bool)})
    assert one["decision_entries"] == 9 and np.isfinite(one["other_l1"])
    rows = [{"task": "T", "steps": s, "seed": 0, "success": ok,
             "checkpoints": [{"held_out_loss": v, "training_loss_logged": t}]}
            for s, ok, v, t in ((1000, 0.2, 0.30, 0.20), (2000, 0.6, 0.25, 0.10), (4000, 0.4, 0.27, 0.05))]
    picked = study.picks(rows)["T"]
    assert picked["lowest_held_out_loss_picks"]["steps"] == 2000
    assert picked["lowest_training_loss_picks"]["steps"] == 4000
    assert [r["steps"] for r in picked["runs"]] == [2000, 4000, 1000] and picked["mean_success"] == 0.4


def test_validation_reads_with_the_configured_loader_workers_and_gets_the_same_numbers(tmp_path, demos, monkeypatch):
    import prism.train as train_module
    from prism.training.validation import validation_metrics

    seen = []

    def spy(*args, **kwargs):
        seen.append(kwargs.get("num_workers"))
        return validation_metrics(*args, **kwargs)

    monkeypatch.setattr(train_module, "validation_metrics", spy)
    trainer = Trainer(_with(_config(tmp_path, demos), data={"num_workers": 1}))
    with_worker = trainer.validate()
    assert seen == [1]
    monkeypatch.setattr(trainer.cfg.data, "num_workers", 0)
    assert trainer.validate() == pytest.approx(with_worker, rel=1e-6) and seen == [1, 0]
