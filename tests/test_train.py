"""The trainer: configs, schedule, sampler, augmentations, checkpoints, resume after SIGKILL, DDP."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from safetensors.torch import load_file
from torch.utils.data import Dataset

import prism
from prism.config import ConfigError
from prism.run_config import RunConfig, apply_overrides
from prism.train import Trainer, train
from prism.training import checkpoint as ckpt
from prism.training.augment import augment_batch
from prism.training.optim import build_adamw, lr_factor
from prism.training.sampler import ResumableBatchSampler
from prism.run_config import AugmentConfig

torch.set_num_threads(1)
TESTS = Path(__file__).parent
ROOT = TESTS.parent
sys.path.insert(0, str(TESTS))
from _features_helpers import write_training_demos  # noqa: E402


# ---------------------------------------------------------------------- synthetic data ----
class SyntheticHistoryDataset(Dataset):
    """Same item keys and attributes as prism.data.sampler.HistoryDataset, from a formula.

    ``path`` is ``synthetic:<windows>[:<layout>]``; layout "b" has another state_dim. Actions
    depend on state and features, so a policy can learn them. Some windows start padded.
    ``PRISM_TEST_DATA_DELAY`` (seconds per item) slows reads so a subprocess can be killed mid-run.
    """

    def __init__(self, path, *, encoder_id=None, memory_steps, memory_stride=1, chunk_size=32, state_keys=None,
                 cameras=None, text_dim=384, in_memory=False, window_stride=1):
        parts = str(path).split(":")
        self.n = int(parts[1]) if len(parts) > 1 else 32
        layout = parts[2] if len(parts) > 2 else "a"
        self.state_dim = 5 if layout == "a" else 7
        self.action_dim, self.k, self.d = 3, 2, 8
        self.cameras = tuple(cameras or ("cam0",))
        self.t, self.h, self.text_dim = memory_steps, chunk_size, text_dim
        self.delay = float(os.environ.get("PRISM_TEST_DATA_DELAY", "0"))
        g = torch.Generator().manual_seed(1234)
        self.w = torch.randn(self.state_dim + self.d, self.action_dim, generator=g) * 0.5
        self.stats = {"observation.state": {"mean": [0.1] * self.state_dim, "std": [1.0] * self.state_dim},
                      "action": {"mean": [0.0] * self.action_dim, "std": [0.8] * self.action_dim}}

    def __len__(self):
        return self.n

    def policy_overrides(self):
        return dict(state_dim=self.state_dim, action_dim=self.action_dim, cameras=self.cameras,
                    tokens_per_camera=self.k, feature_dim=self.d, memory_steps=self.t, chunk_size=self.h,
                    num_objects=4)

    def observation_adapter(self):
        return {"state_keys": [f"s{i}" for i in range(self.state_dim)], "cameras": list(self.cameras)}

    def __getitem__(self, i):
        if self.delay:
            time.sleep(self.delay)
        g = torch.Generator().manual_seed(10_000 + int(i))
        state = torch.randn(self.t, self.state_dim, generator=g)
        item = {"observation.state": state, "task": torch.randn(self.text_dim, generator=g)}
        feat = None
        for cam in self.cameras:
            feat = torch.randn(self.t, self.k, self.d, generator=g)
            item[f"observation.features.{cam}"] = feat
        x = torch.cat([state, feat.mean(1)], -1) @ self.w                       # (T, Da)
        item["action"] = x[:, None, :] + 0.1 * torch.arange(self.h)[None, :, None]  # (T, H, Da)
        pad = torch.zeros(self.t, dtype=torch.bool)
        pad[: int(i) % 3 if self.t > 2 else 0] = True                           # start padding
        item["observation.state_is_pad"] = pad
        item["action_is_pad"] = pad[:, None].expand(self.t, self.h).clone()
        item["observation.object_coords"] = torch.rand(self.t, 4, 2, generator=g)  # for sam2act; others ignore it
        return item


class NoPadDataset(SyntheticHistoryDataset):
    def __getitem__(self, i):
        item = super().__getitem__(i)
        item["observation.state_is_pad"][:] = False
        item["action_is_pad"][:] = False
        return item


DATASET = "test_train:SyntheticHistoryDataset"


def tiny_config(tmp_path: Path, **sections) -> RunConfig:
    base = {
        "name": "tiny", "output_dir": str(tmp_path / "runs"), "seed": 3,
        "model": {"policy": "prism", "d_model": 16, "n_layers": 3, "n_heads": 2, "head_hidden": 32,
                  "memory_steps": 4, "text_dim": 16},
        "data": {"path": "synthetic:32", "dataset": DATASET, "chunk_size": 4},
        "train": {"max_steps": 12, "batch_size": 4, "lr": 3e-3, "warmup_steps": 2, "log_every": 4,
                  "checkpoint_every": 4, "progress": False, "tensorboard": False, "device": "cpu",
                  "augment": {"proprio_noise_std": 0.01}},
    }
    for section, values in sections.items():
        if isinstance(values, dict):
            base[section].update(values)
        else:
            base[section] = values
    return RunConfig.from_dict(base)


@pytest.fixture(autouse=True)
def _tests_on_path(monkeypatch):
    monkeypatch.syspath_prepend(str(TESTS))


def _weights(policy_dir: Path) -> dict[str, torch.Tensor]:
    return load_file(str(Path(policy_dir) / "model.safetensors"))


# ---------------------------------------------------------------------- configs -----------
def test_repo_configs_load_and_paper_recipe_matches_the_brief():
    for path in sorted((ROOT / "configs").glob("*.yaml")):
        RunConfig.load(path)
    paper = RunConfig.load(ROOT / "configs" / "paper.yaml")
    t = paper.train
    assert (t.lr, t.batch_size, t.weight_decay, t.warmup_epochs, t.epochs) == (5e-4, 256, 0.01, 2.0, 200)
    assert t.augment.proprio_noise_std == 0.005
    assert t.augment.brightness == (-0.1, 0.1) and t.augment.contrast == (0.8, 1.2)
    assert len(paper.data.cameras) == 2 and paper.data.encoder_id  # frozen encoder, cached features


@pytest.mark.parametrize("recipe, base, overrides", [
    ("lite", "quickstart", ["data.memory_stride=8", "data.text_encoder=minilm"]),
    ("lite_switches", "lite", ["model.prev_action_drop=1.0", "model.normalize_language=true"]),
    ("lite_baseline", "lite", ["model.normalize_language=true"]),
    ("lite_switches_stride4", "lite_switches", ["data.memory_stride=4", "data.memory_steps=128"]),
])
def test_lite_recipe_files_are_the_documented_overrides(recipe, base, overrides):
    """The README's grids ran as quickstart + overrides; the recipe files must train the same runs."""
    def resolved(name, extra=()):
        d = RunConfig.load(ROOT / "configs" / f"{name}.yaml", list(extra)).to_dict()
        d.pop("name")
        d["data"].pop("path")  # the pipeline sets each task's file
        return d

    assert resolved(recipe) == resolved(base, overrides)
    assert resolved(recipe) != resolved(base)  # the overrides change something


