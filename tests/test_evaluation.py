"""The closed-loop evaluator: seeds, waves of subprocess envs, crash retry, streaming agents."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from prism.evaluation.agents import EnsembleAgent, PolicyAgent
from prism.evaluation.runner import EVAL_SEED_BASE, RolloutConfig, TrialResult, eval_seed_of, run_rollouts
from prism.evaluation.report import category_table, markdown_table


class CueMemoryPolicy(torch.nn.Module):
    """A hand-written streaming 'policy' that remembers the first step's cue (or not)."""

    def __init__(self, remember: bool):
        super().__init__()
        self.remember = remember
        self.config = SimpleNamespace(chunk_size=4)

    def reset(self, batch_size=1):
        self.cue = None

    def select_action(self, obs):
        s = obs["observation.state"]
        if self.cue is None or not self.remember:
            self.cue = s[:, 0].clone()
        cue = torch.where(self.cue == 0, torch.ones_like(self.cue), self.cue)
        return torch.stack([cue, torch.zeros_like(cue), torch.zeros_like(cue)], -1)[:, None].expand(-1, 4, -1)


def adapter(obs_list):
    return {"observation.state": torch.as_tensor(np.stack([o["robot0_proprio"] for o in obs_list]))}


def cfg(**kw):
    base = dict(task="FakeCue", trials=6, seeds=(0,), num_envs=3, camera_size=8, video_trials=1,
                env_kwargs={}, retries=1)
    base.update(kw)
    c = RolloutConfig(**base)
    return c


@pytest.fixture(autouse=True)
def _fake_module(monkeypatch):
    import prism.evaluation.runner as runner

    orig = runner.EnvSpec

    def spec(env_id, kwargs, expert=None):
        return orig(env_id, kwargs, modules=("_fake_env",), expert=expert)

    monkeypatch.setattr(runner, "EnvSpec", spec)


def test_trial_seeds_name_their_evaluation_seed():
    seeds = RolloutConfig(task="CookMeat", trials=3, seeds=(2, 0, 1)).trial_seeds()
    assert [eval_seed_of(s) for s in seeds] == [2, 2, 2, 0, 0, 0, 1, 1, 1]


def test_memory_policy_succeeds_and_memoryless_is_at_chance():
    mem = run_rollouts(PolicyAgent(CueMemoryPolicy(True), adapter, memory_stride=1), cfg(trials=8), progress=False)
    assert mem.success_rate == 1.0
    assert [t.seed for t in mem.trials] == [EVAL_SEED_BASE + i for i in range(8)]
    nomem = run_rollouts(PolicyAgent(CueMemoryPolicy(False), adapter, memory_stride=1), cfg(trials=8), progress=False)
    # the memoryless policy guesses +1 at the decision step: succeeds exactly when the cue was +1
    assert 0.0 < nomem.success_rate < 1.0
    assert list(mem.videos) == [EVAL_SEED_BASE] and mem.videos[EVAL_SEED_BASE][0].shape == (8, 8, 3)


def test_videos_are_named_by_their_trial_and_outcome(tmp_path):
    from prism.evaluation.report import write_videos

    nomem = run_rollouts(PolicyAgent(CueMemoryPolicy(False), adapter, memory_stride=1),
                         cfg(trials=4, seeds=(1,), video_trials=4), progress=False)
    names = sorted(p.name for p in write_videos(nomem, tmp_path))
    expected = sorted(f"FakeCue-lite-{nomem.agent}-seed1-trial{i}-{'success' if t.success else 'failure'}.mp4"
                      for i, t in enumerate(nomem.trials))
    assert names == expected and {"success", "failure"} <= {n.rsplit("-", 1)[1][:-4] for n in names}


