"""Resuming a training run: the checkpoint's checks, the resumed config and the rows it keeps.

``python -m connav_rl.train resume=<run dir or checkpoint.pt>`` (`connav_rl.training.run`)
continues from the last checkpoint, by default in the checkpoint's own run directory
(``hydra.run.dir=`` picks another; the rows up to the checkpoint are then copied there),
with the run's options taken from the checkpoint. Only the `RESUME_MAY_CHANGE` options may
be given anew; any other option given on the command line must keep the run's value, or
the resume is refused (`resumed_config`). The metrics and validation rows (and the CSV
logger's rows) of updates after the checkpoint are dropped and those updates done again,
so none is lost or repeated; a row that a kill cut short is dropped with them (rows are
appended in one write each, `connav_rl.runlog.append_row`). A checkpoint that cannot be
read (empty, cut short, garbage, a pickle of other objects: none of it is run) is refused
in one line naming the file, before any file of the run changes (`load_resume`).
"""

from __future__ import annotations

import math
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from connav_rl import cli, schema

RESUME_MAY_CHANGE = ("total_frames", "checkpoint_every", "progress", "threads", "collect_ahead", "logger",
                     "validation.every", "resume")
"""Options a resumed run may set anew (with their sub-options); any other keeps the checkpoint's
value: it shapes the networks, the task, the data or the validation maps."""

VALIDATION_FILE = "validation.jsonl"
"""The run directory's validation rows (one per validation; `connav_rl.training.run` appends them,
a resume keeps those its checkpoint covers)."""


FORMER_DEFAULTS = {"algo.bc_pretrain.rounds": 0, "algo.bc_pretrain.epochs": 4, "algo.bc_pretrain.teacher": "expert"}
"""Options whose default changed after they were added (the defaults of 2026-12-24,
``docs/DECISIONS.md``, section 21): a config written before the option existed ran with
this value, not today's default."""


def _added(default, path: str):
    """The value of an option (or section) at ``path`` that a config written before it ran with."""
    if isinstance(default, dict):
        return {k: _added(v, f"{path}.{k}") for k, v in default.items()}
    return FORMER_DEFAULTS.get(path, default)


def _with_added_defaults(saved, default, path: str = ""):
    """``saved`` with the schema options added after it was written set to what it ran with."""
    if not isinstance(saved, dict) or not isinstance(default, dict):
        return saved
    prefix = f"{path}." if path else ""
    return {**{k: _added(v, prefix + k) for k, v in default.items() if k not in saved},
            **{k: _with_added_defaults(v, default.get(k), prefix + k) for k, v in saved.items()}}


def recorded_config(saved: dict) -> dict:
    """A run's resolved config as written, with the options added since set to what it ran with.

    Args:
        saved: the resolved config of a run (its checkpoint's or its ``config.yaml``).

    Returns:
        The config over every option of today's `schema.TrainConfig` (the options added after
        it was written at their default then: today's default, or `FORMER_DEFAULTS`).
    """
    defaults = OmegaConf.to_container(OmegaConf.structured(schema.TrainConfig), resolve=True)
    return _with_added_defaults(saved, defaults)


_MISSING = "<unset>"


def _get(tree, path: str):
    """The value at a dotted `path` of nested dicts, or `_MISSING`."""
    for key in path.split("."):
        if not isinstance(tree, dict) or key not in tree:
            return _MISSING
        tree = tree[key]
    return tree


def _may_change(path: str) -> bool:
    return any(path == m or path.startswith(m + ".") for m in RESUME_MAY_CHANGE)


def cli_overrides() -> list[str] | None:
    """The option keys set on the command line of the running Hydra job (None outside a job).

    ``algo=cpo`` gives ``algo`` (a group), ``+env.goal_radius=1.2`` gives ``env.goal_radius``.
    """
    try:
        from hydra.core.hydra_config import HydraConfig

        task = list(HydraConfig.get().overrides.task)
    except ValueError:  # not inside a Hydra job
        return None
    return [item.split("=", 1)[0].lstrip("+~").split("@", 1)[0] for item in task]


