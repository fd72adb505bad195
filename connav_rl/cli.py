"""Command-line plumbing of the Hydra entry points: every config error in one line.

`cli` runs a ``@hydra.main`` function so that every config error, Hydra's or ours
(`connav_rl.schema.ConfigError`), is one line on stderr and exit status 1;
`run_job` runs the job function inside Hydra's job, and `describe_error` turns a Hydra or
OmegaConf error into that line. The commands (`connav_rl.train`, `connav_rl.train_expert`,
`connav_rl.evaluate`) use them.
"""

from __future__ import annotations

import os
import shutil
import sys
from collections.abc import Callable
from pathlib import Path

from hydra.errors import HydraException, MissingConfigException
from omegaconf.errors import ConfigAttributeError, ConfigKeyError, OmegaConfBaseException

from connav_rl.schema import ConfigError


def describe_error(err: BaseException) -> str:
    """One line for a config error raised by Hydra or OmegaConf while composing a config.

    Args:
        err: a `HydraException` or `OmegaConfBaseException` (the cause is read when Hydra
            wraps an OmegaConf error).

    Returns:
        The option and what is wrong with it, e.g. ``n_robots: Value 'abc' of type 'str'
        could not be converted to Integer``.
    """
    if isinstance(err, MissingConfigException) and err.missing_cfg_file and err.options:
        group, _, name = err.missing_cfg_file.rpartition("/")
        if group:
            return f"{group}={name}: no such option; choose one of {', '.join(sorted(err.options))}"
    cause = err if isinstance(err, OmegaConfBaseException) else err.__cause__
    if isinstance(cause, OmegaConfBaseException):
        key = cause.full_key or getattr(cause, "key", "") or "?"
        msg = (cause.msg or str(cause)).strip().splitlines()[0]
        if isinstance(cause, (ConfigKeyError, ConfigAttributeError)):
            return f"unknown option {key} ({msg})"
        return f"{key}: {msg}"
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    return "; ".join(lines[:2]) or type(err).__name__


def run_job(run: Callable, cfg) -> None:
    """Run ``run(cfg, <the Hydra job's output dir>)``; a `ConfigError` exits with one line.

    The error is caught inside the job: raised out of it, Hydra would first print its own
    "Error executing job" line. A refused resume also takes back the record Hydra wrote for
    it (`drop_resume_record`).
    """
    from hydra.core.hydra_config import HydraConfig

    hydra_cfg = HydraConfig.get()
    try:
        run(cfg, hydra_cfg.runtime.output_dir)
    except ConfigError as err:
        drop_resume_record(hydra_cfg.runtime.output_dir, hydra_cfg.output_subdir)
        sys.exit(f"error: {err}")


def drop_resume_record(output_dir: str, output_subdir: str | None) -> None:
    """Remove the ``.hydra/resume-<stamp>`` record Hydra wrote before a resume that was refused.

    A refused resume leaves the run directory as it was (`connav_rl.schema.resume_output_subdir`
    names the record); any other Hydra record is kept.
    """
    sub = Path(output_subdir or "")
    if sub.parent == Path(".hydra") and sub.name.startswith("resume-"):
        shutil.rmtree(Path(output_dir) / sub, ignore_errors=True)


def cli(main: Callable[[], None]) -> None:
    """Run a ``@hydra.main`` function with every config error reported in one line.

    Hydra prints its composition errors (unknown group option, unknown key, wrong type)
    over several lines; with ``HYDRA_FULL_ERROR`` set it raises them instead, and they are
    turned into ``error: <option>: <problem>`` on stderr and exit status 1. A user who
    sets ``HYDRA_FULL_ERROR`` gets Hydra's full report untouched.

    Args:
        main: the decorated entry point (called without arguments).
    """
    if os.environ.get("HYDRA_FULL_ERROR"):
        main()
        return
    os.environ["HYDRA_FULL_ERROR"] = "1"
    try:
        main()
    except (HydraException, OmegaConfBaseException) as err:
        sys.exit(f"error: {describe_error(err)}")
    finally:
        os.environ.pop("HYDRA_FULL_ERROR", None)