def test_chunks_execute_memory_stride_actions_per_call():
    calls = []

    class Counting(CueMemoryPolicy):
        def select_action(self, obs):
            calls.append(1)
            return super().select_action(obs)

    res = run_rollouts(PolicyAgent(Counting(True), adapter, memory_stride=2), cfg(trials=3), progress=False)
    assert res.success_rate == 1.0
    assert len(calls) == 6  # one wave of 3 envs, each on its own: 4 control steps, a call every 2 steps
    calls.clear()
    res = run_rollouts(PolicyAgent(Counting(True), adapter, memory_stride=2, batched=True), cfg(trials=3),
                       progress=False)
    assert res.success_rate == 1.0 and len(calls) == 2  # the 3 envs as one batch


class BatchSensitive(CueMemoryPolicy):
    """Remembers the cue, but misreads it in a batch of several, as float arithmetic that changes
    with the batch size can flip a marginal closed-loop trial."""

    def select_action(self, obs):
        out = super().select_action(obs)
        return -out if obs["observation.state"].shape[0] > 1 else out


def test_a_trial_does_not_depend_on_how_many_envs_run_beside_it():
    def outcomes(num_envs, batched=False):
        res = run_rollouts(PolicyAgent(BatchSensitive(True), adapter, memory_stride=1, batched=batched),
                           cfg(trials=4, num_envs=num_envs, video_trials=0), progress=False)
        return [(t.seed, t.success, t.steps) for t in res.trials]

    alone = outcomes(1)
    assert all(success for _, success, _ in alone)
    assert outcomes(3) == alone  # each env streams its own copy of the policy, a batch of one
    assert outcomes(3, batched=True) != alone  # one batch: the first wave's three trials misread the cue


class ScriptedChunks(torch.nn.Module):
    """Returns chunk k (k = call count) with action[j] = 10 * k + j in every dimension."""

    def __init__(self, chunk_size=4, action_dim=2):
        super().__init__()
        self.config = SimpleNamespace(chunk_size=chunk_size)
        self.action_dim = action_dim

    def reset(self, batch_size=1):
        self.calls = 0
        self.seen_prev = []

    def select_action(self, obs):
        self.seen_prev.append(obs.get("action"))
        b = obs["observation.state"].shape[0]
        k, self.calls = self.calls, self.calls + 1
        steps = 10.0 * k + torch.arange(self.config.chunk_size, dtype=torch.float32)
        return steps[None, :, None].expand(b, -1, self.action_dim).clone()


def _act(agent, n_calls, batch=2):
    obs = [{"robot0_proprio": np.zeros(3, np.float32)} for _ in range(batch)]
    agent.reset(batch)
    return [agent.act(obs, [{}] * batch) for _ in range(n_calls)]


def test_without_ensembling_each_chunk_runs_its_first_stride_actions():
    policy = ScriptedChunks(chunk_size=4)
    out = _act(PolicyAgent(policy, adapter, memory_stride=2), 3)
    assert [a[0, :, 0].tolist() for a in out] == [[0, 1], [10, 11], [20, 21]]
    assert policy.seen_prev[1][0, 0].item() == 0 and policy.seen_prev[2][0, 0].item() == 10


@pytest.mark.parametrize("m", [0.0, 0.5])
def test_temporal_ensemble_averages_the_overlapping_predictions(m):
    # chunk 6, stride 2: step t is predicted by up to 3 chunks (oldest first: i = 0, 1, 2)
    policy = ScriptedChunks(chunk_size=6)
    out = _act(PolicyAgent(policy, adapter, memory_stride=2, temporal_ensemble=m), 4)
    w = np.exp(-m * np.arange(3))
    # call 0: only chunk 0 -> [0, 1]; call 1: chunk 0's [2, 3] and chunk 1's [10, 11]
    np.testing.assert_allclose(out[0][0, :, 0], [0, 1], rtol=1e-6)
    np.testing.assert_allclose(out[1][0, :, 0], (w[0] * np.array([2, 3]) + w[1] * np.array([10, 11])) / w[:2].sum(),
                               rtol=1e-6)
    # call 3: chunks 1, 2, 3 predict it (chunk 0 has run out)
    expect = (w[0] * np.array([14, 15]) + w[1] * np.array([22, 23]) + w[2] * np.array([30, 31])) / w.sum()
    np.testing.assert_allclose(out[3][1, :, 1], expect, rtol=1e-6)
    # the action fed back is the one executed, not the newest chunk's first
    np.testing.assert_allclose(policy.seen_prev[2][0, 0].item(), out[1][0, 0, 0], rtol=1e-6)