def test_a_config_builds_on_its_base_section_by_section(tmp_path):
    (tmp_path / "root.yaml").write_text(yaml.safe_dump({
        "name": "root", "model": {"policy": "prism", "d_model": 64, "n_layers": 2},
        "data": {"path": "a.hdf5", "memory_steps": 8}, "train": {"lr": 1e-3, "augment": {"proprio_noise_std": 0.01}}}))
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "mid.yaml").write_text(yaml.safe_dump({
        "base": "../root.yaml", "name": "mid", "model": {"n_layers": 4}, "train": {"augment": {"brightness": [0, 0.1]}}}))
    (tmp_path / "sub" / "top.yaml").write_text(yaml.safe_dump({"base": "mid.yaml", "data": {"memory_steps": 16}}))
    cfg = RunConfig.load(tmp_path / "sub" / "top.yaml", ["train.lr=2e-3"])
    assert cfg.name == "mid"  # inherited, not the default "run"
    assert cfg.model.overrides == {"d_model": 64, "n_layers": 4}  # merged field by field
    assert (cfg.data.path, cfg.data.memory_steps) == ("a.hdf5", 16)
    assert cfg.train.lr == 2e-3  # command-line overrides still come last
    assert cfg.train.augment.proprio_noise_std == 0.01 and cfg.train.augment.brightness == (0, 0.1)
    # the run saves the resolved config, which loads without its bases
    saved = tmp_path / "saved.yaml"
    saved.write_text(cfg.to_yaml())
    assert "base" not in cfg.to_yaml() and RunConfig.load(saved).to_dict() == cfg.to_dict()


def test_bad_base_files_are_named(tmp_path):
    (tmp_path / "a.yaml").write_text("base: b.yaml\n")
    (tmp_path / "b.yaml").write_text("base: a.yaml\n")
    with pytest.raises(ConfigError, match="lead back to itself"):
        RunConfig.load(tmp_path / "a.yaml")
    (tmp_path / "c.yaml").write_text("base: missing.yaml\n")
    with pytest.raises(FileNotFoundError, match=r"missing\.yaml \(the base of .*c\.yaml\) not found"):
        RunConfig.load(tmp_path / "c.yaml")
    (tmp_path / "d.yaml").write_text("base: [a.yaml]\n")
    with pytest.raises(ConfigError, match="base must be the file name of another config"):
        RunConfig.load(tmp_path / "d.yaml")
    (tmp_path / "e.yaml").write_text("base: f.yaml\n")
    (tmp_path / "f.yaml").write_text("- a list\n")
    with pytest.raises(ConfigError, match=r"f\.yaml: a run config is a mapping"):
        RunConfig.load(tmp_path / "e.yaml")


def test_memory_budget_and_window_resolution():
    from prism.train import resolve_window

    qs = ROOT / "configs" / "quickstart.yaml"
    window = RunConfig.load(qs).data.memory_steps
    # (policy budget n, window T, chunk H, text_dim)
    assert resolve_window(RunConfig.load(qs))[:2] == (window, window)
    assert resolve_window(RunConfig.load(qs, ["model.policy=prism-nomem"]))[:2] == (1, window)  # same data
    assert resolve_window(RunConfig.load(qs, ["model.memory_steps=4"]))[:2] == (4, window)
    assert resolve_window(RunConfig.load(qs, ["data.memory_steps=null", "model.memory_steps=4"]))[:2] == (4, 4)
    with pytest.raises(ConfigError, match="model.chunk_size=8 and data.chunk_size=16 disagree"):
        resolve_window(RunConfig.load(qs, ["model.chunk_size=8"]))


def test_unknown_fields_are_rejected_by_dotted_name(tmp_path):
    cfg_file = tmp_path / "c.yaml"
    cfg_file.write_text(yaml.safe_dump({"train": {"lrr": 1e-3}}))
    with pytest.raises(ConfigError, match=r"train\.lrr.*did you mean 'lr'"):
        RunConfig.load(cfg_file)
    with pytest.raises(ConfigError, match=r"model\.d_modle"):
        RunConfig.from_dict({"model": {"policy": "prism", "d_modle": 3}})
    with pytest.raises(ConfigError, match=r"'trian'"):
        RunConfig.from_dict({"trian": {}})
    with pytest.raises(ConfigError, match=r"train\.augment\.noise"):
        RunConfig.from_dict({"train": {"augment": {"noise": 1}}})
    with pytest.raises(ConfigError, match="not a registered policy"):
        RunConfig.from_dict({"model": {"policy": "prsim"}})


def test_bad_values_name_the_field():
    with pytest.raises(ConfigError, match=r"train\.batch_size"):
        RunConfig.from_dict({"train": {"batch_size": 0}})
    with pytest.raises(ConfigError, match=r"train\.lr must be a number"):
        RunConfig.from_dict({"train": {"lr": "fast"}})
    with pytest.raises(ConfigError, match=r"train\.precision"):
        RunConfig.from_dict({"train": {"precision": "fp8"}})
    with pytest.raises(ConfigError, match=r"data\.text_encoder must be one of \['hash', 'minilm', 'auto'\]"):
        RunConfig.from_dict({"data": {"text_encoder": "bert"}})
    with pytest.raises(ConfigError, match="n_heads"):
        RunConfig.from_dict({"model": {"policy": "prism", "d_model": 30, "n_heads": 4}})
    with pytest.raises(ConfigError, match="section.field=value"):
        apply_overrides({}, ["train.lr"])


