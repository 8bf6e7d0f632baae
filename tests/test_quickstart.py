"""The main job end to end at toy size, and the experiment tables."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
import torch
import yaml
from safetensors.torch import load_file

from prism.config import ConfigError
from prism.experiment import category_markdown, category_rows, task_markdown


def _interrupted_eval_resumes(policy: str, json_path: Path) -> None:
    """prism eval finds the trials an interrupted run of the same evaluation wrote down and runs none again."""
    import prism.evaluation.runner as runner
    from prism.cli import main
    from prism.evaluate import Checkpoint, evaluate_checkpoint, trial_journal
    from prism.evaluation.runner import RolloutConfig

    journal = trial_journal(json_path, "CookMeat")
    cfg = RolloutConfig(task="CookMeat", trials=1, seeds=(0,), num_envs=1, video_trials=0, camera_size=128)
    before = evaluate_checkpoint([Checkpoint.load(policy)], cfg, "cpu", progress=False, journal=journal)
    assert journal.exists()  # what a run killed before its report leaves behind
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(runner, "_run_wave", lambda *a, **k: pytest.fail("a finished trial ran again"))
        # the policy folder spelled another way (relative): the same weights, so the same evaluation
        assert main(["eval", os.path.relpath(policy), "--task", "CookMeat", "--trials", "1", "--videos", "0",
                     "--num-envs", "1", "--json", str(json_path)]) == 0
    assert json.loads(json_path.read_text())["tasks"]["CookMeat"]["per_trial"] == before.to_dict()["per_trial"]
    assert not journal.exists()



def _extended_eval_reuses_finished_trials(policy_dir: Path, eval_dir: Path) -> None:
    """An evaluation on more seeds than a finished one runs only the new seeds' trials and reports the old
    ones as they were; one on fewer reuses them all and keeps the earlier file, which held more, beside."""
    import prism.evaluation.runner as runner
    from prism.pipeline import evaluate_policy

    first = json.loads((eval_dir / "eval.json").read_text())["tasks"]["CookMeat"]  # 2 trials on seed 0
    ran, real_wave = [], runner._run_wave
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(runner, "_run_wave", lambda agent, pool, wave, *a, **k: (ran.extend(s for s, _ in wave),
                                                                               real_wave(agent, pool, wave, *a, **k))[1])
        more, _ = evaluate_policy("prism", "CookMeat", "lite", policy_dir, eval_dir, trials=2, eval_seeds=(0, 2),
                                  num_envs=1, videos=0)
        assert ran == [1_020_000, 1_020_001]  # seed 2's trials only
        assert more["per_trial"][:2] == first["per_trial"] and more["trials"] == 4
        assert more["gate_trace"] == first["gate_trace"]  # the same first trial
        saved = json.loads((eval_dir / "eval.json").read_text())["settings"]
        assert saved["eval_seeds"] == [0, 2] and not list(eval_dir.glob("eval.seeds*.json"))
        ran.clear()
        fewer, seconds = evaluate_policy("prism", "CookMeat", "lite", policy_dir, eval_dir, trials=1,
                                         eval_seeds=(2,), num_envs=1, videos=0)
        assert ran == [] and fewer["per_trial"] == more["per_trial"][2:3]
    kept = json.loads((eval_dir / "eval.seeds0-2x2.json").read_text())
    assert kept["tasks"]["CookMeat"]["per_trial"] == more["per_trial"]  # nothing lost


def _eval_on_more_seeds_reuses_the_report(policy: str, json_path: Path) -> None:
    """prism eval with --json naming its own earlier report of the same weights runs only the seeds that report
    lacks; a run on fewer seeds keeps the earlier report beside it."""
    import prism.evaluation.runner as runner
    from prism.cli import main

    base = ["eval", policy, "--task", "CookMeat", "--trials", "1", "--videos", "0", "--num-envs", "1", "--json",
            str(json_path)]
    assert main([*base, "--seeds", "0"]) == 0
    first = json.loads(json_path.read_text())["tasks"]["CookMeat"]
    ran, real_wave = [], runner._run_wave
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(runner, "_run_wave", lambda agent, pool, wave, *a, **k: (ran.extend(s for s, _ in wave),
                                                                               real_wave(agent, pool, wave, *a, **k))[1])
        assert main([*base, "--seeds", "0", "2"]) == 0
        assert ran == [1_020_000]
        both = json.loads(json_path.read_text())
        assert both["tasks"]["CookMeat"]["per_trial"][0] == first["per_trial"][0] and both["eval_seeds"] == [0, 2]
        ran.clear()
        assert main([*base, "--seeds", "2"]) == 0
        assert ran == []
    kept = json_path.with_name(f"{json_path.stem}.seeds0-2x1.json")
    assert json.loads(kept.read_text())["tasks"] == both["tasks"]  # nothing lost

def test_quickstart_smoke_end_to_end(tmp_path):
    """collect -> feature cache -> train prism and prism-nomem -> closed-loop eval -> outputs."""
    from prism.cli import main

    out = tmp_path / "qs"
    assert main(["quickstart", "--smoke", "--task", "CookMeat", "--out", str(out)]) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["task"] == "CookMeat" and result["smoke"] is True
    assert set(result["policies"]) == {"prism", "prism-nomem"}
    for name, r in result["policies"].items():
        assert r["trials"] == 2 and 0.0 <= r["success"] <= 1.0
        assert 0 <= r["memory_failures"] <= 2 - r["successes"]  # counted by the real env, trial by trial
        assert (out / "runs" / name / "policy" / "model.safetensors").exists()
        assert (out / "eval" / name / "eval.json").exists()
        # the evaluator renders at the size the demonstrations were collected at
        assert json.loads((out / "runs" / name / "policy" / "training_data.json").read_text())["camera_size"] == 128
    assert (out / "success.png").stat().st_size > 0
    assert list((out / "eval" / "prism" / "videos").glob("*.mp4"))
    assert (out / "gate_trace.png").exists()
    # the failure tracer rolls one trial of the trained policy and reports fixture states
    from _benchmark_helpers import load_benchmark

    tracer = load_benchmark("trace_rollout")
    tr = tracer.trace(str(out / "runs" / "prism" / "policy"), "CookMeat", 1_000_000, every=10, horizon=30)
    assert tr["steps"] <= 30 and [r["step"] for r in tr["trace"]][:3] == [10, 20, 30]
    assert tr["trace"][0]["fixtures"] and len(tr["trace"][0]["eef"]) == 3
    # prism eval with several checkpoints: they act as one ensemble, recorded as such
    ens = tmp_path / "ensemble.json"
    members = [str(out / "runs" / name / "policy") for name in ("prism", "prism-nomem")]
    assert main(["eval", *members, "--task", "CookMeat", "--trials", "1", "--videos", "0", "--num-envs", "1",
                 "--ensemble", "median", "--json", str(ens)]) == 0
    ens_result = json.loads(ens.read_text())
    assert ens_result["policy"] == "mixed-ensemble2" and ens_result["ensemble"] == members
    assert ens_result["ensemble_reduce"] == "median" and ens_result["tasks"]["CookMeat"]["trials"] == 1
    assert ens_result["camera_size"] == 128  # the demonstrations' size, recorded with the report
    assert ens_result["inference"] == "alone" and "num_envs" not in ens_result
    assert main(["eval", members[0], str(tmp_path / "missing"), "--task", "CookMeat", "--json", str(ens)]) == 2
    assert not list(out.rglob("*.trials.jsonl")) and not list(out.rglob("trials.jsonl"))  # reports written: gone
    _interrupted_eval_resumes(members[0], tmp_path / "resumed.json")
    _eval_on_more_seeds_reuses_the_report(members[0], tmp_path / "more_seeds.json")
    # a rerun resumes: demonstrations, cache, training and evaluation are all reused
    assert main(["quickstart", "--smoke", "--task", "CookMeat", "--out", str(out)]) == 0
    again = json.loads((out / "result.json").read_text())
    assert again["policies"] == result["policies"]
    assert again["timings_s"]["eval_prism_s"] == 0.0
    # --data-from: another training seed on the same demonstrations and cache, collected nowhere else
    demo_file = out / "data" / "CookMeat-lite.hdf5"
    before = demo_file.stat().st_mtime_ns
    other = tmp_path / "qs_seed1"
    assert main(["quickstart", "--smoke", "--task", "CookMeat", "--trials", "1", "--eval-seeds", "3", "--steps", "6",
                 "--num-envs", "1", "--batched-inference", "--videos", "0",
                 "--data-from", str(out / "data"), "--out", str(other), "seed=1"]) == 0
    reused = json.loads((other / "result.json").read_text())
    assert reused["data_dir"] == str(out / "data") and not (other / "data").exists()
    assert demo_file.stat().st_mtime_ns == before
    assert reused["eval_seeds"] == [3] and reused["policies"]["prism"]["trials"] == 1
    # the evaluation flags reach the evaluator and are recorded with its result
    settings = json.loads((other / "eval" / "prism" / "eval.json").read_text())["settings"]
    assert settings["inference"] == "batched" and settings["num_envs"] == 1
    assert reused["config"]["videos"] == 0 and not list((other / "eval" / "prism").rglob("*.mp4"))
    trained = yaml.safe_load((other / "runs" / "prism" / "config.yaml").read_text())
    assert trained["seed"] == 1 and trained["train"]["max_steps"] == 6
    with pytest.raises(FileNotFoundError, match="lacks WashAndReturnToContainer-lite.hdf5"):
        main(["quickstart", "--smoke", "--data-from", str(out / "data"), "--out", str(tmp_path / "bad")])
    assert not (tmp_path / "bad").exists()
    _extended_eval_reuses_finished_trials(out / "runs" / "prism" / "policy", out / "eval" / "prism")


TOY = ["train.max_steps=3", "train.batch_size=2", "train.warmup_steps=1", "train.checkpoint_every=3",
       "model.d_model=32", "model.head_hidden=32", "data.memory_steps=8"]


@pytest.fixture(scope="module")
def perturbed_cookmeat(tmp_path_factory) -> Path:
    """An earlier experiment's OUT/data: two CookMeat-lite demonstrations collected with execution noise 0.1
    and their patch4 feature cache, what ``--episodes 2 --perturb 0.1`` collects. Collected once for the
    experiment tests that reuse a folder of demonstrations (--data-from)."""
    from prism.pipeline import prepare_data

    data = tmp_path_factory.mktemp("perturbed_cookmeat") / "data"
    prepare_data("CookMeat", "lite", 2, data, perturb=0.1, encoder_id="patch4")
    return data


def _grid(data: Path, out: Path, *extra: str) -> list[str]:
    """``prism experiment grid`` of PRISM on CookMeat at toy size, on the demonstrations in ``data`` (the
    overrides after ``--``, so an option taking several values before them cannot swallow them)."""
    return ["experiment", "grid", "--tasks", "CookMeat", "--policies", "prism", "--episodes", "2", "--trials", "1",
            "--perturb", "0.1", "--data-from", str(data), "--out", str(out), *extra, "--", *TOY]


def test_scaling_experiment_trains_each_n_in_parallel_and_plots(tmp_path):
    """prism experiment scaling at toy size: every n is trained (two at a time), evaluated and plotted;
    with --perturb its demonstrations are collected with execution noise, into their own file; --ensemble
    adds a training seed per n and evaluates the seeds' policies acting as one."""
    import h5py

    from prism.cli import main

    out = tmp_path / "scaling"
    assert main(["experiment", "scaling", "--task", "CookMeat", "--n", "1", "4", "--episodes", "2", "--trials", "1",
                 "--encoder", "patch4", "--perturb", "0.1", "--out", str(out), *TOY]) == 0
    data = json.loads((out / "results.json").read_text())
    assert data["collect_perturb"] == 0.1
    with h5py.File(out / "data" / "CookMeat-lite-perturb0.1.hdf5", "r") as f:
        assert {"actions", "executed_actions"} <= set(f["data/demo_0"])
    assert [c["n"] for c in data["cells"]] == [1, 4]
    for c in data["cells"]:
        assert c["trials"] == 1 and c["reached_decision"] is not None
        cfg = json.loads((tmp_path / "scaling" / "runs" / f"CookMeat-lite-prism-n{c['n']}-seed0" / "policy" /
                          "config.json").read_text())
        assert cfg["config"]["memory_steps"] == c["n"]  # each cell really trained its own memory budget
    assert (out / "scaling.png").stat().st_size > 0
    table = (out / "table.md").read_text().splitlines()  # memory stride 4 (the quickstart recipe), 20 Hz
    assert table == data["markdown"].splitlines() and len(table) == 4
    assert table[2].startswith(f"| 1 | 4 control steps (0.2 s) | {data['cells'][0]['success']:.2f} (")
    assert table[3].startswith("| 4 | 16 control steps (0.8 s) |") and "burner_on" in table[3]
    with pytest.raises(ValueError, match="exceeds the training windows"):
        main(["experiment", "scaling", "--task", "CookMeat", "--n", "16", "--episodes", "2", "--trials", "1",
              "--encoder", "patch4", "--perturb", "0.1", "--out", str(out), *TOY])
    # --ensemble: per memory n, the training seeds' policies acting as one (seed 0 resumed, seed 1 trained)
    ensemble = ["experiment", "scaling", "--task", "CookMeat", "--n", "1", "--episodes", "2", "--trials", "1",
                "--encoder", "patch4", "--perturb", "0.1", "--ensemble", "mean", "--out", str(out), *TOY]
    with pytest.raises(ValueError, match="give two or more"):
        main(ensemble)
    assert main([*ensemble, "--seeds", "0", "1"]) == 0
    data = json.loads((out / "results.json").read_text())
    assert [(c["n"], c["seed"]) for c in data["cells"]] == [(1, 0), (1, 1)] and data["ensemble"] == "mean"
    assert [(r["n"], r["seeds"], r["trials"]) for r in data["ensembles"]] == [(1, [0, 1], 1)]
    assert data["ensembles"][0]["checkpoints"] == [c["checkpoint"] for c in data["cells"]]
    saved = json.loads((out / "ensembles" / "CookMeat-lite-prism-n1-seeds0-1-mean" / "eval.json").read_text())
    assert saved["settings"]["checkpoint"] == data["ensembles"][0]["checkpoints"]
    table = data["markdown"].splitlines()
    assert table[2].startswith("| 1 | 4 control steps (0.2 s) |") and "; seeds 0: " in table[2]
    assert table[table.index("| memory n | ensemble of the seeds | mean seed | best seed (picked on test) |") + 2] \
        .startswith("| 1 | ")