def test_temporal_ensemble_restarts_after_reset_and_rejects_nan():
    agent = PolicyAgent(ScriptedChunks(chunk_size=4), adapter, memory_stride=2, temporal_ensemble=0.0)
    _act(agent, 2)
    first_after_reset = _act(agent, 1)[0]
    assert first_after_reset[0, :, 0].tolist() == [0, 1]  # no prediction carried over from the last episode
    with pytest.raises(ValueError, match="temporal_ensemble"):
        PolicyAgent(ScriptedChunks(), adapter, memory_stride=2, temporal_ensemble=float("nan"))


def test_ensembled_rollouts_still_solve_the_cue_task():
    res = run_rollouts(PolicyAgent(CueMemoryPolicy(True), adapter, memory_stride=2, temporal_ensemble=0.0),
                       cfg(trials=3), progress=False)
    assert res.success_rate == 1.0


class OffsetChunks(ScriptedChunks):
    """ScriptedChunks shifted by a constant: a stand-in for policies trained on other seeds."""

    def __init__(self, offset, chunk_size=4):
        super().__init__(chunk_size=chunk_size)
        self.offset = offset

    def select_action(self, obs):
        return super().select_action(obs) + self.offset


@pytest.mark.parametrize("reduce", ["mean", "median"])
def test_an_ensemble_of_one_policy_twice_acts_as_that_policy(reduce):
    single = _act(PolicyAgent(ScriptedChunks(), adapter, memory_stride=2), 3)
    twice = _act(EnsembleAgent([(ScriptedChunks(), adapter), (ScriptedChunks(), adapter)], memory_stride=2,
                               reduce=reduce), 3)
    for a, b in zip(single, twice):
        np.testing.assert_array_equal(a, b)


def test_ensemble_combines_members_by_mean_or_median_and_feeds_back_the_executed_action():
    members = [OffsetChunks(0.0), OffsetChunks(1.0), OffsetChunks(5.0)]
    mean = _act(EnsembleAgent([(m, adapter) for m in members], memory_stride=2), 2)
    np.testing.assert_allclose(mean[1][0, :, 0], [12.0, 13.0])  # chunk 1 is [10, 11] + mean offset 2
    for m in members:  # every member is told what was executed, not its own first action
        assert m.seen_prev[0] is None and m.seen_prev[1][0, 0].item() == pytest.approx(2.0)
    median = _act(EnsembleAgent([(OffsetChunks(o), adapter) for o in (0.0, 1.0, 5.0)], memory_stride=2,
                                reduce="median"), 1)
    np.testing.assert_allclose(median[0][0, :, 0], [1.0, 2.0])  # the outlier member (5) does not move it
    pair = _act(EnsembleAgent([(OffsetChunks(o), adapter) for o in (0.0, 1.0)], memory_stride=2, reduce="median"), 1)
    np.testing.assert_allclose(pair[0][0, :, 0], [0.5, 1.5])  # two members: the median is their mean


def test_ensemble_resets_every_member_and_cuts_chunks_to_the_shortest():
    long, short = ScriptedChunks(chunk_size=6), ScriptedChunks(chunk_size=4)
    agent = EnsembleAgent([(long, adapter), (short, adapter)], memory_stride=2, temporal_ensemble=0.0)
    _act(agent, 3)
    assert long.calls == short.calls == 3
    after = _act(agent, 1)[0]  # _act resets: both members start again at chunk 0
    assert long.calls == short.calls == 1 and after[0, :, 0].tolist() == [0, 1]