def test_dotted_overrides_coerce_types_and_round_trip(tmp_path):
    cfg_file = tmp_path / "c.yaml"
    cfg_file.write_text("train:\n  lr: 5e-4\n")  # YAML 1.1 reads 5e-4 as a string
    cfg = RunConfig.load(cfg_file, ["train.lr=1e-3", "model.memory_steps=32", "train.augment.contrast=[0.8, 1.2]",
                                    "name=other", "data.cameras=[a, b]"])
    assert cfg.train.lr == 1e-3 and isinstance(cfg.train.lr, float)
    assert cfg.model.overrides["memory_steps"] == 32 and cfg.name == "other"
    assert cfg.train.augment.contrast == (0.8, 1.2) and cfg.data.cameras == ("a", "b")
    saved = tmp_path / "saved.yaml"
    saved.write_text(cfg.to_yaml())
    assert RunConfig.load(saved).to_dict() == cfg.to_dict()
    grid = cfg.with_overrides(["model.policy=full", "seed=2"])
    assert (grid.model.policy, grid.seed, grid.train.lr, cfg.model.policy) == ("full", 2, 1e-3, "prism")
    with pytest.raises(ConfigError, match="unknown field 'seeds'"):
        cfg.with_overrides(["seeds=2"])


# ---------------------------------------------------------------------- schedule ----------
def test_warmup_then_cosine():
    f = [lr_factor(s, 100, 10, 0.1) for s in range(100)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0)
    assert all(a < b for a, b in zip(f[:10], f[1:10]))           # linear warm-up
    assert all(a >= b for a, b in zip(f[10:], f[11:]))           # then non-increasing
    assert f[99] == pytest.approx(0.1) and f[55] == pytest.approx(0.55, abs=0.02)


def test_weight_decay_only_on_matrices():
    model = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.LayerNorm(4))
    opt = build_adamw(model, 1e-3, 0.1, (0.9, 0.95), 1e-8)
    decay, no_decay = opt.param_groups
    assert decay["weight_decay"] == 0.1 and [p.dim() for p in decay["params"]] == [2]
    assert no_decay["weight_decay"] == 0.0 and all(p.dim() == 1 for p in no_decay["params"])


# ---------------------------------------------------------------------- sampler -----------
def test_sampler_is_a_resumable_function_of_seed_and_epoch():
    s = ResumableBatchSampler(23, 4, seed=5)
    assert s.batches_per_epoch == 5
    e0 = list(s.iter_epoch(0))
    assert len({i for b in e0 for i in b}) == 20 and all(len(b) == 4 for b in e0)
    assert e0 == list(ResumableBatchSampler(23, 4, seed=5).iter_epoch(0))
    assert e0 != list(s.iter_epoch(1)) and e0 != list(ResumableBatchSampler(23, 4, seed=6).iter_epoch(0))
    assert list(s.iter_epoch(0, start=3)) == e0[3:]


def test_sampler_shards_partition_the_global_batch():
    full = ResumableBatchSampler(40, 8, seed=1)
    shards = [list(ResumableBatchSampler(40, 8, seed=1, rank=r, world_size=2, grad_accum=2).iter_epoch(2))
              for r in range(2)]
    for i, batch in enumerate(full.iter_epoch(2)):
        # step i: accumulation a on rank r is micro-batch a * world + r
        parts = [shards[0][2 * i], shards[1][2 * i], shards[0][2 * i + 1], shards[1][2 * i + 1]]
        assert sum(parts, []) == batch
    with pytest.raises(ValueError, match="divisible"):
        ResumableBatchSampler(40, 6, seed=1, world_size=4)
    with pytest.raises(ValueError, match="fewer than train.batch_size"):
        ResumableBatchSampler(3, 8, seed=1)


# ---------------------------------------------------------------------- augmentation ------
def test_augmentations_touch_state_and_pixels_not_features():
    g = torch.Generator().manual_seed(0)
    batch = {"observation.state": torch.zeros(64, 8, 5), "observation.features.cam0": torch.ones(64, 8, 2, 3),
             "observation.images.cam1": torch.full((64, 8, 3, 6, 6), 128, dtype=torch.uint8),
             "action": torch.zeros(64, 8, 2, 3)}
    cfg = AugmentConfig(proprio_noise_std=0.005, brightness=(-0.1, 0.1), contrast=(0.8, 1.2))
    out = augment_batch(batch, cfg, g)
    assert torch.equal(out["observation.features.cam0"], batch["observation.features.cam0"])
    assert torch.equal(out["action"], batch["action"])
    assert out["observation.state"].std().item() == pytest.approx(0.005, rel=0.1)
    img = out["observation.images.cam1"]
    assert img.dtype == torch.float32 and 0 <= img.min() and img.max() <= 1
    shift = img - 128 / 255                                     # uniform image: contrast does nothing
    per_window = shift.flatten(1)
    assert torch.allclose(per_window, per_window[:, :1].expand_as(per_window))  # one draw per window
    assert shift.abs().max() <= 0.1 + 1e-6 and shift[:, 0, 0, 0, 0].std() > 0.02
    assert torch.equal(batch["observation.state"], torch.zeros(64, 8, 5))         # input untouched


