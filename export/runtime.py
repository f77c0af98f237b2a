"""The torch-free policy runtime: numpy and onnxruntime only.

    policy = PolicyRuntime("policy.onnx", obs_dim=17, act_dim=6, seed=0)
    out = policy.act(observation)        # out.action, out.q_value, out.ood_score

The runtime checks the model's metadata against what the caller expects, owns the noise generator,
and validates every observation (shape, dtype, finite values) before it reaches the graph.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort

from . import contract as C


class ModelError(ValueError):
    """A model file that is missing, corrupt, from another contract version, or not what the caller expects."""


class ObservationError(ValueError):
    """An observation (or previous action) of the wrong shape or with NaN / Inf values."""


@dataclass
class PolicyOutput:
    action: np.ndarray  # [act_dim] (or [B, act_dim] for batched input), environment units
    q_value: np.ndarray | float
    ood_score: np.ndarray | float  # D in (0, 1); below `ood_threshold` is rarer than 1 % of training pairs


class PolicyRuntime:
    def __init__(self, path: str | Path, *, obs_dim: int | None = None, act_dim: int | None = None,
                 action_low=None, action_high=None, seed: int | None = None, threads: int = 1):
        self.path = Path(path)
        if not self.path.is_file():
            raise ModelError(f"model {self.path} does not exist")
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        try:
            self.session = ort.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own types for truncated or foreign files
            raise ModelError(f"model {self.path} could not be loaded by onnxruntime: {exc}") from None
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)
        self._check_contract()
        self._check_expected(obs_dim, act_dim, action_low, action_high)
        self.rng = np.random.default_rng(seed)
        self._prev: tuple[np.ndarray, np.ndarray] | None = None

    # ------------------------------------------------------------------ metadata
    def _check_contract(self) -> None:
        missing = [k for k in C.REQUIRED_META if k not in self.metadata]
        if missing:
            raise ModelError(f"model {self.path} is not a DMGDP policy: metadata lacks {missing}")
        version = self.metadata[C.META_CONTRACT_VERSION]
        if version != C.CONTRACT_VERSION:
            raise ModelError(f"model {self.path} has contract version {version!r}, this runtime serves "
                             f"{C.CONTRACT_VERSION!r}")
        inputs = [i.name for i in self.session.get_inputs()]
        outputs = [o.name for o in self.session.get_outputs()]
        if inputs != list(C.INPUTS) or outputs != list(C.OUTPUTS):
            raise ModelError(f"model {self.path} has inputs {inputs} and outputs {outputs}, expected "
                             f"{list(C.INPUTS)} and {list(C.OUTPUTS)}")
        self.obs_dim = int(self.metadata[C.META_OBS_DIM])
        self.act_dim = int(self.metadata[C.META_ACT_DIM])
        self.n_timesteps = int(self.metadata[C.META_N_TIMESTEPS])
        self.candidates = int(self.metadata[C.META_CANDIDATES])
        self.action_low = np.asarray(json.loads(self.metadata[C.META_ACTION_LOW]), np.float32)
        self.action_high = np.asarray(json.loads(self.metadata[C.META_ACTION_HIGH]), np.float32)
        threshold = self.metadata.get(C.META_OOD_THRESHOLD)
        self.ood_threshold = float(threshold) if threshold else None
        self.env_id = self.metadata.get(C.META_ENV_ID) or None
        steps = self.metadata.get(C.META_MAX_EPISODE_STEPS)
        self.max_episode_steps = int(steps) if steps else None
        ref = json.loads(self.metadata.get(C.META_REF_SCORES) or "null")
        self.ref_scores = tuple(ref) if ref else None

    def _check_expected(self, obs_dim, act_dim, action_low, action_high) -> None:
        for name, want, have in (("obs_dim", obs_dim, self.obs_dim), ("act_dim", act_dim, self.act_dim)):
            if want is not None and want != have:
                raise ModelError(f"model {self.path} has {name} = {have}, expected {want}")
        for name, want, have in (("action_low", action_low, self.action_low),
                                 ("action_high", action_high, self.action_high)):
            if want is not None and not np.allclose(np.asarray(want, np.float32), have):
                raise ModelError(f"model {self.path} has {name} = {have.tolist()}, expected {list(want)}")

    @property
    def provenance(self) -> dict[str, str]:
        keys = (C.META_ALGO, C.META_DATASET_ID, C.META_ENV_ID, C.META_TRAINING_STEPS, C.META_EVAL_SCORE,
                C.META_CHECKPOINT_SHA256)
        return {k.split(".", 1)[1]: self.metadata.get(k, "") for k in keys}

    # ------------------------------------------------------------------ acting
    def _as_batch(self, name: str, value, dim: int) -> np.ndarray:
        try:
            arr = np.asarray(value, dtype=np.float32)
        except (TypeError, ValueError):
            raise ObservationError(f"{name} must be numeric, got {type(value).__name__}") from None
        batch = arr.reshape(1, -1) if arr.ndim == 1 else arr
        if batch.ndim != 2 or batch.shape[1] != dim or batch.shape[0] == 0:
            raise ObservationError(f"{name} must have shape [{dim}] or [batch, {dim}], got {list(arr.shape)}")
        if not np.isfinite(batch).all():
            raise ObservationError(f"{name} holds NaN or Inf values")
        return batch

    def validate_observation(self, observation) -> np.ndarray:
        """The observation as float32 [obs_dim] or [B, obs_dim]; ObservationError when it cannot be served."""
        batch = self._as_batch("observation", observation, self.obs_dim)
        return batch[0] if np.ndim(observation) == 1 else batch

    def compatible_with(self, other: "PolicyRuntime") -> str | None:
        """Why `other` cannot replace this model on the same robot (None when it can)."""
        if (other.obs_dim, other.act_dim) != (self.obs_dim, self.act_dim):
            return (f"obs/act dims {other.obs_dim}/{other.act_dim} differ from the serving model's "
                    f"{self.obs_dim}/{self.act_dim}")
        if not (np.allclose(other.action_low, self.action_low) and np.allclose(other.action_high, self.action_high)):
            return (f"action bounds {other.action_low.tolist()}..{other.action_high.tolist()} differ from the "
                    f"serving model's {self.action_low.tolist()}..{self.action_high.tolist()}")
        return None

    def reset(self) -> None:
        """Forget the previous observation and action (a new episode, or a stream that went stale)."""
        self._prev = None

    def act(self, observation, prev_observation=None, prev_action=None) -> PolicyOutput:
        """One action per observation. Without prev_*, the previous call's observation and action are used
        (the stream of a single robot); on the first call, the observation itself and the mid-range action."""
        obs = self._as_batch("observation", observation, self.obs_dim)
        if prev_observation is None and self._prev is not None and self._prev[0].shape == obs.shape:
            prev_obs, prev_act = self._prev
        else:
            prev_obs = obs if prev_observation is None else self._as_batch("prev_observation", prev_observation,
                                                                           self.obs_dim)
            mid = np.tile((self.action_low + self.action_high) / 2, (len(obs), 1)).astype(np.float32)
            prev_act = mid if prev_action is None else self._as_batch("prev_action", prev_action, self.act_dim)
        noise = self.rng.standard_normal((len(obs), self.candidates, self.n_timesteps + 1, self.act_dim),
                                         dtype=np.float32)
        action, q, ood = self.session.run(None, {C.OBSERVATION: obs, C.NOISE: noise,
                                                 C.PREV_OBSERVATION: prev_obs, C.PREV_ACTION: prev_act})
        self._prev = (obs, action)
        if np.ndim(observation) == 1:
            return PolicyOutput(action[0], float(q[0]), float(ood[0]))
        return PolicyOutput(action, q, ood)