def test_members_with_one_adapter_share_one_encoding_per_call():
    calls = []

    def counting(obs_list):
        calls.append(1)
        return adapter(obs_list)

    members = [OffsetChunks(0.0), OffsetChunks(2.0)]
    out = _act(EnsembleAgent([(m, counting) for m in members], memory_stride=2), 2)
    assert len(calls) == 2 * 2  # per call one encoding of each of the 2 envs, not one per member as well
    np.testing.assert_allclose(out[1][0, :, 0], [11.0, 12.0])
    assert all(m.seen_prev[1][0, 0].item() == pytest.approx(1.0) for m in members)


def test_ensemble_refuses_bad_members():
    with pytest.raises(ValueError, match="at least 2"):
        EnsembleAgent([(ScriptedChunks(), adapter)])
    with pytest.raises(ValueError, match="reduction"):
        EnsembleAgent([(ScriptedChunks(), adapter)] * 2, reduce="max")
    with pytest.raises(ValueError, match="chunk_size"):  # the second member's chunk cannot cover the stride
        EnsembleAgent([(ScriptedChunks(chunk_size=4), adapter), (ScriptedChunks(chunk_size=2), adapter)],
                      memory_stride=3)
    other_dim = ScriptedChunks()
    other_dim.action_dim = 3
    with pytest.raises(ValueError, match="action sizes"):
        _act(EnsembleAgent([(ScriptedChunks(), adapter), (other_dim, adapter)], memory_stride=2), 1)


def test_ensemble_runs_through_the_runner():
    agent = EnsembleAgent([(CueMemoryPolicy(True), adapter), (CueMemoryPolicy(True), adapter)], memory_stride=2)
    assert run_rollouts(agent, cfg(trials=3), progress=False).success_rate == 1.0


def test_checkpoints_that_cannot_act_together_are_refused():
    from prism.evaluate import EvaluationError, check_ensemble

    def ckpt(stride=8, coords=False, action_dim=11):
        policy = SimpleNamespace(name="prism", config=SimpleNamespace(action_dim=action_dim))
        return SimpleNamespace(path=f"run{stride}", memory_stride=stride, policy=policy,
                               env_options=lambda: {"object_coords": True} if coords else {})

    check_ensemble([ckpt(), ckpt()])
    with pytest.raises(EvaluationError, match="memory strides"):
        check_ensemble([ckpt(8), ckpt(4)])
    with pytest.raises(EvaluationError, match="object coordinates"):
        check_ensemble([ckpt(), ckpt(coords=True)])
    with pytest.raises(EvaluationError, match="action sizes"):
        check_ensemble([ckpt(), ckpt(action_dim=7)])


def test_camera_size_follows_a_policy_that_encodes_pixels_itself():
    from prism.evaluate import Checkpoint, EvaluationError, camera_size_for

    def ckpt(vision=None, size=64, trained=None):
        policy = SimpleNamespace(config=SimpleNamespace(vision_encoder=vision, image_size=size))
        return Checkpoint(path=f"run_{vision}_{size}", policy=policy, adapter=None, memory_stride=8, tasks=[],
                          camera_size=trained)

    assert camera_size_for([ckpt()]) == 128                      # frozen features, size not recorded: the default
    assert camera_size_for([ckpt(trained=64)]) == 64             # ... recorded: what the demonstrations had
    assert camera_size_for([ckpt(trained=64)], 96) == 96         # ... or what was asked
    with pytest.raises(EvaluationError, match="trained on camera images of different sizes"):
        camera_size_for([ckpt(trained=64), ckpt(trained=128)])
    assert camera_size_for([ckpt("cnn", 64)]) == 64              # pixels: the size it was trained on
    assert camera_size_for([ckpt("cnn", 64), ckpt()], 64) == 64
    with pytest.raises(EvaluationError, match=r"encodes 64x64 camera images itself.*--camera-size 64"):
        camera_size_for([ckpt("cnn", 64)], 128)
    with pytest.raises(EvaluationError, match="different sizes"):
        camera_size_for([ckpt("cnn", 64), ckpt("vit", 32)])