def test_random_shift_moves_patch_features_as_the_shifted_image_would_encode():
    from prism.encoders.frozen import load_frozen_encoder, pooled_image_to_tokens, tokens_to_pooled_image
    from prism.training.augment import shift_images

    enc = load_frozen_encoder("patch4")                 # 2x2 tokens of 4x4 RGB: an 8x8 image at 8x8 px
    frames = np.random.default_rng(0).integers(0, 256, (3, 8, 8, 3), dtype=np.uint8)
    tokens = enc.encode(frames)[None]                    # (B=1, T=3, 4, 48)
    image = tokens_to_pooled_image(tokens)
    assert torch.allclose(image[0], torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255 - 0.5, atol=1e-6)
    assert torch.equal(pooled_image_to_tokens(image, 2), tokens)
    # one pixel (1/8 of the side) to the right, edges replicated: the encoding of the shifted frames
    moved = np.concatenate([frames[:, :, :1], frames[:, :, :-1]], axis=2)
    shifted = pooled_image_to_tokens(shift_images(image, torch.tensor([[1 / 8, 0.0]])), 2)
    assert torch.allclose(shifted, enc.encode(moved)[None], atol=1e-6)
    moved_up = np.concatenate([frames[:, 1:], frames[:, -1:]], axis=1)
    shifted_up = pooled_image_to_tokens(shift_images(image, torch.tensor([[0.0, -1 / 8]])), 2)
    assert torch.allclose(shifted_up, enc.encode(moved_up)[None], atol=1e-6)
    with pytest.raises(ValueError, match="patch encoder's"):
        tokens_to_pooled_image(torch.zeros(1, 2, 4, 50))


def test_random_shift_augments_features_and_pixels_once_per_window():
    g = torch.Generator().manual_seed(0)
    ramp = torch.linspace(-0.5, 0.5, 8).expand(8, 8)                   # brighter to the right
    image = torch.stack([ramp] * 3)[None, None].expand(32, 4, 3, 8, 8).contiguous()
    from prism.encoders.frozen import pooled_image_to_tokens, tokens_to_pooled_image

    batch = {"observation.features.cam0": pooled_image_to_tokens(image, 2),
             "observation.images.cam1": (image + 0.5).mul(255).round().to(torch.uint8),
             "observation.state": torch.zeros(32, 4, 5)}
    out = augment_batch(batch, AugmentConfig(shift=0.1), g)
    moved = tokens_to_pooled_image(out["observation.features.cam0"])
    assert torch.equal(out["observation.state"], batch["observation.state"])      # no noise asked for
    delta = (moved - image)[..., 4, 4]                                # the centre pixel, per window and frame
    assert torch.allclose(delta, delta[:, :1].expand_as(delta))     # one draw per window
    assert delta.abs().max() > 0.02 and delta[:, 0, 0].std() > 0.01   # windows moved, by different amounts
    step = 1 / 7                                                       # the ramp's step per pixel
    assert delta.abs().max() <= 0.1 * 8 * step + 1e-5               # at most 0.1 of the side = 0.8 px
    pixels = out["observation.images.cam1"]
    assert pixels.dtype == torch.float32 and not torch.allclose(pixels, batch["observation.images.cam1"] / 255)
    same = augment_batch(batch, AugmentConfig(), g)
    assert torch.equal(same["observation.features.cam0"], batch["observation.features.cam0"])
    with pytest.raises(ConfigError, match=r"train\.augment\.shift is a fraction"):
        RunConfig.from_dict({"train": {"augment": {"shift": 0.5}}})
    with pytest.raises(ConfigError, match="encoded by a learned network"):
        RunConfig.from_dict({"data": {"encoder_id": "resnet18:w.pth"}, "train": {"augment": {"shift": 0.05}}})
    assert RunConfig.from_dict({"data": {"encoder_id": "patch4x8"},
                                "train": {"augment": {"shift": 0.05}}}).train.augment.shift == 0.05


@pytest.mark.parametrize("encoder_id", ["patchy", "patch4x", "patch4-mine", "vit-mae:", "resnet18", "dino"])
def test_an_unknown_encoder_id_is_a_config_error_before_any_data_is_read(encoder_id):
    with pytest.raises(ConfigError, match=rf"data\.encoder_id: unknown encoder id '{encoder_id}'; known kinds"):
        RunConfig.from_dict({"data": {"encoder_id": encoder_id, "path": "no/such/file.hdf5"}})


@pytest.mark.parametrize("encoder_id, why", [("patch5", "needs a square K"), ("patch0", "needs a square K"),
                                             ("patch4x0", "needs P >= 1")])
def test_a_patch_grid_that_cannot_be_built_is_a_config_error_too(encoder_id, why):
    with pytest.raises(ConfigError, match=rf"data\.encoder_id: encoder id '{encoder_id}': patch<K>.* {why}"):
        RunConfig.from_dict({"data": {"encoder_id": encoder_id, "path": "no/such/file.hdf5"}})


# ---------------------------------------------------------------------- checkpoints -------
def test_optimizer_and_rng_round_trip_through_safetensors(tmp_path):
    torch.manual_seed(0)
    model = torch.nn.Linear(4, 3)
    opt = build_adamw(model, 1e-2, 0.01, (0.9, 0.95), 1e-8)
    for _ in range(3):
        model(torch.randn(2, 4)).square().sum().backward()
        opt.step()
    tensors, meta = ckpt._optimizer_to_flat(opt)
    opt2 = build_adamw(torch.nn.Linear(4, 3), 1e-2, 0.01, (0.9, 0.95), 1e-8)
    ckpt._optimizer_from_flat(opt2, tensors, json.loads(json.dumps(meta)))
    for a, b in zip(opt.state_dict()["state"].values(), opt2.state_dict()["state"].values()):
        assert all(torch.equal(a[k], b[k]) for k in a)
    gen = torch.Generator().manual_seed(9)
    state = ckpt.capture_rng(gen)
    expect = (torch.rand(3), np.random.rand(3), torch.rand(2, generator=gen))
    ckpt.restore_rng(state, gen)
    got = (torch.rand(3), np.random.rand(3), torch.rand(2, generator=gen))
    assert torch.equal(expect[0], got[0]) and np.array_equal(expect[1], got[1]) and torch.equal(expect[2], got[2])


