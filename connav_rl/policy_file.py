"""The policy file: a trained actor's weights with everything needed to rebuild and judge it.

A policy file (a run directory's ``policy.pt`` and ``policy_best.pt``, written by
`connav_rl.training`; the shipped ``connav_rl/data/policy_<algo>_n{N}.pt``, written by
``experiments/ship_policies.py``) is one `torch.save`d dict that
``torch.load(path, weights_only=True)`` reads: plain dicts (string keys), lists, strings,
ints, floats, booleans, None and tensors only. Its entries:

* ``format``: `FORMAT` (``"connav_policy"``) and ``version``: `VERSION` (1); a reader
  refuses any other;
* ``actor``: the state dict of the `connav_rl.models.make_actor` actor (float32
  tensors; the policy maps observations ``[*, N, D]`` to actions ``[*, N, 2]`` in m/s);
* ``n_robots``: the team size N it drives;
* ``env``: every other `connav_env.EnvConfig` field, as `dataclasses.asdict` gives it
  (tuples as lists), i.e. the task it was trained on, in `EnvConfig`'s units (m, m/s, s,
  steps);
* ``model``: `dataclasses.asdict` of the `connav_rl.models.ModelConfig` the actor was
  built with (layer sizes, initial std);
* ``run``: ``algo`` (the approach's name), ``seed``, ``frames`` and ``updates`` (team
  timesteps and updates the weights had been trained for), ``config`` (the run's resolved
  train config); None where unknown;
* ``provenance``: further facts as JSON-like values, e.g. the validation that selected a
  ``policy_best.pt`` (``best_validation``) or, for a shipped policy, the command that
  trained it and its evaluation on the test maps (``test_evaluation``).

Nothing beside the file is read to load it. A file of the earlier layout is the actor's
bare state dict (no ``format`` entry), with its run's ``config.yaml`` and
``env_config.json`` beside it; `connav_rl.policies` still loads those (`is_policy_file`
tells the two apart).

`save_policy_file` writes a file atomically (`connav_rl.runlog.save_checkpoint`),
`read_policy_file` reads and checks one, `check_policy_record` checks a loaded dict, and
`env_config` / `model_config` rebuild its configs.
"""

from __future__ import annotations

import dataclasses
import numbers
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

from connav_env.config import EnvConfig
from connav_rl.schema import ConfigError

if TYPE_CHECKING:  # torch is imported only when a file is written or read
    from torch import nn

    from connav_rl.models import ModelConfig

FORMAT = "connav_policy"
"""The ``format`` entry of a policy file."""

VERSION = 1
"""The ``version`` entry this code writes and reads; bump it on any change of the entries."""

RUN_KEYS = ("algo", "seed", "frames", "updates", "config")
"""Entries of a policy file's ``run`` dict."""

ENV_FIELDS = tuple(f.name for f in dataclasses.fields(EnvConfig) if f.name != "n_robots")
"""The `EnvConfig` fields a policy file's ``env`` entry holds (all but ``n_robots``)."""


class PolicyFileError(ConfigError):
    """A file that is not a readable policy file of this `VERSION`; the message names it.

    A `ConfigError`, so that an entry point reports it in one line.
    """


def _plain(value, where: str):
    """`value` with tuples as lists and numbers as Python's, checked to hold only what a weights-only load accepts.

    Raises:
        TypeError: something else (a numpy scalar, an object, a non-string key); the
            message names where it is.
    """
    import torch

    if value is None or type(value) in (bool, int, float, str) or isinstance(value, torch.Tensor):
        return value
    if isinstance(value, str):
        return str(value)
    if isinstance(value, numbers.Integral) and not isinstance(value, bool):  # numpy.int64, an IntEnum
        return int(value)
    if isinstance(value, numbers.Real) and not isinstance(value, bool):  # numpy.float32
        return float(value)
    if isinstance(value, Mapping):
        out = {}
        for key, item in value.items():
            if not isinstance(key, str):
                raise TypeError(f"{where}: key {key!r} is not a string")
            out[key] = _plain(item, f"{where}.{key}")
        return out
    if isinstance(value, (list, tuple)):
        return [_plain(item, f"{where}[{i}]") for i, item in enumerate(value)]
    raise TypeError(f"{where}: a {type(value).__name__} cannot go into a policy file "
                    "(plain values and tensors only)")


def policy_record(actor: nn.Module | Mapping, env_cfg: EnvConfig, model_cfg: ModelConfig | None = None,
                  run: Mapping | None = None, provenance: Mapping | None = None) -> dict:
    """The dict a policy file holds (see the module docstring).

    Args:
        actor: the `connav_rl.models.make_actor` actor, or its state dict.
        env_cfg: the `EnvConfig` it was trained with (its ``n_robots`` becomes ``n_robots``).
        model_cfg: the `ModelConfig` it was built with; None: ``ModelConfig()``, as
            `connav_rl.models.make_actor` takes it.
        run: any of `RUN_KEYS`; the others are None.
        provenance: further JSON-like facts.

    Raises:
        TypeError: `run` or `provenance` holds something other than plain values, or
            `actor` is a state dict with other values than tensors.
        ValueError: `run` has keys outside `RUN_KEYS`.
    """
    import torch

    from connav_rl.models import ModelConfig

    state = actor.state_dict() if hasattr(actor, "state_dict") else actor
    if not state or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise TypeError("actor: a module or a non-empty state dict of tensors is needed")
    run = dict(run or {})
    unknown = sorted(set(run) - set(RUN_KEYS))
    if unknown:
        raise ValueError(f"run: unknown keys {unknown} (known: {', '.join(RUN_KEYS)})")
    env = dataclasses.asdict(env_cfg)
    return {
        "format": FORMAT,
        "version": VERSION,
        "actor": {str(k): v.detach() for k, v in state.items()},
        "n_robots": int(env.pop("n_robots")),
        "env": _plain(env, "env"),
        "model": _plain(dataclasses.asdict(model_cfg or ModelConfig()), "model"),
        "run": _plain({key: run.get(key) for key in RUN_KEYS}, "run"),
        "provenance": _plain(dict(provenance or {}), "provenance"),
    }


