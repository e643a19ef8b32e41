"""A gymnasium MuJoCo env's own physics as a :class:`~hybrid.core.DynamicsModel`: the exact model
a learned or adapted one is compared with, for envs whose observation is the full state
``(qpos, qvel)`` (InvertedPendulum-v5), with a constant force on a body switched on when the
changed world's is (:class:`~hybrid.envs.perturb.ExternalForce`), or bodies made heavier as the
changed world's are (:class:`~hybrid.envs.perturb.MassScale`).

Every predicted row is stepped ``frame_skip`` times by ``mujoco.rollout`` from that row's state,
with its action as the control: the env's own ``step`` without its bookkeeping. MuJoCo's
constraint warm start is not part of the observation, so a row starts with none; where no
constraint is active (the cart away from its rail) the step is the env's to rounding.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from hybrid.core import Prediction
from hybrid.envs.exact_model import ExactModel
from hybrid.envs.perturb import _body_ids
from hybrid.errors import ConfigError, InputError


class MujocoEquations(ExactModel):
    """The exact one-step model of the MuJoCo env ``env`` (one member, zero predicted std, no
    learned reward); set :attr:`force` (N, ``(3,)``) to push ``body`` at its centre of mass, as
    ``ExternalForce`` pushes the env's, and call :meth:`scale_masses` to make bodies heavier, as
    ``MassScale`` makes the env's.

    Args:
        env: a gymnasium MuJoCo env whose observation is ``concatenate([qpos, qvel])``; its
            ``MjModel`` is copied (the env is not stepped).
        body: the body :attr:`force` pushes, by name; ``None``: no force input.

    Raises:
        ConfigError: ``env`` is not such an env, or it has no body ``body`` (the error lists its bodies).
    """

    def __init__(self, env: gym.Env, body: str | None = None) -> None:
        import mujoco  # the [mujoco] extra, as the env itself needs it
        from mujoco import rollout

        raw: Any = env.unwrapped
        model = getattr(raw, "model", None)
        if not isinstance(model, mujoco.MjModel):
            raise ConfigError(f"MujocoEquations needs a MuJoCo env, got {type(raw).__name__}")
        size = int(np.prod(env.observation_space.shape or (0,)))
        if size != model.nq + model.nv or model.na != 0:
            raise ConfigError(
                f"MujocoEquations needs an observation of the full state (qpos, qvel: {model.nq + model.nv} "
                f"values) and no actuator state; {type(raw).__name__} observes {size} values"
            )
        self._rollout = rollout
        self._model = model.__copy__()
        self._data = mujoco.MjData(self._model)
        self.frame_skip = int(raw.frame_skip)
        self.observation_size, self.action_size = size, int(model.nu)
        self._state_spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self._control_spec = mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_XFRC_APPLIED
        self._qpos_at = mujoco.mj_stateSize(self._model, mujoco.mjtState.mjSTATE_TIME)
        self._state_size = mujoco.mj_stateSize(self._model, self._state_spec)
        self._body = None if body is None else int(_body_ids(env, [body])[0])
        self.force = np.zeros(3)
        """The force on ``body`` in N, world frame (zero: the nominal world)."""
        self._nominal_masses = (self._model.body_mass.copy(), self._model.body_inertia.copy())

    def scale_masses(self, bodies: np.ndarray, scale: float) -> None:
        """Make the bodies with ids ``bodies`` ``scale`` times as heavy as in the env's model
        (mass and rotational inertia, a uniformly denser body, as
        :class:`~hybrid.envs.perturb.MassScale` scales the env's); ``scale = 1`` restores them."""
        import mujoco

        if not (math.isfinite(scale) and scale > 0):
            raise ConfigError(f"scale must be finite and > 0, got {scale}")
        mass, inertia = self._nominal_masses
        self._model.body_mass[:] = mass
        self._model.body_inertia[:] = inertia
        self._model.body_mass[bodies] *= scale
        self._model.body_inertia[bodies] *= scale
        mujoco.mj_setConst(self._model, mujoco.MjData(self._model))  # a scratch: it sets qpos to qpos0

    def predict(self, obs: Tensor, action: Tensor) -> Prediction:
        """``obs (B, S)`` or ``(1, B, S)``, ``action (B, A)`` or ``(1, B, A)`` -> the next
        observation as the mean ``(1, B, S)``, zero std."""
        S, A = self.observation_size, self.action_size
        shapes_fit = obs.shape[-1:] == (S,) and action.shape[-1:] == (A,) and obs.ndim in (2, 3)
        if not shapes_fit or obs.shape[:-1] != action.shape[:-1] or (obs.ndim == 3 and obs.shape[0] != 1):
            raise InputError(
                f"expected obs (B, {S}) or (1, B, {S}) and action alike (B, {A}), "
                f"got {tuple(obs.shape)} and {tuple(action.shape)}"
            )
        states = obs.detach().reshape(-1, S).to("cpu", torch.float64).numpy()
        controls = action.detach().reshape(-1, A).to("cpu", torch.float64).numpy()
        rows = states.shape[0]
        initial = np.zeros((rows, self._state_size))
        initial[:, self._qpos_at : self._qpos_at + S] = states
        forces = np.zeros((rows, self._model.nbody, 6))
        if self._body is not None:
            forces[:, self._body, :3] = self.force
        control = np.concatenate([controls, forces.reshape(rows, -1)], axis=1)[:, None, :]
        trajectory, _ = self._rollout.rollout(
            self._model,
            self._data,
            initial,
            control,
            control_spec=self._control_spec,
            nstep=self.frame_skip,
        )
        last = trajectory[:, -1, self._qpos_at : self._qpos_at + S]
        mean = torch.as_tensor(last, dtype=self.dtype).unsqueeze(0)
        return Prediction(mean, torch.zeros_like(mean), None)