def resumed_config(cfg: DictConfig, saved: dict, given: list[str] | None) -> DictConfig:
    """The config a resumed run trains with: the checkpoint's, with the allowed options of `cfg`.

    Args:
        cfg: the config of this invocation (defaults and command-line options).
        saved: the resolved config stored in the checkpoint.
        given: the option keys set on the command line (`cli_overrides`); None (a call
            outside Hydra) counts every option of `cfg` as given.

    Returns:
        `saved` (options added since it was written at what it ran with, `recorded_config`)
        with the `RESUME_MAY_CHANGE` options that were given taken from `cfg`.

    Raises:
        ConfigError: a given option other than `RESUME_MAY_CHANGE` differs from the
            checkpoint's value, or the checkpoint holds an option this version does not know.
    """
    now = OmegaConf.to_container(cfg, resolve=True)
    defaults = OmegaConf.to_container(OmegaConf.structured(schema.TrainConfig), resolve=True)
    if not isinstance(saved, dict):
        raise schema.ConfigError("resume: the checkpoint holds no run config")
    unknown = sorted(set(saved) - set(defaults))
    if unknown:
        raise schema.ConfigError(f"resume: the checkpoint's run has option(s) {unknown} that this version "
                                 f"does not know; resume it with the version that trained it")
    then = recorded_config(saved)
    keep = ", ".join(m for m in RESUME_MAY_CHANGE if m != "resume")
    if given is None:  # every option counts as given: compare whole sections
        checks = [k for k in defaults if not _may_change(k) and k != "validation"]
        checks += ["validation.n_maps", "validation.map_seed"]
    else:
        checks = [k for k in given if not _may_change(k)]
    for key in checks:
        old, new = _get(then, key), _get(now, key)
        if old != new:
            if given is None and key.startswith("validation."):  # its best score is only comparable on its maps
                maps_then = {k: v for k, v in then["validation"].items() if k != "every"}
                maps_now = {k: v for k, v in now["validation"].items() if k != "every"}
                raise schema.ConfigError(f"resume: the checkpoint was trained with validation={maps_then}, "
                                         f"this run has validation={maps_now}; its best validation was on "
                                         f"other maps")
            raise schema.ConfigError(f"resume: the checkpoint was trained with {key}={old}, this run has "
                                     f"{key}={new}; leave {key} out (only {keep} may change on resume)")

    def take(path: str, new, old):
        if given is None or any(path == k or path.startswith(k + ".") for k in given):
            return new
        if isinstance(new, dict) and isinstance(old, dict) and any(k.startswith(path + ".") for k in given):
            return {k: take(f"{path}.{k}", new.get(k, _MISSING), old.get(k, _MISSING)) for k in {**old, **new}}
        return old

    merged = dict(then)
    for key in RESUME_MAY_CHANGE:
        section, _, leaf = key.partition(".")
        if leaf:
            merged[section] = {**merged[section], leaf: take(key, now[section][leaf], then[section][leaf])}
        else:
            merged[key] = take(key, now[key], then[key])
    merged["resume"] = now["resume"]
    base = OmegaConf.structured(schema.TrainConfig)
    OmegaConf.set_struct(base.env, False)  # any EnvConfig field may be an env option
    try:
        return OmegaConf.merge(base, merged)
    except Exception as err:  # noqa: BLE001 - an OmegaConf error about the checkpoint's config
        raise schema.ConfigError(f"resume: the checkpoint's run config does not fit this version "
                                 f"({cli.describe_error(err)}); resume it with the version that "
                                 f"trained it") from err


def checkpoint_file(resume: str | Path) -> Path:
    """The checkpoint that ``resume=`` names: ``<run dir>/checkpoint.pt`` or the file itself."""
    path = Path(resume)
    return path / "checkpoint.pt" if path.is_dir() else path


