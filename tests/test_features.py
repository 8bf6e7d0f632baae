"""Frozen-feature cache: contents, atomic writes, stale-cache detection, the CLI."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from _features_helpers import CAMERAS, bump_action, decode_frame_value, frame_value, write_demo_file  # noqa: E402

from prism.data.features import (StaleCacheError, build_feature_cache, cache_path,  # noqa: E402
                                 open_feature_cache)
from prism.encoders.frozen import load_frozen_encoder  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture
def demos(tmp_path):
    return write_demo_file(tmp_path / "demos.hdf5", lengths=(10, 7), image_size=16)


def test_cache_holds_float16_tokens_of_every_frame(demos):
    path = build_feature_cache(demos, "patch16", log=None)
    assert path == cache_path(demos, "patch16") == Path(str(demos) + ".features") / "patch16.h5"
    with h5py.File(path, "r") as f:
        assert f.attrs["encoder_id"] == "patch16"
        assert (f.attrs["num_tokens"], f.attrs["feature_dim"]) == (16, 48)
        assert json.loads(f.attrs["cameras"]) == list(CAMERAS)
        assert sorted(f) == ["demo_0", "demo_1"]
        x = f["demo_1/robot0_eye_in_hand"][()]
    assert x.dtype == np.float16 and x.shape == (7, 16, 48)
    np.testing.assert_array_equal(decode_frame_value(x[:, 3, 5]), [frame_value(1, t, 1) for t in range(7)])
    # exactly the encoder's output rounded to float16
    with h5py.File(demos, "r") as f:
        imgs = f["data/demo_1/obs/robot0_eye_in_hand_image"][()]
    np.testing.assert_array_equal(x, load_frozen_encoder("patch16").encode(imgs).numpy().astype(np.float16))
    assert not list(path.parent.glob(".*tmp*")), "no temporary files are left behind"


def test_cache_is_chunked_through_the_encoder(demos):
    a = build_feature_cache(demos, "cnn-random", chunk=3, log=None)
    with h5py.File(a, "r") as f:
        chunked = f["demo_0/robot0_agentview_center"][()]
    b = build_feature_cache(demos, "cnn-random", chunk=256, log=None)
    with h5py.File(b, "r") as f:
        np.testing.assert_allclose(f["demo_0/robot0_agentview_center"][()], chunked, atol=1e-3)


def test_missing_cache_is_built_and_fresh_cache_reused(demos):
    cache = open_feature_cache(demos, "patch16", log=None)
    assert cache.num_tokens == 16 and cache.cameras == list(CAMERAS)
    mtime = cache.path.stat().st_mtime_ns
    again = open_feature_cache(demos, "patch16", log=None)
    assert again.path.stat().st_mtime_ns == mtime, "an up-to-date cache is not rebuilt"
    assert again.features("demo_0", "robot0_agentview_center", slice(1, 8, 3)).shape == (3, 16, 48)


def test_changed_dataset_makes_the_cache_stale(demos):
    open_feature_cache(demos, "patch16", log=None)
    bump_action(demos)
    with pytest.raises(StaleCacheError) as err:
        open_feature_cache(demos, "patch16", log=None)
    msg = str(err.value)
    assert str(cache_path(demos, "patch16")) in msg and "dataset content changed" in msg
    assert f"prism cache-features --dataset {demos} --encoder patch16" in msg
    rebuilt = open_feature_cache(demos, "patch16", rebuild=True, log=None)
    from prism.data.hdf5 import DemoFile

    with DemoFile(demos) as f:
        assert rebuilt.dataset_hash == f.content_hash()


def test_cache_of_another_encoder_is_never_used(demos):
    src = build_feature_cache(demos, "patch16", log=None)
    shutil.copy(src, cache_path(demos, "patch4"))  # a cache for another encoder under this encoder's name
    with pytest.raises(StaleCacheError, match="built for encoder 'patch16', not 'patch4'"):
        open_feature_cache(demos, "patch4", log=None)


def test_cache_of_another_dataset_is_never_used(tmp_path, demos):
    other = write_demo_file(tmp_path / "other.hdf5", lengths=(5,), image_size=16)
    build_feature_cache(other, "patch16", log=None)
    dest = cache_path(demos, "patch16")
    dest.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(cache_path(other, "patch16"), dest)
    with pytest.raises(StaleCacheError, match="dataset content changed"):
        open_feature_cache(demos, "patch16", log=None)


def test_retrained_encoder_weights_make_the_cache_stale(tmp_path, demos):
    from prism.encoders.mae import MAEConfig, MaskedAutoencoder, save_encoder

    cfg = MAEConfig(patch_size=4, dim=16, depth=1, heads=2, num_tokens=4, decoder_dim=16, decoder_depth=1,
                    decoder_heads=2)
    folder = save_encoder(MaskedAutoencoder(cfg, 16), tmp_path / "mae")
    eid = f"vit-mae:{folder}"
    cache = open_feature_cache(demos, eid, log=None)
    assert (cache.num_tokens, cache.feature_dim) == (4, 16)
    torch.manual_seed(1)
    save_encoder(MaskedAutoencoder(cfg, 16), folder)  # same id, new weights
    with pytest.raises(StaleCacheError, match=r"encoder \(its weights or code\) changed"):
        open_feature_cache(demos, eid, log=None)


def test_missing_camera_makes_cache_stale(demos):
    build_feature_cache(demos, "patch16", cameras=["robot0_eye_in_hand"], log=None)
    with pytest.raises(StaleCacheError, match=r"has cameras \['robot0_eye_in_hand'\], not \['robot0_agentview_center'\]"):
        open_feature_cache(demos, "patch16", cameras=list(CAMERAS), log=None)
    with pytest.raises(ValueError, match=r"cameras \['wrist'\] not found"):
        build_feature_cache(demos, "patch16", cameras=["wrist"], log=None)


def test_failed_build_leaves_no_cache(demos, monkeypatch):
    enc = load_frozen_encoder("patch16")
    calls = {"n": 0}
    real = enc.encode

    def flaky(images):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("killed mid-build")
        return real(images)

    monkeypatch.setattr(enc, "encode", flaky)
    with pytest.raises(RuntimeError, match="killed mid-build"):
        build_feature_cache(demos, enc, log=None)
    folder = cache_path(demos, "patch16").parent
    assert not cache_path(demos, "patch16").exists() and not list(folder.iterdir())


def test_unreadable_cache_is_stale(demos):
    path = cache_path(demos, "patch16")
    path.parent.mkdir(parents=True)
    path.write_bytes(b"not hdf5")
    with pytest.raises(StaleCacheError, match="cannot be read"):
        open_feature_cache(demos, "patch16", log=None)


def test_cli_builds_reuses_and_rebuilds(demos, capsys):
    from prism.cli import main

    assert main(["cache-features", "--dataset", str(demos), "--encoder", "patch16"]) == 0
    assert "wrote" in capsys.readouterr().out
    assert main(["cache-features", "--dataset", str(demos), "--encoder", "patch16"]) == 0
    assert "up to date" in capsys.readouterr().out
    bump_action(demos)
    assert main(["cache-features", "--dataset", str(demos), "--encoder", "patch16"]) == 0
    out = capsys.readouterr().out
    assert "is stale: the dataset content changed" in out and "rebuilding" in out and "wrote" in out
    open_feature_cache(demos, "patch16", log=None)  # fresh again: no error


def test_cli_cache_dir(tmp_path, demos):
    from prism.cli import main

    out = tmp_path / "elsewhere"
    assert main(["cache-features", "--dataset", str(demos), "--encoder", "patch4", "--cache-dir", str(out)]) == 0
    assert (out / "patch4.h5").is_file() and not cache_path(demos, "patch4").exists()


def test_pretrained_encoder_to_cache_to_sampler(tmp_path, capsys):
    """prism pretrain-encoder -> prism cache-features --encoder vit-mae:<dir> -> HistoryDataset."""
    from prism.cli import main
    from prism.data.sampler import HistoryDataset

    data = write_demo_file(tmp_path / "demos.hdf5", lengths=(8, 6), image_size=16, textured=True)
    enc_dir = tmp_path / "mae"
    assert main(["pretrain-encoder", "--dataset", str(data), "--out", str(enc_dir), "--steps", "3",
                 "--batch-size", "4", "--patch-size", "4", "--dim", "16", "--depth", "1", "--heads", "2",
                 "--num-tokens", "4", "--decoder-dim", "16", "--decoder-depth", "1", "--warmup-steps", "1"]) == 0
    eid = f"vit-mae:{enc_dir}"
    assert main(["cache-features", "--dataset", str(data), "--encoder", eid]) == 0
    assert cache_path(data, eid).is_file()
    ds = HistoryDataset(data, encoder_id=eid, memory_steps=3, memory_stride=2, chunk_size=2, text_dim=16)
    assert (ds.tokens_per_camera, ds.feature_dim) == (4, 16)
    item = ds[7]  # demo_0, t=7: memory steps 3, 5, 7
    with h5py.File(data, "r") as f:
        frames = f["data/demo_0/obs/robot0_agentview_center_image"][[3, 5, 7]]
    want = load_frozen_encoder(eid).encode(frames).half().float()
    torch.testing.assert_close(item["observation.features.robot0_agentview_center"], want, rtol=0, atol=2e-3)


def test_changed_builtin_encoder_code_makes_the_cache_stale(demos, monkeypatch):
    from prism.encoders import frozen

    open_feature_cache(demos, "cnn-random", log=None)
    monkeypatch.setattr(frozen, "BUILTIN_CODE_VERSION", frozen.BUILTIN_CODE_VERSION + 1)
    with pytest.raises(StaleCacheError, match=r"encoder \(its weights or code\) changed"):
        open_feature_cache(demos, "cnn-random", log=None)


def test_cli_errors_are_one_line_messages(demos, capsys):
    from prism.cli import main

    assert main(["cache-features", "--dataset", str(demos), "--encoder", "clip"]) == 2
    assert "unknown encoder id 'clip'" in capsys.readouterr().err
    assert main(["cache-features", "--dataset", str(demos.parent / "missing.hdf5"), "--encoder", "patch16"]) == 2
    assert "missing.hdf5" in capsys.readouterr().err
    assert main(["pretrain-encoder", "--dataset", str(demos), "--out", str(demos.parent / "m"),
                 "--patch-size", "5"]) == 2
    assert "multiple of patch_size (5)" in capsys.readouterr().err
