"""Memory certificates: the probe's classifier, the CLI, and (slow) the certificate of every lite task."""

from __future__ import annotations

import json

import numpy as np
import pytest

from _remembench_helpers import LITE_TASKS
from remembench.certify import certify, loo_1nn_balanced_accuracy


def test_probe_classifier_detects_information_and_its_absence():
    rng = np.random.default_rng(0)
    y = np.repeat([0, 1], 20)
    informative = rng.normal(0, 1, (40, 8)) + y[:, None] * 3.0
    assert loo_1nn_balanced_accuracy(informative, y, rng) > 0.9
    identical = np.zeros((40, 8))
    acc = loo_1nn_balanced_accuracy(identical, y, rng)
    assert 0.2 < acc < 0.8  # ties broken at random: chance, not a systematic class


def test_cli_certify_writes_the_contract_fields_and_resumes(tmp_path, monkeypatch):
    from remembench.cli import main

    out = tmp_path / "cert.json"
    rc = main(["certify", "CookMeat", "--episodes", "2", "--probe-episodes", "3", "--json", str(out)])
    cert = json.loads(out.read_text())
    for field in ("task", "episodes", "expert_success", "memoryless_success", "chance", "decision_obs_informative"):
        assert field in cert
    assert cert["task"] == "CookMeat" and cert["episodes"] == 2 and cert["expert_success"] == 1.0
    assert abs(cert["chance"] - 1 / 3) < 1e-9
    assert rc in (0, 1)

    # --resume keeps a certificate made with the same settings and redoes one made with others
    import remembench.certify as certify_module

    def must_not_run(*args, **kwargs):
        raise AssertionError("certify ran again although a matching certificate was in the file")

    monkeypatch.setattr(certify_module, "certify", must_not_run)
    assert main(["certify", "CookMeat", "--episodes", "2", "--probe-episodes", "3", "--json", str(out), "--resume"]) == rc
    assert json.loads(out.read_text()) == cert
    with pytest.raises(AssertionError, match="certify ran again"):
        main(["certify", "CookMeat", "--episodes", "3", "--probe-episodes", "3", "--json", str(out), "--resume"])


def test_cli_unknown_task_is_a_clear_error(capsys):
    from remembench.cli import main

    assert main(["certify", "NoSuchTask", "--episodes", "1"]) == 2
    assert "available tasks" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.parametrize("task", LITE_TASKS)
def test_lite_certificate_passes(task):
    cert = certify(task, "lite", episodes=40)
    assert cert["expert_success"] >= 0.95, cert
    assert abs(cert["memoryless_success"] - cert["chance"]) <= cert["memoryless_tolerance"], cert
    assert not cert["decision_obs_informative"], cert["decision_probe"]
    assert cert["passed"]


def test_memoryless_tolerance_is_a_tenth_or_two_standard_errors():
    from remembench.certify import memoryless_tolerance

    assert memoryless_tolerance(0.5, 400) == pytest.approx(0.1)  # 2 SE = 0.05: the 0.1 of the target
    assert memoryless_tolerance(0.5, 20) == pytest.approx(2 * np.sqrt(0.25 / 20))  # 0.22: 20 episodes cannot resolve 0.1
    assert memoryless_tolerance(1 / 3, 50) > memoryless_tolerance(1 / 3, 200) >= 0.1


def test_probe_handles_thousands_of_samples_without_an_n_by_n_by_d_array():
    """Full variants' long waits give thousands of decision samples: distances must stay (N, N)."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2000, 2000)).astype(np.float32)  # an (N, N, D) float32 difference array: 32 GB
    y = np.arange(2000) % 2
    acc = loo_1nn_balanced_accuracy(x, y, rng)
    assert 0.4 < acc < 0.6  # noise: chance
    small, labels = x[:40, :5], y[:40]
    direct = ((small[:, None, :].astype(np.float64) - small[None]) ** 2).sum(-1)
    np.fill_diagonal(direct, np.inf)
    expected = np.mean([np.mean(labels[direct.argmin(1)][labels == c] == c) for c in (0, 1)])
    assert loo_1nn_balanced_accuracy(small, labels, rng) == expected


def test_probe_ignores_neighbours_from_the_same_episode():
    """A slow drift inside each episode with time-bucketed classes: a same-episode neighbour shares the
    bucket, so plain leave-one-out reads the class; across episodes the drift says nothing."""
    rng = np.random.default_rng(0)
    episodes, steps = 12, 30
    x, y, groups = [], [], []
    for e in range(episodes):
        start = rng.normal(0, 1.0, 4)  # each episode's own posture, far larger than the drift
        for t in range(steps):
            x.append(start + 0.01 * t)
            y.append(int(t >= steps // 2))  # class: early or late in the wait
            groups.append(e)
    x, y, groups = np.array(x), np.array(y), np.array(groups)
    assert loo_1nn_balanced_accuracy(x, y, rng) > 0.9  # the artefact
    assert loo_1nn_balanced_accuracy(x, y, rng, groups=groups) < 0.75


def test_grouped_probe_still_detects_a_class_that_shows_across_episodes():
    rng = np.random.default_rng(1)
    y = np.repeat([0, 1], 30)
    groups = np.arange(60) // 3
    x = rng.normal(0, 1, (60, 8)) + y[:, None] * 3.0
    assert loo_1nn_balanced_accuracy(x, y, rng, groups=groups) > 0.9
    with pytest.raises(ValueError, match="one id per sample"):
        loo_1nn_balanced_accuracy(x, y, rng, groups=groups[:10])