def _check_state(state: dict, file: Path, required: tuple[str, ...]) -> None:
    """Refuse a checkpoint whose entries have the wrong keys or types (before any of it is used)."""
    import torch

    def bad(what: str):
        raise schema.ConfigError(f"resume: {file} is not a checkpoint of connav_rl.train ({what})")

    for key in required:
        if key not in state:
            bad(f"no {key!r} entry")
    for key in ("frames", "updates"):
        if key in state and (type(state[key]) is not int or state[key] < 0):
            bad(f"{key} is {state[key]!r}")
    if "wall_time" in state and not (isinstance(state["wall_time"], (int, float))
                                     and math.isfinite(state["wall_time"])):
        bad(f"wall_time is {state['wall_time']!r}")
    if "config" in state and not isinstance(state["config"], dict):
        bad("its config is not a dict")
    if "loss" in state and not (isinstance(state["loss"], dict) and state["loss"]
                                and all(isinstance(v, torch.Tensor) for v in state["loss"].values())):
        bad("its 'loss' entry is not a state dict of tensors")
    rng = state.get("rng", {})
    if "rng" in state and not (isinstance(rng, dict) and isinstance(rng.get("torch"), torch.Tensor)
                               and rng["torch"].dtype == torch.uint8
                               and isinstance(rng.get("numpy_keys"), torch.Tensor)
                               and rng["numpy_keys"].numel() == 624 and type(rng.get("numpy_pos")) is int
                               and isinstance(rng.get("numpy_gauss"), list) and len(rng["numpy_gauss"]) == 2):
        bad("its 'rng' entry is not the RNG state of a run")
    validation = state.get("validation") or {}
    if not isinstance(validation, dict):
        bad("its 'validation' entry is not a dict")
    best = validation.get("best_actor")
    if best is not None and not (isinstance(best, dict) and all(isinstance(v, torch.Tensor) for v in best.values())):
        bad("its best validation actor is not a state dict of tensors")


def load_resume(cfg: DictConfig, required: tuple[str, ...] = ("updates", "frames")) -> tuple[Path, dict]:
    """Read and check the checkpoint named by ``cfg.resume``; nothing is written.

    Raises:
        ConfigError: no checkpoint there, it cannot be read (one line naming the file), or
            it lacks one of `required` or holds entries of the wrong type.
    """
    from connav_rl import runlog

    ckpt = checkpoint_file(cfg.resume)
    if not ckpt.is_file():
        raise schema.ConfigError(f"resume: no checkpoint at {ckpt}")
    try:
        state = runlog.load_checkpoint(ckpt)
    except runlog.CheckpointError as err:
        raise schema.ConfigError(f"resume: {err}") from err
    _check_state(state, ckpt, required)
    return ckpt, state


def rows_to_keep(src_dir: Path, updates: int) -> dict[str, list[dict] | None]:
    """The metrics and validation rows of `src_dir` up to update `updates` (None: no such file).

    A last line that a kill cut short is dropped; so are the rows of updates after the
    checkpoint, which the resumed run does again.

    Raises:
        ConfigError: a whole line of one of the files is not a row.
    """
    from connav_rl import runlog

    kept: dict[str, list[dict] | None] = {}
    for name in ("metrics.jsonl", VALIDATION_FILE):
        src = src_dir / name
        if not src.is_file():
            kept[name] = None
            continue
        try:
            rows = runlog.read_rows(src)
        except ValueError as err:
            raise schema.ConfigError(f"resume: {err}") from err
        if not all(type(r.get("update")) is int for r in rows):
            raise schema.ConfigError(f"resume: {src} has a row without its update number")
        kept[name] = [r for r in rows if r["update"] <= updates]
    return kept


def write_kept_rows(kept: dict[str, list[dict] | None], src_dir: Path, dst_dir: Path, frames: int) -> None:
    """Write the rows `rows_to_keep` chose into `dst_dir` (atomically), and the CSV logger's rows."""
    from connav_rl import runlog

    for name, rows in kept.items():
        dst = dst_dir / name
        if rows is not None:
            runlog.write_atomic(dst, "".join(runlog.json_line(r) + "\n" for r in rows))
        elif dst.is_file():
            dst.unlink()  # rows of some other run
    runlog.keep_csv_scalars(src_dir / "csv", dst_dir / "csv", frames)


def _resume_state(cfg: DictConfig, metrics_path: Path) -> dict:
    """Load the checkpoint named by ``cfg.resume`` and keep the metrics and validation rows it covers.

    The rows of updates after the checkpoint (written before a kill) are dropped: those
    updates are done again. The rows are copied when resuming into a new directory.

    Raises:
        ConfigError: no checkpoint there, it cannot be read, or `cfg` gives an option
            other than `RESUME_MAY_CHANGE` another value than the checkpoint's run had.
    """
    ckpt, state = load_resume(cfg)
    resumed_config(cfg, state.get("config", {}), cli_overrides())
    kept = rows_to_keep(ckpt.parent, state["updates"])
    write_kept_rows(kept, ckpt.parent, metrics_path.parent, state["frames"])
    return state

