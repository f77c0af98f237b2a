"""Golden outputs: one update step of each main variant and the exported graph, on fixed weights,
data and noise. A silent change of the maths (a coefficient, a term's weight, the sampler) fails
here even when every property test still holds. After an intended change, regenerate with
DMGDP_UPDATE_GOLDEN=1 pytest tests/test_golden.py and say why in the commit."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from dmgdp_core.agent import Agent
from dmgdp_core.bench import synthetic_transitions
from dmgdp_core.config import TrainConfig
from dmgdp_core.data import Normalizer
from dmgdp_core.replay import ReplayBuffer
from dmgdp_runtime import contract as C

GOLDEN = Path(__file__).parent / "golden" / "update_and_export.json"
UPDATE = os.environ.get("DMGDP_UPDATE_GOLDEN") == "1"
TOLERANCE = 1e-4  # float32 kernels differ by CPU at the 1e-6 level; a maths change moves these by far more


def _agent(algo: str) -> tuple[Agent, ReplayBuffer]:
    torch.manual_seed(0)
    # The terms pinned to the paper's literal form (the defaults before tuning), so that a change
    # of the defaults does not move these figures: they guard the maths, not the choice of settings.
    config = TrainConfig(algo=algo, hidden_dim=32, disc_hidden=(32, 24), batch_size=32, steps=10, ema_start=1,
                         policy_delay=2, lr_decay=True, disc_lr=3e-5, gp_weight=10.0, score_weight=1.0,
                         confidence="sample", confidence_min=0.0, confidence_max=10.0)
    t = synthetic_transitions(5, 2, size=500, episode_len=50)
    return Agent(config, 5, 2), ReplayBuffer(t, Normalizer.fit(t.observations))


def _update_figures(algo: str) -> dict:
    agent, buffer = _agent(algo)
    gen = torch.Generator().manual_seed(0)
    torch.manual_seed(1)
    metrics = {}
    for _ in range(2):  # step 0 updates the actor (policy delay 2), step 1 only the critic
        metrics.update({k: float(v.detach()) for k, v in agent.update(buffer.sample(32, gen)).items()})
    metrics["actor_param_sum"] = float(sum(p.detach().double().sum() for p in agent.actor.parameters()))
    metrics["critic_param_sum"] = float(sum(p.detach().double().sum() for p in agent.critic.parameters()))
    return metrics


def _export_figures(tmp_path) -> dict:
    import onnxruntime as ort

    import onnx

    from export.onnx_export import OPSET, build_graph

    agent, _ = _agent("dmgdp")
    agent.eval()
    graph = build_graph(agent, Normalizer(np.zeros(5, np.float32), np.ones(5, np.float32)), [-1.0] * 2, [1.0] * 2, 3)
    model = onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", OPSET)])
    model.ir_version = 8
    rng = np.random.default_rng(0)
    feeds = {C.OBSERVATION: rng.standard_normal((4, 5), dtype=np.float32),
             C.NOISE: rng.standard_normal((4, 3, 6, 2), dtype=np.float32),
             C.PREV_OBSERVATION: rng.standard_normal((4, 5), dtype=np.float32),
             C.PREV_ACTION: rng.uniform(-1, 1, (4, 2)).astype(np.float32)}
    action, q, ood = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, feeds)
    return {"action": action.tolist(), "q_value": q.tolist(), "ood_score": ood.tolist()}


def test_golden_update_steps_and_exported_graph(tmp_path):
    got = {algo: _update_figures(algo) for algo in ("dmgdp", "dql")}
    got["export"] = _export_figures(tmp_path)
    if UPDATE:
        GOLDEN.write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
        pytest.skip("golden outputs written")
    want = json.loads(GOLDEN.read_text())
    for algo in ("dmgdp", "dql"):
        assert set(got[algo]) == set(want[algo]), algo
        for key, value in want[algo].items():
            assert got[algo][key] == pytest.approx(value, rel=TOLERANCE, abs=TOLERANCE), f"{algo} {key}"
    for key, value in want["export"].items():
        np.testing.assert_allclose(got["export"][key], value, rtol=TOLERANCE, atol=TOLERANCE, err_msg=key)