# ---------------------------------------------------------------------- end to end --------
def test_train_writes_the_run_folder_and_learns(tmp_path):
    cfg = tiny_config(tmp_path, train={"max_steps": 80, "lr": 1e-2, "log_every": 10, "checkpoint_every": 20,
                                       "keep_checkpoints": 2, "tensorboard": True})
    policy_dir = train(cfg)
    run = cfg.run_dir
    assert policy_dir == run / "policy"
    assert RunConfig.load(run / "config.yaml").to_dict() == cfg.to_dict()
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == list(range(10, 81, 10))
    assert lines[-1]["loss"] < 0.75 * lines[0]["loss"]
    assert all(x["timesteps_per_s"] > 0 for x in lines)
    assert (run / "checkpoints" / "last").read_text().strip() == "step_80"
    assert sorted(p.name for p in (run / "checkpoints").glob("step_*")) == ["step_60", "step_80"]
    assert list((run / "tensorboard").glob("events.out.tfevents.*"))
    policy = prism.load_policy(policy_dir)
    assert policy.config.memory_steps == 4 and policy.config.state_dim == 5 and policy.config.chunk_size == 4
    assert json.loads((policy_dir / "observation_adapter.json").read_text())["cameras"] == ["cam0"]
    assert torch.allclose(policy.normalizer.action_std, torch.full((3,), 0.8))  # dataset stats applied
    # running the finished run again resumes at its end: nothing changes; a half-written save is cleared
    before = _weights(policy_dir)
    (run / "checkpoints" / ".tmp_step_81_123").mkdir()
    train(cfg)
    after = _weights(policy_dir)
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert not list((run / "checkpoints").glob(".tmp_*"))


def test_progress_reaches_a_log_file_too(tmp_path, capsys):
    """Not a terminal (nohup, a batch job): the bar still says where the run is, at its start and end."""
    train(tiny_config(tmp_path, train={"max_steps": 4, "progress": True}))
    err = capsys.readouterr().err
    assert "tiny" in err and "4/4" in err


def test_init_from_starts_at_the_trained_weights(tmp_path):
    source = train(tiny_config(tmp_path, name="source", train={"max_steps": 3}))
    trainer = Trainer(tiny_config(tmp_path, name="finetune", train={"init_from": str(source.parent)}))
    expect = _weights(source)
    assert all(torch.equal(v, expect[k]) for k, v in trainer.policy.state_dict().items())
    with pytest.raises(ckpt.CheckpointError, match="holds a 'prism' policy"):
        Trainer(tiny_config(tmp_path, name="other", model={"policy": "lstm", "d_model": 16, "n_layers": 2,
                                                            "text_dim": 16, "head_hidden": 32},
                            train={"init_from": str(source)}))


@pytest.mark.parametrize("name", prism.available_policies())
def test_every_registered_architecture_goes_through_the_same_trainer(tmp_path, name):
    model = {"policy": name, "d_model": 16, "n_layers": 3, "n_heads": 2, "head_hidden": 32, "text_dim": 16}
    cfg = tiny_config(tmp_path, name=name, model=model,
                      data={"memory_steps": 4}, train={"max_steps": 2, "checkpoint_every": 2})
    policy_dir = train(cfg)
    policy = prism.load_policy(policy_dir)
    assert policy.name == name
    first = _weights(ckpt.latest_checkpoint(cfg.run_dir / "checkpoints") / "policy")
    torch.manual_seed(cfg.seed)  # the trainer's initial weights
    fresh = prism.make_policy(name, **{k: v for k, v in model.items() if k != "policy"}, state_dim=5, action_dim=3,
                              cameras=("cam0",), tokens_per_camera=2, feature_dim=8, chunk_size=4,
                              memory_steps=policy.config.memory_steps)
    assert policy.config == fresh.config
    params = {k for k, _ in fresh.named_parameters()}
    changed = [k for k, v in fresh.state_dict().items() if k in params and not torch.equal(first[k], v)]
    assert len(changed) > len(params) // 2, f"only {len(changed)}/{len(params)} parameters were trained"


def test_grad_accumulation_matches_one_big_batch(tmp_path):
    cfg1 = tiny_config(tmp_path, train={"augment": {}})
    cfg2 = tiny_config(tmp_path, train={"augment": {}, "grad_accum": 2})
    data = NoPadDataset("synthetic:32", memory_steps=4, chunk_size=4, text_dim=16)
    t1, t2 = Trainer(cfg1, dataset=data), Trainer(cfg2, dataset=data)
    b1 = [torch.utils.data.default_collate([data[i] for i in t1.sampler.global_batch(0, 0)])]
    idx = t2.sampler.global_batch(0, 0)
    b2 = [torch.utils.data.default_collate([data[i] for i in idx[:2]]),
          torch.utils.data.default_collate([data[i] for i in idx[2:]])]
    t1.compute_gradients(b1)
    t2.compute_gradients(b2)
    for (n, p1), p2 in zip(t1.policy.named_parameters(), t2.policy.parameters()):
        assert torch.allclose(p1.grad, p2.grad, atol=1e-6, rtol=1e-4), n


def test_ema_weights_are_the_saved_policy(tmp_path):
    cfg = tiny_config(tmp_path, train={"ema_decay": 0.9, "max_steps": 8})
    trainer = Trainer(cfg)
    policy_dir = trainer.fit()
    saved = _weights(policy_dir)
    assert all(torch.allclose(saved[k], trainer.ema.shadow[k].to(saved[k].dtype)) for k in saved)
    raw = trainer.policy.state_dict()
    assert any(not torch.equal(saved[k], raw[k]) for k in saved if raw[k].is_floating_point())
    # the checkpoint holds the raw weights; resuming restores the EMA too
    last = ckpt.latest_checkpoint(cfg.run_dir / "checkpoints")
    assert all(torch.equal(raw[k], v) for k, v in _weights(last / "policy").items())


# ---------------------------------------------------------------------- resume ------------
def _train_subprocess(cfg_file: Path, env: dict, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "prism.train", str(cfg_file), *extra], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _subprocess_env(**more) -> dict:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]),
               OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PRISM_TEXT_ENCODER="hash")
    env.update(more)
    return env