def save_policy_file(path: str | Path, actor: nn.Module | Mapping, env_cfg: EnvConfig,
                     model_cfg: ModelConfig | None = None, run: Mapping | None = None,
                     provenance: Mapping | None = None) -> dict:
    """Write a policy file atomically (`connav_rl.runlog.save_checkpoint`).

    Args:
        path: the ``.pt`` file to write (its directory is made).
        actor: the actor, or its state dict.
        env_cfg: the `EnvConfig` it was trained with.
        model_cfg: the `ModelConfig` it was built with (None: the defaults).
        run: any of `RUN_KEYS`.
        provenance: further JSON-like facts.

    Returns:
        The dict written.

    Raises:
        TypeError, ValueError: as `policy_record` (nothing is written then).
    """
    from connav_rl import runlog

    record = policy_record(actor, env_cfg, model_cfg, run, provenance)
    runlog.save_checkpoint(path, record)
    return record


def is_policy_file(state) -> bool:
    """Whether a loaded file is a policy file (of any version) rather than a bare state dict.

    A bare state dict's keys are parameter names (``module.0...``); a training checkpoint's
    are ``loss``, ``frames``, ...; neither has ``format``.
    """
    return isinstance(state, Mapping) and "format" in state


def check_policy_record(state, source: str | Path) -> dict:
    """`state` (a loaded policy file) checked against this `VERSION`'s layout.

    Args:
        state: what ``torch.load`` gave.
        source: the file, for the messages.

    Returns:
        `state`.

    Raises:
        PolicyFileError: another ``format`` or ``version``, or an entry missing or of the
            wrong type; the message names `source` and the entry.
    """
    import torch

    if not isinstance(state, Mapping):
        raise PolicyFileError(f"{source} holds a {type(state).__name__}, not a policy file")
    if state.get("format") != FORMAT:
        raise PolicyFileError(f"{source} is not a connav policy file (format {state.get('format')!r}, "
                              f"expected {FORMAT!r})")
    version = state.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or version != VERSION:
        newer = isinstance(version, int) and not isinstance(version, bool) and version > VERSION
        hint = "written by a newer connav_rl: upgrade it" if newer else "re-save it with this connav_rl"
        raise PolicyFileError(f"{source} is a {FORMAT} file of version {version!r}; this connav_rl "
                              f"reads version {VERSION} ({hint})")
    types = {"actor": Mapping, "n_robots": int, "env": Mapping, "model": Mapping, "run": Mapping,
             "provenance": Mapping}
    for key, kind in types.items():
        if not isinstance(state.get(key), kind) or isinstance(state.get(key), bool):
            raise PolicyFileError(f"{source}: the {FORMAT} entry {key!r} is missing or not a "
                                  f"{kind.__name__.lower()}")
    actor = state["actor"]
    if not actor or not all(isinstance(v, torch.Tensor) for v in actor.values()):
        raise PolicyFileError(f"{source}: the {FORMAT} entry 'actor' is not a state dict of tensors")
    if state["n_robots"] < 1:
        raise PolicyFileError(f"{source}: n_robots must be >= 1, got {state['n_robots']}")
    return dict(state)


def read_policy_file(path: str | Path) -> dict:
    """Read a policy file (``torch.load(weights_only=True)``) and check it (`check_policy_record`).

    Returns:
        The file's dict (see the module docstring).

    Raises:
        PolicyFileError: the file is no policy file of this version.
        connav_rl.runlog.CheckpointError: the file is missing or unreadable.
    """
    from connav_rl import runlog

    return check_policy_record(runlog.load_checkpoint(path), path)


def env_kwargs(record: Mapping) -> dict:
    """The `EnvConfig` fields of a policy file's ``env`` entry.

    A field this `EnvConfig` lacks (a file written by a newer connav_env) is dropped with a
    `UserWarning` that names it, since the policy then runs in this version's task.
    """
    unknown = sorted(set(record["env"]) - set(ENV_FIELDS))
    if unknown:
        warnings.warn(f"policy file: env fields unknown to this connav_env are ignored: {', '.join(unknown)} "
                      "(written by a newer connav_env?)", UserWarning, stacklevel=2)
    return {k: v for k, v in record["env"].items() if k in ENV_FIELDS}


def env_config(record: Mapping) -> EnvConfig:
    """The `EnvConfig` a policy file records (``n_robots`` and ``env``).

    Raises:
        TypeError, ValueError: the recorded values are rejected by `EnvConfig`.
    """
    return EnvConfig(n_robots=record["n_robots"], **env_kwargs(record))


def model_config(record: Mapping) -> ModelConfig:
    """The `ModelConfig` a policy file records.

    Raises:
        TypeError, ValueError: an unknown field or a value `ModelConfig` rejects.
    """
    from connav_rl.models import ModelConfig

    return ModelConfig(**record["model"])