def test_grid_on_another_experiments_demonstrations_evaluates_again_only_what_changed(perturbed_cookmeat, tmp_path,
                                                                                      capsys):
    """--data-from trains on an earlier experiment's demonstrations, untouched; --batched-inference keeps its
    evaluation apart; a saved evaluation is read back only while its settings and weights are the same; a
    folder without the file is refused before any work."""
    from safetensors.torch import save_file

    from prism.cli import main
    from prism.evaluation.journal import folder_fingerprint

    demo_file = perturbed_cookmeat / "CookMeat-lite-perturb0.1.hdf5"
    before = demo_file.stat().st_mtime_ns
    reuse = tmp_path / "reuse"
    assert main(_grid(perturbed_cookmeat, reuse)) == 0
    grid = json.loads((reuse / "results.json").read_text())
    assert grid["data_dir"] == str(perturbed_cookmeat) and not (reuse / "data").exists()
    assert grid["encoder_id"] == "patch4" and grid["recipe"] == "quickstart.yaml"  # what merge compares
    assert demo_file.stat().st_mtime_ns == before
    trained_on = yaml.safe_load((reuse / "runs" / "CookMeat-lite-prism-seed0" / "config.yaml").read_text())
    # the grid's resolved recipe is what its run was trained with, less what is per run
    assert grid["training"]["train.max_steps"] == trained_on["train"]["max_steps"]
    assert grid["training"]["model.d_model"] == trained_on["model"]["d_model"]
    assert "data.path" not in grid["training"] and "seed" not in grid["training"]
    assert trained_on["data"]["path"] == str(demo_file)
    # --batched-inference: the environments as one batch, in a folder of its own; the default run's is untouched
    run_dir = reuse / "runs" / "CookMeat-lite-prism-seed0"
    alone = (run_dir / "eval" / "eval.json").read_text()
    assert json.loads(alone)["settings"]["inference"] == "alone" and grid["inference"] == "alone"
    assert main(_grid(perturbed_cookmeat, reuse, "--batched-inference", "--num-envs", "1")) == 0
    assert json.loads((reuse / "results.json").read_text())["inference"] == "batched"
    batched = json.loads((run_dir / "eval-batched" / "eval.json").read_text())["settings"]
    assert (batched["inference"], batched["num_envs"]) == ("batched", 1)
    assert (run_dir / "eval" / "eval.json").read_text() == alone
    # an evaluation saved before the evaluator said how it ran (so: batched) is run again, and kept beside
    legacy = json.loads(alone)
    del legacy["settings"]["inference"]
    (run_dir / "eval" / "eval.json").write_text(json.dumps(legacy))
    capsys.readouterr()
    assert main(_grid(perturbed_cookmeat, reuse)) == 0
    assert "so it runs again (the earlier one is kept as eval.batched.json)" in capsys.readouterr().out
    assert json.loads((run_dir / "eval" / "eval.batched.json").read_text()) == legacy
    assert json.loads((run_dir / "eval" / "eval.json").read_text())["settings"]["inference"] == "alone"
    # the same settings read back; a policy whose weights changed under the same path is evaluated again
    assert main(_grid(perturbed_cookmeat, reuse)) == 0
    assert json.loads((reuse / "results.json").read_text())["cells"][0]["seconds_eval"] == 0.0
    policy = run_dir / "policy"
    weights = load_file(str(policy / "model.safetensors"))
    save_file({k: v + 0.01 if v.is_floating_point() else v for k, v in weights.items()},
              str(policy / "model.safetensors"))
    assert main(_grid(perturbed_cookmeat, reuse)) == 0
    assert json.loads((reuse / "results.json").read_text())["cells"][0]["seconds_eval"] > 0.0
    saved = json.loads((run_dir / "eval" / "eval.json").read_text())
    assert saved["settings"]["weights_sha256"] == folder_fingerprint(policy)
    # a folder without the file (here: another --perturb) is refused before any work starts
    with pytest.raises(FileNotFoundError, match="lacks CookMeat-lite-perturb0.2.hdf5"):
        main(["experiment", "grid", "--tasks", "CookMeat", "--episodes", "2", "--perturb", "0.2",
              "--data-from", str(perturbed_cookmeat), "--out", str(tmp_path / "bad"), *TOY])
    with pytest.raises(FileNotFoundError, match="no such folder"):
        main(["experiment", "grid", "--tasks", "CookMeat", "--episodes", "2",
              "--data-from", str(tmp_path / "nowhere"), "--out", str(tmp_path / "bad"), *TOY])
    assert not (tmp_path / "bad").exists()  # refused before anything is written
    assert demo_file.stat().st_mtime_ns == before


