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


def test_cli_certify_writes_the_contract_fields(tmp_path):
    from remembench.cli import main

    out = tmp_path / "cert.json"
    rc = main(["certify", "CookMeat", "--episodes", "2", "--probe-episodes", "3", "--json", str(out)])
    cert = json.loads(out.read_text())
    for field in ("task", "episodes", "expert_success", "memoryless_success", "chance", "decision_obs_informative"):
        assert field in cert
    assert cert["task"] == "CookMeat" and cert["episodes"] == 2 and cert["expert_success"] == 1.0
    assert abs(cert["chance"] - 1 / 3) < 1e-9
    assert rc in (0, 1)


def test_cli_unknown_task_is_a_clear_error(capsys):
    from remembench.cli import main

    assert main(["certify", "NoSuchTask", "--episodes", "1"]) == 2
    assert "available tasks" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.parametrize("task", LITE_TASKS)
def test_lite_certificate_passes(task):
    cert = certify(task, "lite", episodes=40)
    assert cert["expert_success"] >= 0.95, cert
    assert abs(cert["memoryless_success"] - cert["chance"]) <= 0.1 + 0.1, cert  # 40 episodes: allow sampling noise
    assert not cert["decision_obs_informative"], cert["decision_probe"]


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
