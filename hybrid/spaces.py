"""Checks at the env boundary: the action box planners sample and clip in, and observations."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from hybrid.errors import ConfigError, InputError, ObservationError, ObservationTypeError

_FLOAT32_MAX = float(np.finfo(np.float32).max)


def box_bounds(action_space: gym.Space, size: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(low (A,), high (A,))`` float64 of a 1-D Box with finite bounds, ``low <= high``, and
    ``A == size`` when ``size`` (the model's action size) is given.

    Raises :class:`~hybrid.errors.ConfigError` for any other space: planners need a bounded box
    to sample in and to hand to the QP's box constraints.
    """
    if not isinstance(action_space, gym.spaces.Box):
        raise ConfigError(f"the action space must be a gymnasium Box, got {type(action_space).__name__}")
    if len(action_space.shape) != 1:
        raise ConfigError(f"the action space must be 1-D, got shape {action_space.shape}")
    low = np.asarray(action_space.low, dtype=np.float64)
    high = np.asarray(action_space.high, dtype=np.float64)
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        raise ConfigError(
            f"the action bounds must be finite (low={low}, high={high}); wrap the env in "
            "gymnasium.wrappers.ClipAction or RescaleAction with finite bounds"
        )
    if (low > high).any():
        raise ConfigError(f"the action bounds have low > high: low={low}, high={high}")
    if size is not None and low.shape != (size,):
        raise ConfigError(f"the action space has shape {low.shape}, the model acts in ({size},)")
    return low, high


def observation_array(obs: object, size: int) -> np.ndarray:
    """``obs`` as a finite float64 ``(size,)`` array, or a documented error.

    Accepts numpy arrays of any real dtype, lists and torch tensors (bfloat16 and float16
    ones too, read as float32). Raises
    :class:`~hybrid.errors.InputError` for a gymnasium ``(obs, info)`` tuple,
    :class:`~hybrid.errors.ObservationTypeError` for object, string or complex data,
    :class:`~hybrid.errors.ObservationError` for a wrong shape (never broadcast), NaN/inf, or a
    value beyond float32's range (the models compute in float32), naming the index.
    """
    return _checked(obs, (size,))


def observation_batch(obs: object, size: int) -> np.ndarray:
    """``obs`` as a finite float64 ``(N, size)`` array, ``N >= 1``: :func:`observation_array`'s
    checks, the errors naming the row and column (``observation[3, 1] = nan``)."""
    return _checked(obs, None, size)


def _checked(obs: object, shape: tuple[int] | None, size: int | None = None) -> np.ndarray:
    if isinstance(obs, tuple) and len(obs) == 2 and isinstance(obs[1], dict):
        raise InputError("got an (obs, info) tuple: pass the observation alone, e.g. obs, info = env.reset()")
    if isinstance(obs, np.ma.MaskedArray):
        raise ObservationTypeError(
            "the observation is a masked array: hybrid would read its masked entries as numbers; "
            "pass obs.filled(value) or the unmasked data"
        )
    if hasattr(obs, "detach") and hasattr(obs, "cpu"):  # a torch tensor
        if getattr(getattr(obs, "device", None), "type", None) == "meta":
            raise ObservationTypeError("the observation is a tensor on the 'meta' device: it holds no values")
        tensor = obs.detach().cpu()
        if tensor.is_floating_point() and tensor.element_size() < 4:  # bfloat16, float16: no numpy dtype
            tensor = tensor.float()
        obs = tensor.numpy()
    try:
        array = np.asarray(obs)
    except (ValueError, TypeError) as error:
        raise ObservationTypeError(f"the observation cannot be read as an array: {error}") from error
    if array.dtype == object or array.dtype.kind in "USVcMm":
        raise ObservationTypeError(f"the observation must hold real numbers, got dtype {array.dtype}")
    if shape is not None and array.shape != shape:
        raise ObservationError(f"expected an observation of shape {shape}, got shape {array.shape}")
    if shape is None and array.ndim == 2 and array.shape[0] == 0:
        raise ObservationError(f"the batch is empty (shape {array.shape}): pass at least one observation")
    if shape is None and (array.ndim != 2 or array.shape[1] != size):
        raise ObservationError(
            f"expected a batch of observations of shape (N, {size}), got shape {array.shape}"
        )
    array = array.astype(np.float64)
    bad = ~np.isfinite(array)
    if bad.any():
        index = _first(bad)
        raise ObservationError(f"observation[{_name(index)}] = {array[index]} is not finite")
    beyond = np.abs(array) > _FLOAT32_MAX
    if beyond.any():
        index = _first(beyond)
        raise ObservationError(
            f"observation[{_name(index)}] = {array[index]:g} is beyond float32's range (|x| <= 3.4e38), "
            "in which the models compute"
        )
    return array


def _first(mask: np.ndarray) -> tuple[int, ...]:
    """The index of the first ``True`` of ``mask``."""
    return tuple(int(i) for i in np.argwhere(mask)[0])


def _name(index: tuple[int, ...]) -> str:
    return ", ".join(map(str, index))