def test_demos_experiment_trains_each_count_on_the_first_demonstrations_of_one_file(perturbed_cookmeat, tmp_path):
    """prism experiment demos: success against the number of demonstrations, each run on the first N of one
    file; --steps-per-demo K trains each count N for K*N steps; bad combinations are refused before work."""
    from prism.cli import main

    data, demos = perturbed_cookmeat, tmp_path / "demos"
    demo_file = data / "CookMeat-lite-perturb0.1.hdf5"
    before = demo_file.stat().st_mtime_ns
    with pytest.raises(ValueError, match="fewer than the largest --demos 2"):
        main(["experiment", "demos", "--task", "CookMeat", "--demos", "1", "2", "--episodes", "1", "--perturb", "0.1",
              "--data-from", str(data), "--out", str(demos), *TOY])
    with pytest.raises(ValueError, match="sets data.max_demos itself"):
        main(["experiment", "demos", "--task", "CookMeat", "--demos", "1", "--perturb", "0.1",
              "--data-from", str(data), "--out", str(demos), *TOY, "data.max_demos=2"])
    # a fixed train.max_steps beside --steps-per-demo is refused
    with pytest.raises(ValueError, match="--steps-per-demo sets each count's train.max_steps"):
        main(["experiment", "demos", "--task", "CookMeat", "--demos", "1", "--perturb", "0.1", "--steps-per-demo",
              "2", "--data-from", str(data), "--out", str(demos), *TOY])
    with pytest.raises(ValueError, match="holds out all of data.max_demos=1"):  # each count's config, before work
        main(["experiment", "demos", "--task", "CookMeat", "--demos", "2", "1", "--perturb", "0.1",
              "--data-from", str(data), "--out", str(demos), *TOY, "data.val_demos=1"])
    assert not demos.exists()
    assert main(["experiment", "demos", "--task", "CookMeat", "--demos", "2", "1", "--trials", "1", "--perturb",
                 "0.1", "--steps-per-demo", "2", "--data-from", str(data), "--out", str(demos), *TOY[1:]]) == 0
    study = json.loads((demos / "results.json").read_text())
    assert study["sweep"] == "demos" and study["demos"] == [2, 1] and study["episodes"] == 2
    assert [c["demos"] for c in study["cells"]] == [2, 1] and demo_file.stat().st_mtime_ns == before
    assert study["steps_per_demo"] == 2 and [c["train_steps"] for c in study["cells"]] == [4, 2]
    windows = {}
    for n in (1, 2):
        run = demos / "runs" / f"CookMeat-lite-prism-demos{n}-seed0"
        assert json.loads((run / "policy" / "training_data.json").read_text())["demos"] == n
        windows[n] = json.loads((run / "run_info.json").read_text())["dataset_windows"]
        assert yaml.safe_load((run / "config.yaml").read_text())["train"]["max_steps"] == 2 * n
    assert 0 < windows[1] < windows[2]  # the first demo's windows, then both demos'
    table = study["markdown"].splitlines()
    assert table[0].startswith("| demonstrations | training steps | success |")
    assert table[2].startswith("| 1 | 2 | ") and table[3].startswith("| 2 | 4 | ")
    assert (demos / "scaling.png").stat().st_size > 0