def test_resume_after_sigkill_gives_the_same_weights(tmp_path):
    steps = 40
    train_section = {"max_steps": steps, "checkpoint_every": 3, "log_every": 5, "threads": 1, "ema_decay": 0.8,
                     "augment": {"proprio_noise_std": 0.05}}
    model = {"policy": "prism", "d_model": 16, "n_layers": 3, "n_heads": 2, "head_hidden": 32,
             "memory_steps": 4, "text_dim": 16, "dropout": 0.1, "attn_token_drop": 0.1}  # RNG in the loop
    ref_cfg = tiny_config(tmp_path, name="reference", model=model, train=train_section)
    reference = _weights(train(ref_cfg))

    cfg = tiny_config(tmp_path, name="killed", model=model, train=train_section)
    cfg_file = tmp_path / "killed.yaml"
    cfg_file.write_text(cfg.to_yaml())
    env = _subprocess_env(PRISM_TEST_DATA_DELAY="0.02")  # ~80 ms a step: room to kill mid-run
    proc = _train_subprocess(cfg_file, env)
    last = cfg.run_dir / "checkpoints" / "last"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if last.is_file() and int(last.read_text().strip()[5:]) >= 9:
            break
        time.sleep(0.005)
    assert proc.poll() is None, "training finished (or died) before it could be killed:\n" + proc.stdout.read()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    proc.stdout.close()
    killed_at = int(last.read_text().strip()[5:])
    assert 9 <= killed_at < steps and not (cfg.run_dir / "policy").exists()

    resumed = _train_subprocess(cfg_file, _subprocess_env())
    out, _ = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, out
    assert f"{steps - killed_at} steps ({steps}/{steps})" in out
    final = _weights(cfg.run_dir / "policy")
    assert final.keys() == reference.keys()
    diff = {k: float((final[k] - reference[k]).abs().max()) for k in final if not torch.equal(final[k], reference[k])}
    assert not diff, f"resumed weights differ from the uninterrupted run: {diff}"
    lines = [json.loads(x)["step"] for x in (cfg.run_dir / "metrics.jsonl").read_text().splitlines()]
    assert lines == sorted(set(lines)) and lines[-1] == steps   # no duplicate log lines after resume

    # SIGTERM (pre-emption): the run checkpoints the step it reached, exits 143, and resumes exactly
    stopped = tiny_config(tmp_path, name="stopped", model=model, train={**train_section, "checkpoint_every": 100})
    stopped_file = tmp_path / "stopped.yaml"
    stopped_file.write_text(stopped.to_yaml())
    proc = _train_subprocess(stopped_file, env)
    metrics_file = stopped.run_dir / "metrics.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None and not (metrics_file.is_file() and metrics_file.stat().st_size):
        time.sleep(0.005)  # the first log line (step 5) is written: training is under way
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 143, out
    stopped_at = int((stopped.run_dir / "checkpoints" / "last").read_text().strip()[5:])
    assert 5 <= stopped_at < steps and f"stopped by SIGTERM at step {stopped_at}/{steps}" in out
    resumed = _train_subprocess(stopped_file, _subprocess_env())
    out, _ = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, out
    final = _weights(stopped.run_dir / "policy")
    assert all(torch.equal(final[k], reference[k]) for k in reference)


def _children(pid: int, marker: str) -> list[int]:
    """PIDs of ``pid``'s child processes whose command line contains ``marker`` (Linux /proc)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            cmdline = (stat.parent / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if int(fields[1]) == pid and marker in cmdline:
            found.append(int(stat.parent.name))
    return found


def _running(pid: int) -> bool:
    """Alive and not a zombie (an exited orphan may wait for a container's init to reap it)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads child processes from Linux /proc")
def test_parallel_training_children_stop_when_their_parent_is_killed(tmp_path):
    """`kill` on a quickstart or experiment (not Ctrl-C, which reaches the whole group) must not leave
    its training processes running: each checkpoints the step it reached and exits."""
    configs = []
    for name in ("a", "b"):
        cfg = tiny_config(tmp_path, name=name, train={"max_steps": 400, "checkpoint_every": 1000, "threads": 1})
        path = tmp_path / f"{name}.yaml"
        path.write_text(cfg.to_yaml())
        configs.append((cfg, path))
    script = ("import sys\nfrom prism.pipeline import train_in_parallel\nfrom prism.run_config import RunConfig\n"
              "train_in_parallel([RunConfig.load(p) for p in sys.argv[1:]], processes=2)\n")
    parent = subprocess.Popen([sys.executable, "-c", script, *(str(p) for _, p in configs)],
                              env=_subprocess_env(PRISM_TEST_DATA_DELAY="0.02"), stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    logs = [cfg.run_dir / "metrics.jsonl" for cfg, _ in configs]
    deadline = time.time() + 120
    while time.time() < deadline and not all(f.is_file() and f.stat().st_size for f in logs):
        time.sleep(0.05)  # both runs have logged a step: training is under way in both children
    workers = _children(parent.pid, "spawn_main")  # the pool's workers, not its resource tracker
    assert parent.poll() is None and len(workers) == 2, f"expected two training children, found {workers}"
    parent.kill()
    parent.wait()
    deadline = time.time() + 60
    while time.time() < deadline and any(_running(p) for p in workers):
        time.sleep(0.1)
    alive = [p for p in workers if _running(p)]
    for p in alive:
        os.kill(p, signal.SIGKILL)  # do not leave them behind if the test fails
    assert not alive, f"training children {alive} outlived their killed parent by 60 s"
    for cfg, _ in configs:
        last = cfg.run_dir / "checkpoints" / "last"
        assert last.is_file(), "the orphaned run exited without saving the step it reached"
        assert 0 < int(last.read_text().strip()[5:]) < 400 and not (cfg.run_dir / "policy").exists()


def test_resume_refuses_another_observation_layout_before_training(tmp_path):
    cfg = tiny_config(tmp_path, train={"max_steps": 4})
    train(cfg)
    ck_before = sorted(p.name for p in (cfg.run_dir / "checkpoints").iterdir())
    other = tiny_config(tmp_path, data={"path": "synthetic:32:b"}, train={"max_steps": 8})
    with pytest.raises(ckpt.CheckpointError, match=r"another observation layout.*state_dim: checkpoint 5, this run 7"):
        train(other)
    assert sorted(p.name for p in (cfg.run_dir / "checkpoints").iterdir()) == ck_before
    # a changed recipe is refused too, naming what changed
    with pytest.raises(ConfigError, match=r"train\.lr: 0\.003 -> 0\.001"):
        train(tiny_config(tmp_path, train={"max_steps": 4, "lr": 1e-3}))
    # init_from a policy for another layout: refused before the first step
    with pytest.raises(ckpt.CheckpointError, match="state_dim: checkpoint 5, this run 7"):
        Trainer(tiny_config(tmp_path, name="ft", data={"path": "synthetic:32:b"},
                            train={"init_from": str(cfg.run_dir / "policy")}))


def test_model_layout_fields_must_agree_with_the_data(tmp_path):
    with pytest.raises(ConfigError, match=r"model\.state_dim=9 but the dataset gives 5"):
        Trainer(tiny_config(tmp_path, model={"state_dim": 9}))
    with pytest.raises(ConfigError, match="train.freeze"):
        Trainer(tiny_config(tmp_path, train={"freeze": ["no_such_module"]}))


def test_cli_rejects_unknown_fields_before_work(tmp_path, capsys):
    from prism.cli import main

    cfg_file = tmp_path / "c.yaml"
    cfg_file.write_text(tiny_config(tmp_path).to_yaml())
    assert main(["train", str(cfg_file), "train.warmup=3"]) == 2
    assert "unknown field 'train.warmup'" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()
    assert main(["train", str(cfg_file), "train.lr=2e-3", "--print-config"]) == 0
    assert "lr: 0.002" in capsys.readouterr().out


# ---------------------------------------------------------------------- DDP ---------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, cfg_dict: dict, out_dir: str) -> None:
    import torch.distributed as dist

    from prism.training.distributed import DistInfo

    torch.set_num_threads(1)
    sys.path.insert(0, str(TESTS))
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), PRISM_TEXT_ENCODER="hash")
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        cfg = RunConfig.from_dict(cfg_dict)
        data = NoPadDataset(cfg.data.path, memory_steps=4, chunk_size=4, text_dim=16)
        trainer = Trainer(cfg, dataset=data, dist_info=DistInfo(rank, world, 0, False))
        loader = iter(trainer._loader(0, 0))
        micro = [next(loader) for _ in range(cfg.train.grad_accum)]
        metrics, steps = trainer.compute_gradients(micro)
        grads = {n: p.grad.detach().clone() for n, p in trainer.policy.named_parameters()}
        torch.save({"grads": grads, "steps": steps}, os.path.join(out_dir, f"rank{rank}.pt"))
        trainer.release_process_group()
    finally:
        dist.destroy_process_group()


