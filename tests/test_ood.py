"""`dmgdp bench ood`: the OOD score as a detector, on a real model in its real environment."""

import json

import numpy as np
import pytest

from dmgdp_runtime.scores import auroc
from tests.helpers import run_cli


def test_auroc_by_hand():
    assert auroc(np.array([0.9, 0.8]), np.array([0.1, 0.2])) == 1.0
    assert auroc(np.array([0.1]), np.array([0.9])) == 0.0
    # (0.5 vs 0.4) win, (0.5 vs 0.5) tie, (0.3 vs 0.4) loss, (0.3 vs 0.5) loss: 1.5 of 4
    assert auroc(np.array([0.5, 0.3]), np.array([0.4, 0.5])) == pytest.approx(0.375)


def test_bench_ood_prints_the_detector_figures_json_last(hopper_model, datasets_root):
    proc = run_cli("bench", "ood", "--model", str(hopper_model), "--episodes", "2", env_root=datasets_root)
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    assert r["in_distribution_steps"] > 0 and set(r["detected"]) == {"noise", "random_policy", "shuffled"}
    # The calibrated score's distance terms catch 2-sigma observation noise and shuffled pairs even on a
    # barely trained model: a constant or inverted score would sit at 0.5 or below (measured: 1.00, 0.97).
    # Random-action states are this model's own data (it was trained on random actions): no claim there.
    assert r["auroc_noise"] >= 0.9 and r["auroc_shuffled"] >= 0.8, r
    assert r["detected"]["noise"] > r["false_alarm_rate"] and r["detected"]["shuffled"] > r["false_alarm_rate"], r
    assert "AUROC against noise" in proc.stdout
    from dmgdp_tools.ood import FAULTS

    assert len(FAULTS) >= 10 and all(f"auroc_{f}" in r and f"first_alarm_s_{f}" in r for f in FAULTS), r
    assert r["cusum_false_alarms_per_min"] >= 0 and "CUSUM alarm" in proc.stdout