def test_evaluate_checkpoint_renders_at_the_resolved_camera_size(monkeypatch):
    import prism.evaluate as ev

    seen = []
    monkeypatch.setattr(ev, "PolicyAgent", lambda *a, **k: "agent")
    monkeypatch.setattr(ev, "run_rollouts", lambda agent, cfg, **k: seen.append(cfg.camera_size))
    policy = SimpleNamespace(config=SimpleNamespace(vision_encoder=None, image_size=128))
    ckpt = ev.Checkpoint(path="run", policy=policy, adapter=SimpleNamespace(object_coords=False), memory_stride=8,
                         tasks=[], camera_size=48)
    ev.evaluate_checkpoint(ckpt, RolloutConfig(task="CookMeat"), progress=False)
    ev.evaluate_checkpoint(ckpt, RolloutConfig(task="CookMeat", camera_size=96), progress=False)
    assert seen == [48, 96]


def test_crashed_env_is_reported_and_retried(tmp_path):
    marker = tmp_path / "crashed"
    c = cfg(trials=3, env_kwargs={"crash_seed": EVAL_SEED_BASE + 1, "crash_marker": str(marker)})
    res = run_rollouts(PolicyAgent(CueMemoryPolicy(True), adapter), c, progress=False)
    assert marker.exists()
    by_seed = {t.seed: t for t in res.trials}
    assert by_seed[EVAL_SEED_BASE + 1].attempts == 2 and by_seed[EVAL_SEED_BASE + 1].error is None
    assert res.success_rate == 1.0 and len(res.completed) == 3


def test_crash_beyond_retries_is_reported_not_hidden(tmp_path):
    marker = tmp_path / "crashed"
    c = cfg(trials=2, retries=0, env_kwargs={"crash_seed": EVAL_SEED_BASE, "crash_marker": str(marker)})
    res = run_rollouts(PolicyAgent(CueMemoryPolicy(True), adapter), c, progress=False)
    d = res.to_dict()
    assert d["failed_trials"] == 1 and d["trials"] == 1
    assert "died" in res.trials[0].error or "gone" in res.trials[0].error


def test_tables_report_trial_counts():
    res = run_rollouts(PolicyAgent(CueMemoryPolicy(True), adapter), cfg(trials=2, num_envs=2), progress=False)
    cats = category_table([res], {"FakeCue": "spatial"})
    assert cats["spatial"] == {"successes": 2, "trials": 2, "tasks": ["FakeCue"], "success": 1.0}
    md = markdown_table([{"policy": "p", **res.to_dict()}], cats)
    assert "| p | FakeCue | 1.00 (2/2) | 2/2 | 0/0 | 2 |" in md  # both trials reached the decision step
    assert res.to_dict()["reached_decision"] == 2
    # the memoryless policy fails where it guesses the sign wrong: each such failure is counted as memory's
    blind = run_rollouts(PolicyAgent(CueMemoryPolicy(False), adapter), cfg(trials=6, num_envs=2), progress=False)
    d = blind.to_dict()
    assert 0 < d["successes"] < 6 and d["memory_failures"] == 6 - d["successes"]
    assert f"| {d['memory_failures']}/{6 - d['successes']} | 6 |" in markdown_table([{"policy": "b", **d}])
    # a trial that does not say (a journal from before the field) leaves the count unknown, not short
    from prism.evaluation.runner import memory_failures

    assert memory_failures([*blind.trials, TrialResult(seed=1, success=False, steps=3)]) is None


def test_invalid_rollout_config():
    with pytest.raises(ValueError, match="trials"):
        RolloutConfig(task="X", trials=0)
    with pytest.raises(ValueError, match="seeds"):
        RolloutConfig(task="X", seeds=())