def test_ddp_two_gloo_processes_match_single_process_gradients(tmp_path):
    import torch.multiprocessing as mp

    cfg = tiny_config(tmp_path, train={"batch_size": 8, "augment": {}})
    mp.spawn(_ddp_worker, args=(2, _free_port(), cfg.to_dict(), str(tmp_path)), nprocs=2, join=True)
    single = Trainer(cfg, dataset=NoPadDataset(cfg.data.path, memory_steps=4, chunk_size=4, text_dim=16))
    single.compute_gradients([next(iter(single._loader(0, 0)))])
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in range(2)]
    assert ranks[0]["steps"] + ranks[1]["steps"] == 8 * 4          # the two shards form the global batch
    for name, p in single.policy.named_parameters():
        g0, g1 = ranks[0]["grads"][name], ranks[1]["grads"][name]
        assert torch.equal(g0, g1), f"ranks disagree on {name} after all-reduce"
        assert torch.allclose(g0, p.grad, atol=1e-6, rtol=1e-4), name


def test_torchrun_two_processes_train_like_one(tmp_path):
    """The CLI under torchrun (gloo on CPU) ends at the weights of a single-process run on the same
    global batches (no padding, no augmentation: DDP's mean of rank means is the global mean)."""
    cfg = tiny_config(tmp_path, data={"dataset": "test_train:NoPadDataset"},
                      train={"batch_size": 8, "augment": {}, "max_steps": 6, "checkpoint_every": 3, "threads": 1})
    cfg_file = tmp_path / "c.yaml"
    cfg_file.write_text(cfg.to_yaml())
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--standalone",
           "-m", "prism.train", str(cfg_file), "name=ddp"]
    # faulthandler: a rank that aborts prints where (a rank used to abort in interpreter finalisation,
    # rarely, "terminate called without an active exception"; ranks now end with os._exit)
    env = _subprocess_env(PYTHONFAULTHANDLER="1")
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    ddp_dir = cfg.run_dir.parent / "ddp"
    assert json.loads((ddp_dir / "run_info.json").read_text())["world_size"] == 2
    single = _weights(train(cfg))
    ddp = _weights(ddp_dir / "policy")
    for k in single:
        assert torch.allclose(single[k], ddp[k], atol=2e-5), k
    # a DDP run resumed from its middle checkpoint ends bit-exactly where it ended before
    (ddp_dir / "checkpoints" / "last").write_text("step_3\n")
    shutil.rmtree(ddp_dir / "policy")
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and "3 steps (6/6)" in out.stdout, out.stdout + out.stderr
    resumed = _weights(ddp_dir / "policy")
    assert all(torch.equal(resumed[k], ddp[k]) for k in ddp)