def test_grid_evaluates_the_best_validation_checkpoint_when_asked(perturbed_cookmeat, tmp_path):
    """--checkpoint best-val evaluates each run's lowest-validation-loss policy; it needs held-out demos."""
    from prism.cli import main

    with pytest.raises(ValueError, match="add the override data.val_demos"):
        main(_grid(perturbed_cookmeat, tmp_path / "bad", "--checkpoint", "best-val"))
    assert not (tmp_path / "bad").exists()
    best = tmp_path / "best"
    assert main([*_grid(perturbed_cookmeat, best, "--checkpoint", "best-val"), "data.val_demos=1",
                 "train.val_every=1"]) == 0
    grid = json.loads((best / "results.json").read_text())
    run = best / "runs" / "CookMeat-lite-prism-seed0"
    cell = grid["cells"][0]
    assert grid["checkpoint"] == "best-val" and cell["checkpoint"] == str(run / "policy_best_val")
    val = [json.loads(x)["val_loss"] for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert len(val) == 3 and cell["best_val_step"] == 1 + val.index(min(val))
    assert (run / "eval-bestval" / "eval.json").exists() and not (run / "eval").exists()


def test_grid_chooses_a_seed_on_validation_seeds_and_ensembles_the_seeds(perturbed_cookmeat, tmp_path):
    """--select-on: every run is also evaluated on the validation seeds and the chosen seed is reported on the
    test seeds; --ensemble (the same grid resumed) evaluates the seeds' policies acting as one on both sets."""
    from prism.cli import main

    with pytest.raises(ValueError, match="tunes on the test set"):
        main(_grid(perturbed_cookmeat, tmp_path / "bad", "--seeds", "0", "1", "--eval-seeds", "0", "--select-on", "0"))
    with pytest.raises(ValueError, match="give two or more"):
        main(_grid(perturbed_cookmeat, tmp_path / "bad", "--ensemble", "mean"))
    assert not (tmp_path / "bad").exists()
    chosen = tmp_path / "chosen"
    selecting = ["--seeds", "0", "1", "--eval-seeds", "0", "--select-on", "5"]
    assert main(_grid(perturbed_cookmeat, chosen, *selecting)) == 0
    grid = json.loads((chosen / "results.json").read_text())
    assert grid["select_on"] == [5] and [c["validation"]["seeds"] for c in grid["cells"]] == [[5], [5]]
    row = grid["selection"][0]
    assert row["chosen_seed"] in (0, 1) and row["seeds"] == 2
    assert row["test_success"] == grid["cells"][row["chosen_seed"]]["success"]
    assert (chosen / "runs" / "CookMeat-lite-prism-seed1" / "eval-select" / "eval.json").exists()
    assert "chosen on validation seeds 5, reported on test seeds 0" in (chosen / "table.md").read_text()
    before_cells = grid["cells"]
    assert main(_grid(perturbed_cookmeat, chosen, *selecting, "--ensemble", "mean")) == 0
    grid = json.loads((chosen / "results.json").read_text())
    assert [c["success"] for c in grid["cells"]] == [c["success"] for c in before_cells]
    assert all(c["seconds_eval"] == 0.0 for c in grid["cells"])  # the runs' evaluations were read back
    ens = grid["ensembles"]
    assert grid["ensemble"] == "mean" and len(ens) == 1 and ens[0]["seeds"] == [0, 1] and ens[0]["trials"] == 1
    assert ens[0]["checkpoints"] == [c["checkpoint"] for c in grid["cells"]]
    assert ens[0]["validation"]["seeds"] == [5] and ens[0]["validation"]["trials"] == 1
    # beside it, the seed the selection chose: the fair single-policy alternative
    assert ens[0]["chosen_member"]["seed"] == row["chosen_seed"]
    assert ens[0]["chosen_member"]["success"] == row["test_success"]
    saved = json.loads((chosen / "ensembles" / "CookMeat-lite-prism-seeds0-1-mean" / "eval.json").read_text())
    assert saved["settings"]["checkpoint"] == ens[0]["checkpoints"] and saved["settings"]["ensemble_reduce"] == "mean"
    assert (chosen / "ensembles" / "CookMeat-lite-prism-seeds0-1-mean-select" / "eval.json").exists()
    assert "acting as one (mean of their chunks)" in (chosen / "table.md").read_text()


def test_grid_trains_every_tasks_runs_in_one_pool_of_processes(perturbed_cookmeat, tmp_path, capsys):
    """One run per task and two training processes: by default every task's runs go in one pool of training
    processes (as --parallel-tasks); a run trained in a child process has the weights of one trained alone."""
    from prism.cli import main

    both = tmp_path / "both"
    shutil.copytree(perturbed_cookmeat, both / "data")  # CookMeat's demonstrations are there; RetrieveFruit's are not
    capsys.readouterr()
    assert main(["experiment", "grid", "--tasks", "CookMeat", "RetrieveFruit", "--policies", "prism",
                 "--episodes", "2", "--trials", "1", "--perturb", "0.1", "--out", str(both), *TOY]) == 0
    assert "training runs of all tasks at once" in capsys.readouterr().out
    grid = json.loads((both / "results.json").read_text())
    assert [(c["task"], c["trials"]) for c in grid["cells"]] == [("CookMeat", 1), ("RetrieveFruit", 1)]
    for task in ("CookMeat", "RetrieveFruit"):
        trained = yaml.safe_load((both / "runs" / f"{task}-lite-prism-seed0" / "config.yaml").read_text())
        assert trained["data"]["path"] == str(both / "data" / f"{task}-lite-perturb0.1.hdf5")
    run = both / "runs" / "CookMeat-lite-prism-seed0"
    assert main(["train", str(run / "config.yaml"), f"output_dir={tmp_path / 'alone'}"]) == 0  # in this process
    a = load_file(str(run / "policy" / "model.safetensors"))
    b = load_file(str(tmp_path / "alone" / "CookMeat-lite-prism-seed0" / "policy" / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_a_saved_evaluation_matches_only_the_same_settings_and_weights():
    from prism.pipeline import _same_evaluation

    now = {"checkpoint": "runs/a/policy", "task": "CookMeat", "trials": 20, "inference": "alone", "weights_sha256": "ab"}
    assert _same_evaluation(dict(now), now)
    assert not _same_evaluation(now | {"weights_sha256": "cd"}, now)  # retrained in place
    assert not _same_evaluation(now | {"trials": 10}, now)
    assert not _same_evaluation(None, now)
    # saved before weights were fingerprinted: the rest decides, so an old grid resumes as it was
    legacy = {k: v for k, v in now.items() if k != "weights_sha256"}
    assert _same_evaluation(legacy, now) and not _same_evaluation(legacy | {"trials": 10}, now)
    # fingerprinted weights say which policy it is, so its folder may be spelled another way; without, it may not
    assert _same_evaluation(now | {"checkpoint": "/abs/out/runs/a/policy"}, now)
    assert not _same_evaluation(legacy | {"checkpoint": "/abs/out/runs/a/policy"}, now)
    members = now | {"checkpoint": ["a", "b"], "weights_sha256": ["ab", None]}  # a member's folder is missing
    assert not _same_evaluation(members | {"checkpoint": ["x", "b"]}, members)
    # saved before the evaluator recorded how it ran the environments: it batched them (any num_envs)
    batched = now | {"inference": "batched", "num_envs": 4}
    assert _same_evaluation(dict(batched), batched)
    assert not _same_evaluation(now, batched) and not _same_evaluation(batched | {"num_envs": 2}, batched)
    old = {k: v for k, v in now.items() if k != "inference"}
    assert _same_evaluation(old, batched) and not _same_evaluation(old, now)


def test_grid_trains_and_evaluates_a_pixel_policy_at_its_camera_size(tmp_path):
    """The CNN recipe through the same grid: demonstrations at 32 px in their own file, no feature cache,
    the policy's encoder built for 32 px, and the evaluation rendering at 32 px (at the default 128 the
    policy would refuse its images)."""
    from prism.cli import main

    out = tmp_path / "px"
    toy = [*TOY, "model.cnn_width=4"]
    assert main(["experiment", "grid", "--tasks", "CookMeat", "--policies", "prism", "--recipe", "lite_switches_cnn",
                 "--camera-size", "32", "--episodes", "1", "--trials", "1", "--out", str(out), *toy]) == 0
    grid = json.loads((out / "results.json").read_text())
    assert grid["camera_size"] == 32 and grid["encoder_id"] is None and grid["cells"][0]["trials"] == 1
    assert (out / "data" / "CookMeat-lite-px32.hdf5").exists() and not list((out / "data").glob("*.features"))
    policy = out / "runs" / "CookMeat-lite-prism-seed0" / "policy"
    cfg = json.loads((policy / "config.json").read_text())["config"]
    assert (cfg["vision_encoder"], cfg["image_size"], cfg["cnn_width"]) == ("cnn", 32, 4)
    assert json.loads((policy / "training_data.json").read_text())["camera_size"] == 32
    # a feature encoder on a pixel recipe is refused before any collection
    with pytest.raises(ConfigError, match="encodes pixels itself"):
        main(["experiment", "grid", "--tasks", "CookMeat", "--recipe", "lite_switches_cnn", "--encoder", "patch4",
              "--out", str(tmp_path / "bad")])
    assert not (tmp_path / "bad").exists()



def test_multitask_grid_trains_one_policy_on_every_task_and_evaluates_it_on_each(tmp_path):
    """--multitask: one run per policy and seed on all the tasks' files, one cell per task, each evaluated
    in a folder of its own; what it cannot do is refused before any collection."""
    from prism.cli import main

    out = tmp_path / "mt"
    toy = TOY

    def grid(*tasks, extra=()):
        return ["experiment", "grid", "--tasks", *tasks, "--policies", "prism", "--episodes", "1", "--trials", "1",
                "--out", str(out), *extra, "--multitask", *toy]

    for bad, message in ((grid("CookMeat"), "two or more --tasks"),
                         (grid("CookMeat", "CookMeat"), "CookMeat given twice"),
                         (grid("CookMeat", "RetrieveOil", extra=["--task-by-task"]), "drop --task-by-task"),
                         ([*grid("CookMeat", "RetrieveOil"), "data.extra_paths=[a.hdf5]"],
                          "drop the data.extra_paths override"),
                         # overrides after --tasks are read as tasks: said so, before anything is collected
                         (["experiment", "grid", "--out", str(out), "--tasks", "CookMeat", *toy],
                          r"unknown task\(s\) 'train.max_steps=3'.*after '--'")):
        with pytest.raises(ValueError, match=message):
            main(bad)
    assert not out.exists()
    from prism.cli import build_parser  # what the hint says works

    args = build_parser().parse_args(["experiment", "grid", "--out", str(out), "--tasks", "CookMeat", "--", *toy])
    assert args.tasks == ["CookMeat"] and args.overrides == toy
    assert main(grid("CookMeat", "RetrieveOil")) == 0
    data = json.loads((out / "results.json").read_text())
    assert data["multitask"] is True and [c["task"] for c in data["cells"]] == ["CookMeat", "RetrieveOil"]
    run = out / "runs" / "multitask-lite-prism-seed0"
    assert [c["checkpoint"] for c in data["cells"]] == [str(run / "policy")] * 2 and len(list((out / "runs").iterdir())) == 1
    trained = yaml.safe_load((run / "config.yaml").read_text())["data"]
    assert Path(trained["path"]).name == "CookMeat-lite.hdf5"
    assert [Path(p).name for p in trained["extra_paths"]] == ["RetrieveOil-lite.hdf5"]
    assert json.loads((run / "policy" / "training_data.json").read_text())["tasks"] == ["CookMeat", "RetrieveOil"]
    for c in data["cells"]:
        saved = json.loads((run / "eval" / c["task"] / "eval.json").read_text())
        assert saved["settings"]["task"] == c["task"] and saved["tasks"][c["task"]]["trials"] == c["trials"] == 1
    assert "data.extra_paths" not in data["training"]  # per machine, like data.path
    assert (out / "table.md").read_text().startswith("One policy per policy and training seed, trained on all 2 tasks")
    # a second seed resumes the first and ensembles the two per task, in folders named as multi-task
    assert main(grid("CookMeat", "RetrieveOil", extra=["--seeds", "0", "1", "--ensemble", "mean"])) == 0
    data = json.loads((out / "results.json").read_text())
    assert [(r["task"], r["seeds"]) for r in data["ensembles"]] == [("CookMeat", [0, 1]), ("RetrieveOil", [0, 1])]
    assert sorted(p.name for p in (out / "ensembles").iterdir()) == [
        "CookMeat-lite-prism-seeds0-1-mean-multitask", "RetrieveOil-lite-prism-seeds0-1-mean-multitask"]

def test_grid_trains_tasks_together_only_when_task_by_task_leaves_processes_idle():
    from prism.cli import build_parser
    from prism.experiment import trains_tasks_together

    assert trains_tasks_together(n_tasks=8, runs_per_task=1, train_processes=2)
    assert not trains_tasks_together(n_tasks=8, runs_per_task=2, train_processes=2)  # prism + prism-nomem
    assert not trains_tasks_together(n_tasks=1, runs_per_task=1, train_processes=2)
    parse = build_parser().parse_args
    base = ["experiment", "grid", "--tasks", "CookMeat", "--out", "o"]
    assert parse(base).parallel_tasks is None  # decided by the rule above
    assert parse(base + ["--parallel-tasks"]).parallel_tasks is True
    assert parse(base + ["--task-by-task"]).parallel_tasks is False
    with pytest.raises(SystemExit):
        parse(base + ["--parallel-tasks", "--task-by-task"])


def test_category_table_pools_tasks_and_averages_categories():
    cells = [
        {"policy": "prism", "task": "CookMeat", "successes": 8, "trials": 10},
        {"policy": "prism", "task": "CookMeatAndVegetable", "successes": 4, "trials": 10},
        {"policy": "prism", "task": "WashAndReturnToContainer", "successes": 9, "trials": 10},
        {"policy": "prism-nomem", "task": "CookMeat", "successes": 3, "trials": 10},
    ]
    table = category_rows(cells)
    assert table["prism"]["prospective"] == {"successes": 12, "trials": 20, "success": 0.6}
    assert table["prism"]["object-associative"]["success"] == 0.9
    assert table["prism"]["average"]["success"] == pytest.approx(0.75)
    md = category_markdown(table)
    assert "| prism | 0.90 (9/10) | 0.60 (12/20) | 0.75 |" in md
    assert "| prism-nomem | – | 0.30 (3/10) | 0.30 |" in md


def test_task_table_pools_seeds_and_counts_reached_decisions():
    cells = [
        {"policy": "prism", "task": "CookMeat", "successes": 8, "trials": 10, "reached_decision": 9},
        {"policy": "prism", "task": "CookMeat", "successes": 6, "trials": 10, "reached_decision": 10},
        {"policy": "prism-nomem", "task": "CookMeat", "successes": 3, "trials": 10, "reached_decision": 10},
        {"policy": "prism", "task": "RetrieveOil", "successes": 1, "trials": 4, "reached_decision": None},
    ]
    md = task_markdown(cells)
    assert "| task | prism | prism-nomem |" in md
    assert "| CookMeat | 0.70 (14/20, reached decision 19/20) | 0.30 (3/10, reached decision 10/10) |" in md
    assert "| RetrieveOil | 0.25 (1/4) | – |" in md


def test_milestone_table_pools_training_seeds():
    from prism.evaluation.report import milestone_table
    from prism.experiment import pooled_milestones

    cells = [
        {"policy": "prism", "task": "CookMeat", "trials": 10, "milestones": {"burner_on": 10, "off_early": 2}},
        {"policy": "prism", "task": "CookMeat", "trials": 10, "milestones": {"burner_on": 9, "off_early": 5}},
        {"policy": "prism-nomem", "task": "CookMeat", "trials": 10, "milestones": {"burner_on": 7, "off_early": 0}},
        {"policy": "prism", "task": "RetrieveOil", "trials": 4},  # a cell from before milestones existed
    ]
    rows = pooled_milestones(cells)
    assert rows[0] == {"policy": "prism", "task": "CookMeat", "trials": 20, "milestones": {"burner_on": 19, "off_early": 7}}
    md = milestone_table(rows)
    assert "| prism | CookMeat | burner_on 19/20, off_early 7/20 |" in md
    assert "| prism-nomem | CookMeat | burner_on 7/10, off_early 0/10 |" in md
    assert "RetrieveOil" not in md


def test_quickstart_refuses_bad_sizes_before_any_work(tmp_path):
    from prism.cli import main

    for flag in ("--steps", "--episodes", "--trials", "--num-envs"):
        with pytest.raises(ValueError, match="must be >= 1, got 0"):
            main(["quickstart", flag, "0", "--out", str(tmp_path / "qs")])
    with pytest.raises(ValueError, match="videos must be >= 0, got -1"):
        main(["quickstart", "--videos", "-1", "--out", str(tmp_path / "qs")])
    with pytest.raises(ValueError, match=r"unknown task\(s\) 'CookMeet'; available: .*CookMeat"):
        main(["quickstart", "--task", "CookMeet", "--out", str(tmp_path / "qs")])
    with pytest.raises(ValueError, match=r"unknown task\(s\) 'CookMeet'"):
        main(["experiment", "scaling", "--task", "CookMeet", "--out", str(tmp_path / "qs")])
    assert not (tmp_path / "qs").exists()


def test_experiments_refuse_a_bad_recipe_or_override_before_collecting(tmp_path):
    """A mistyped recipe, training field or policy fails in seconds, before any demonstration is collected."""
    from prism.cli import main
    from prism.run_config import ConfigError

    out = tmp_path / "bad"
    grid = ["experiment", "grid", "--tasks", "CookMeat", "--episodes", "2", "--out", str(out)]
    with pytest.raises(FileNotFoundError, match=r"training recipe 'lite_swtiches' not found.*lite_switches"):
        main([*grid, "--recipe", "lite_swtiches"])
    with pytest.raises(ConfigError, match=r"train\.max_stepz"):
        main([*grid, "train.max_stepz=3"])
    with pytest.raises(ConfigError, match="not a registered policy"):
        main([*grid, "--policies", "prism", "prsim"])
    with pytest.raises(ConfigError, match=r"prev_action_drop must be in \[0, 1\], got 2"):
        main(["experiment", "scaling", "--task", "CookMeat", "--n", "1", "--episodes", "2", "--out", str(out),
              "--recipe", "lite", "model.prev_action_drop=2"])
    with pytest.raises(ConfigError, match=r"train\.lrr"):
        main(["quickstart", "--smoke", "--out", str(out), "train.lrr=1"])
    assert not out.exists()  # refused before anything is written


def test_recipe_names_resolve_to_the_configs_files(tmp_path):
    from prism.pipeline import configs_dir, recipe_name, recipe_path

    assert recipe_path("lite") == recipe_path("lite.yaml") == configs_dir() / "lite.yaml"
    assert recipe_name("lite") == "lite.yaml" and recipe_name("quickstart.yaml") == "quickstart.yaml"
    own = tmp_path / "mine.yaml"
    own.write_text((configs_dir() / "lite.yaml").read_text())
    assert recipe_path(own) == own and recipe_name(own) == str(own)  # a file of one's own is recorded by its path