def test_scripted_expert_through_the_evaluator_reaches_expert_success(monkeypatch):
    """The evaluator itself is right: the task's expert, driven through the same runner, succeeds."""
    import prism.evaluation.runner as runner
    from prism.evaluation.agents import ExpertAgent
    from prism.evaluation.workers import EnvSpec

    monkeypatch.setattr(runner, "EnvSpec", EnvSpec)  # the real remembench envs, not the fake
    res = run_rollouts(ExpertAgent(), RolloutConfig(task="CookMeat", trials=3, num_envs=2, camera_size=32,
                                                    video_trials=0), progress=False)
    assert res.agent == "expert"
    assert [t.error for t in res.trials] == [None] * 3
    assert res.success_rate == 1.0
    # the task's milestones come through per trial and counted: every trial turned the burner off on time
    d = res.to_dict()
    assert d["milestones"] == {"burner_on": 3, "wrong_burner_on": 0, "burner_off": 3, "off_early": 0,
                               "off_on_time": 3, "off_late": 0}
    assert all(t.milestones["off_on_time"] for t in res.trials)
    md = markdown_table([{"policy": "expert", **d}])
    assert "| expert | CookMeat | burner_on 3/3, wrong_burner_on 0/3, burner_off 3/3, off_early 0/3," in md


class WaveCountingAgent(PolicyAgent):
    """The memoryless cue policy (it succeeds on some seeds only), counting waves (one reset each),
    with a gate value that tells the waves apart; ``stop_at_wave``: interrupted as that wave starts."""

    def __init__(self, stop_at_wave=None):
        super().__init__(CueMemoryPolicy(False), adapter)
        self.waves, self.stop_at_wave = [], stop_at_wave

    def reset(self, n):
        self.waves.append(n)
        if len(self.waves) == self.stop_at_wave:
            raise KeyboardInterrupt
        super().reset(n)

    def act(self, obs, infos):
        actions = super().act(obs, infos)
        self.gate_trace.append(np.full(len(obs), 0.1 * len(self.waves)))
        return actions


def _journal(tmp_path, **identity):
    from prism.evaluation.journal import TrialJournal

    return TrialJournal(tmp_path / "trials.jsonl", {"checkpoint": "cue", "trials": 6, **identity})


def test_an_interrupted_evaluation_resumes_from_its_finished_trials(tmp_path):
    c = cfg(trials=6, num_envs=2)  # three waves of two trials
    whole = run_rollouts(WaveCountingAgent(), c, progress=False).to_dict()
    assert 0 < whole["successes"] < 6 and whole["gate_trace"][0] == pytest.approx(0.1)
    with pytest.raises(KeyboardInterrupt):
        run_rollouts(WaveCountingAgent(stop_at_wave=3), c, progress=False, journal=_journal(tmp_path))
    agent = WaveCountingAgent()
    resumed = run_rollouts(agent, c, progress=False, journal=_journal(tmp_path))
    assert agent.waves == [2]  # only the unfinished wave ran again
    assert resumed.to_dict() == whole  # the same trials, in order, and the first wave's gate trace
    # a last line cut short by a kill: that trial runs again, the others are kept
    path = tmp_path / "trials.jsonl"
    path.write_text(path.read_text()[:-25])
    agent = WaveCountingAgent()
    assert run_rollouts(agent, c, progress=False, journal=_journal(tmp_path)).to_dict() == whole
    assert agent.waves == [1] and path.read_text().count('"trial"') == 6
    # another evaluation's journal is set aside, not mixed in
    agent = WaveCountingAgent()
    run_rollouts(agent, c, progress=False, journal=_journal(tmp_path, checkpoint="other"))
    assert agent.waves == [2, 2, 2] and (tmp_path / "trials.jsonl.stale").exists()