def test_throughput_benchmark_quick_writes_json(tmp_path):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import bench_train_throughput as bench
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    out = tmp_path / "t.json"
    assert bench.main(["--quick", "--policies", "prism", "full", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    rows = {(r["policy"], r["memory_steps"]): r for r in report["results"]}
    assert set(rows) == {("prism", 4), ("prism", 8), ("full", 4), ("full", 8)}
    # every step of every window is supervised: 2 windows x n steps per optimizer step
    assert all(r["timesteps_per_s"] == pytest.approx(r["steps_per_s"] * 2 * n) for (_, n), r in rows.items())
    torch.set_num_threads(1)


def test_trains_on_a_tiny_hdf5_file_through_history_dataset(tmp_path):
    pytest.importorskip("prism.data.sampler")
    demos = write_training_demos(tmp_path / "demos.hdf5")
    cfg = RunConfig.from_dict({
        "name": "hdf5", "output_dir": str(tmp_path / "runs"),
        "model": {"policy": "prism", "d_model": 16, "n_layers": 3, "n_heads": 2, "head_hidden": 32,
                  "memory_steps": 4},
        "data": {"path": str(demos), "encoder_id": "patch4", "memory_stride": 2, "chunk_size": 3, "text_dim": 32},
        "train": {"max_steps": 4, "batch_size": 4, "warmup_steps": 1, "checkpoint_every": 2, "progress": False,
                  "tensorboard": False, "device": "cpu", "augment": {"proprio_noise_std": 0.005}}})
    policy_dir = train(cfg)
    policy = prism.load_policy(policy_dir)
    c = policy.config
    assert (c.state_dim, c.action_dim, c.tokens_per_camera, c.chunk_size, c.text_dim) == (5, 3, 4, 3, 32)
    assert list(c.cameras) == ["robot0_agentview_center", "robot0_eye_in_hand"]
    from prism.data.observation_adapter import ObservationAdapter

    adapter = ObservationAdapter.load(policy_dir)
    assert adapter.encoder_id == "patch4" and adapter.state_keys == ["robot0_eef_pos", "robot0_gripper_qpos"]
    # pixels without a vision encoder: refused before any step, with the fix in the message
    pixels = {**cfg.to_dict(), "name": "pixels", "data": {**cfg.to_dict()["data"], "encoder_id": None}}
    with pytest.raises(ConfigError, match="data.encoder_id"):
        Trainer(RunConfig.from_dict(pixels))
    # pixels with a trainable encoder: brightness/contrast act on the images
    pixels["model"].update(vision_encoder="cnn", tokens_per_camera=4, feature_dim=16)
    pixels["train"]["augment"].update(brightness=[-0.1, 0.1], contrast=[0.8, 1.2])
    policy = prism.load_policy(train(RunConfig.from_dict(pixels)))
    assert policy.config.vision_encoder == "cnn" and policy.config.image_size == 8


def test_a_finished_run_run_again_leaves_its_folder_alone_and_restores_a_lost_policy(tmp_path, capsys):
    demos = write_training_demos(tmp_path / "demos.hdf5")
    cfg = RunConfig.from_dict({
        "name": "done", "output_dir": str(tmp_path / "runs"),
        "model": {"policy": "prism", "d_model": 16, "n_layers": 3, "n_heads": 2, "head_hidden": 32, "memory_steps": 4},
        "data": {"path": str(demos), "encoder_id": "patch4", "memory_stride": 2, "chunk_size": 3, "text_dim": 32},
        "train": {"max_steps": 3, "batch_size": 4, "warmup_steps": 1, "checkpoint_every": 3, "progress": False,
                  "tensorboard": False, "device": "cpu"}})
    policy_dir = train(cfg)
    files = [policy_dir / "model.safetensors", policy_dir / "config.json", cfg.run_dir / "config.yaml",
             cfg.run_dir / "run_info.json"]
    stamps = [f.stat().st_mtime_ns for f in files]
    weights = load_file(policy_dir / "model.safetensors")
    capsys.readouterr()
    assert train(cfg) == policy_dir  # e.g. a resumed grid: nothing rewritten that an evaluation may be reading
    assert [f.stat().st_mtime_ns for f in files] == stamps
    assert "already complete (3/3 steps) ->" in capsys.readouterr().out
    shutil.rmtree(policy_dir)  # a policy folder lost after the run finished comes back from the last checkpoint
    assert train(cfg) == policy_dir and "policy folder written again" in capsys.readouterr().out
    again = load_file(policy_dir / "model.safetensors")
    assert weights.keys() == again.keys() and all(torch.equal(weights[k], again[k]) for k in weights)


def test_the_features_or_pixels_rule_names_both_fixes():
    from prism.train import check_visual_inputs

    check_visual_inputs(True, None, "prism", "patch4")  # features for a feature policy
    check_visual_inputs(False, "cnn", "prism", None)  # pixels for a policy that encodes them
    with pytest.raises(ConfigError, match=r"data\.encoder_id=patch4 gives cached features.*'cnn'.*drop --encoder"):
        check_visual_inputs(True, "cnn", "prism", "patch4")
    with pytest.raises(ConfigError, match=r"prism-nomem reads cached features.*--encoder patch4.*vision_encoder=cnn"):
        check_visual_inputs(False, None, "prism-nomem", None)


def test_normalize_language_takes_the_training_instructions_statistics(tmp_path):
    from prism.data.sampler import HistoryDataset

    demos = write_training_demos(tmp_path / "demos.hdf5")
    cfg = RunConfig.from_dict({
        "name": "lang", "output_dir": str(tmp_path / "runs"),
        "model": {"policy": "prism", "d_model": 16, "n_layers": 3, "n_heads": 2, "head_hidden": 32,
                  "memory_steps": 4, "normalize_language": True},
        "data": {"path": str(demos), "encoder_id": "patch4", "chunk_size": 3, "text_dim": 32, "text_encoder": "hash"},
        "train": {"max_steps": 2, "batch_size": 2, "warmup_steps": 1, "checkpoint_every": 2, "progress": False,
                  "tensorboard": False, "device": "cpu"}})
    policy = prism.load_policy(train(cfg))
    ds = HistoryDataset(demos, encoder_id="patch4", memory_steps=4, chunk_size=3, text_dim=32, text_encoder="hash")
    assert policy.config.normalize_language
    assert torch.allclose(policy.normalizer.task_mean, torch.tensor(ds.stats["task"]["mean"], dtype=torch.float32))
    assert torch.allclose(policy.normalizer.task_std, torch.tensor(ds.stats["task"]["std"], dtype=torch.float32))


def test_a_bad_value_from_an_override_is_reported_as_that_override(tmp_path):
    """The file is fine, the command line is not: the message names the override, not only the file."""
    lite = ROOT / "configs" / "lite.yaml"
    with pytest.raises(ConfigError, match=r"lite\.yaml with the override 'model\.prev_action_drop=2': "
                                          r"prev_action_drop must be in \[0, 1\]"):
        RunConfig.load(lite, ["name=fine", "model.prev_action_drop=2", "train.lr=1e-3"])
    with pytest.raises(ConfigError, match=r"with the override 'train\.lrr=1'.*did you mean 'lr'"):
        RunConfig.load(lite, ["train.lrr=1"])
    # a file that is wrong by itself keeps the file's message, whatever the overrides
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"train": {"lr": -1.0}}))
    with pytest.raises(ConfigError, match=r"^.*bad\.yaml: train\.lr must be > 0") as err:
        RunConfig.load(bad, ["seed=1"])
    assert "override" not in str(err.value)