def test_the_next_evaluation_of_the_same_env_borrows_the_last_ones_workers(monkeypatch):
    """The last evaluation's env workers stay for the next one of the same env (starting one costs seconds
    on ReMemBench), with the same trials as fresh workers; another env, or an interrupted evaluation, keeps none."""
    import prism.evaluation.runner as runner

    started = []

    class CountedWorker(runner.EnvWorker):
        def __init__(self, spec, *args, **kwargs):
            started.append(spec.kwargs["camera_size"])
            super().__init__(spec, *args, **kwargs)

    monkeypatch.setattr(runner, "EnvWorker", CountedWorker)
    runner.close_idle_env_workers()
    c = cfg(trials=4, num_envs=2, video_trials=0)
    fresh = run_rollouts(WaveCountingAgent(), c, progress=False).to_dict()
    assert started == [8, 8]
    kept = list(runner._idle_pool.workers)
    again = run_rollouts(WaveCountingAgent(), c, progress=False).to_dict()
    assert started == [8, 8] and again == fresh and runner._idle_pool.workers == kept
    run_rollouts(WaveCountingAgent(), cfg(trials=3, num_envs=3, video_trials=0), progress=False)
    assert started == [8, 8, 8]  # one more env: only it starts
    kept = list(runner._idle_pool.workers)
    run_rollouts(WaveCountingAgent(), cfg(trials=1, num_envs=1, camera_size=16, video_trials=0), progress=False)
    assert started == [8, 8, 8, 16] and not any(w.alive for w in kept)  # another env: the kept ones stop
    with pytest.raises(KeyboardInterrupt):
        run_rollouts(WaveCountingAgent(stop_at_wave=1), cfg(trials=1, num_envs=1, camera_size=16), progress=False)
    assert runner._idle_pool is None  # a worker may have been mid-command: none is kept
    run_rollouts(WaveCountingAgent(), cfg(trials=1, num_envs=1, camera_size=16, video_trials=0), progress=False)
    last = runner._idle_pool.workers[0]
    runner.close_idle_env_workers()
    assert runner._idle_pool is None and not last.alive


def test_a_trial_that_crashed_beyond_its_retries_runs_again_on_resume(tmp_path):
    marker = tmp_path / "crashed"
    c = cfg(trials=2, num_envs=2, retries=0, env_kwargs={"crash_seed": EVAL_SEED_BASE, "crash_marker": str(marker)})
    first = run_rollouts(WaveCountingAgent(), c, progress=False, journal=_journal(tmp_path))
    assert first.to_dict()["failed_trials"] == 1
    agent = WaveCountingAgent()  # the marker is there: the env does not crash again
    again = run_rollouts(agent, c, progress=False, journal=_journal(tmp_path)).to_dict()
    assert agent.waves == [1] and again["failed_trials"] == 0 and again["trials"] == 2


def test_write_json_replaces_the_file_whole_and_ends_with_a_newline(tmp_path):
    from prism.evaluation.report import write_json

    path = tmp_path / "deep" / "folder" / "result.json"
    write_json(str(path), {"success": np.float32(0.5), "trials": 20})
    write_json(path, {"success": 0.25, "trials": 20})
    text = path.read_text()
    assert text.endswith("}\n")
    assert json.loads(text) == {"success": 0.25, "trials": 20}
    assert [p.name for p in path.parent.iterdir()] == ["result.json"]


def test_a_checkpoint_fingerprints_its_folder_once(tmp_path, monkeypatch):
    from prism.evaluate import Checkpoint
    from prism.evaluation import journal

    (tmp_path / "model.safetensors").write_bytes(b"weights")
    calls = []
    real = journal.folder_fingerprint
    monkeypatch.setattr(journal, "folder_fingerprint", lambda folder: calls.append(folder) or real(folder))
    ckpt = Checkpoint(tmp_path, policy=None, adapter=None, memory_stride=8, tasks=[])
    assert ckpt.fingerprint() == ckpt.fingerprint() == real(tmp_path)
    assert calls == [tmp_path]
    # one already known (the grid fingerprints the folder before it loads the checkpoint) is not read again
    assert Checkpoint(tmp_path, None, None, 8, [], weights_sha256="ab").fingerprint() == "ab" and len(calls) == 1
