"""Run bookkeeping shared by the entry points: loggers, progress display, rows, atomic checkpoints.

Loggers are TorchRL's (`torchrl.record.loggers`): `WandbLogger` in offline mode by
default (a user without an account is never asked to log in) or `CSVLogger`; ``none``
logs nothing. A wandb row is logged at the global step ``frames``, so a resumed run (the
same run id) continues the history instead of restarting it at step 0. The progress
display is a tqdm bar with live metrics on a terminal and plain periodic lines otherwise
(CI, SLURM, nohup, a terminal that reports 0 columns); the plain lines also go to the
run's log file.

A kill may come at any instant, so every file a resume reads is either whole or
recognisably torn: a row of a ``*.jsonl`` file is appended by one ``write`` of the whole
line, and a reader (`read_rows`) drops a last line that has no newline; checkpoints are
written to a temporary file, flushed to disk and renamed, so a run killed mid-write leaves
the previous checkpoint intact. They are read back with ``torch.load(weights_only=True)``
(`load_checkpoint`), and a file that is not one is a `CheckpointError` naming it.

torch is imported inside the functions that use it: reading rows (`connav_rl.reporting`)
does not need it.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path

from connav_rl.schema import ConfigError

PROGRESS_MODES = ("auto", "bar", "lines")
"""Values of the ``progress`` option: a bar on a terminal (``auto``), always a bar, plain lines."""

PROGRESS_ALIASES = {"false": "lines", "true": "auto"}
"""Other accepted spellings of a `PROGRESS_MODES` value (``progress=false`` reads as ``lines``)."""


class CheckpointError(ConfigError):
    """A file that cannot be read as a checkpoint; the message names it.

    A `ConfigError`, so that an entry point reports it in one line.
    """


def progress_mode(value) -> str:
    """The `PROGRESS_MODES` value that `value` (an option's value, any case) names.

    Raises:
        ValueError: `value` is none of `PROGRESS_MODES` or `PROGRESS_ALIASES`.
    """
    text = str(value).strip().lower()
    mode = PROGRESS_ALIASES.get(text, text)
    if mode not in PROGRESS_MODES:
        raise ValueError(f"progress must be {', '.join(PROGRESS_MODES[:-1])} or {PROGRESS_MODES[-1]} "
                         f"(false: lines), got {value!r}")
    return mode


def set_threads(n: int) -> None:
    """Use one simulator (numba) thread, then `n` torch threads, and flush denormals.

    numba's OpenMP layer and torch share libgomp: a numba parallel region resets the
    OpenMP thread count that torch then uses for every op, and on a small machine the
    barriers of those regions starve the learner (a 10x slowdown seen on 2 cores). The
    trainers' env batches are small, so the simulator's serial path is the right one, and
    the order of the two calls matters.
    """
    import numba
    import torch

    numba.set_num_threads(1)
    torch.set_num_threads(n)
    torch.set_flush_denormal(True)


def setup_process(threads: int, seed: int) -> None:
    """`set_threads` and seed torch and numpy's global generator (once per job)."""
    import numpy as np
    import torch

    set_threads(threads)
    torch.manual_seed(seed)
    np.random.seed(seed)


def make_logger(cfg, run_dir: str | Path, exp_name: str, config: dict | None = None,
                run_id: str | None = None):
    """A TorchRL logger for `cfg` (a `LoggerConfig`), or None for ``backend=none``.

    Args:
        cfg: logger config (backend, project, mode).
        run_dir: the job's directory; logs are written below it.
        exp_name: the run's name (unique per job).
        config: the resolved run config, logged as hyperparameters.
        run_id: wandb run id to continue (a resumed run); None starts a new run.
    """
    run_dir = Path(run_dir)
    if cfg.backend == "none":
        return None
    if cfg.backend == "csv":
        from torchrl.record.loggers.csv import CSVLogger

        logger = CSVLogger(exp_name=exp_name, log_dir=str(run_dir / "csv"))
    else:
        os.environ.setdefault("WANDB_SILENT", "true")
        # explicit mode: an earlier job of the same process (Hydra's basic launcher) may have
        # left WANDB_MODE behind, and offline/disabled never reach the login prompt
        os.environ["WANDB_MODE"] = cfg.mode
        from torchrl.record.loggers.wandb import WandbLogger

        logger = WandbLogger(exp_name=exp_name, offline=cfg.mode != "online", save_dir=str(run_dir),
                             project=cfg.project, log_env_packages=False, id=run_id,
                             mode=cfg.mode)
    if config:
        logger.log_hparams(config)
    return logger


def logger_id(logger) -> str | None:
    """The wandb run id of `logger` (None for other loggers), kept in checkpoints for resume."""
    experiment = getattr(logger, "experiment", None)
    run_id = getattr(experiment, "id", None)
    return run_id if isinstance(run_id, str) else None


def logger_location(logger) -> str | None:
    """One line saying where `logger` writes (None without a logger).

    A wandb offline run names its directory and the command that uploads it; an online
    run its URL; the CSV logger its folder.
    """
    experiment = getattr(logger, "experiment", None)
    if experiment is None:
        return None
    if hasattr(experiment, "add_scalar"):  # torchrl's CSVExperiment
        return f"csv logs: {Path(experiment.log_dir) / 'scalars'}"
    files = getattr(experiment, "dir", None)
    if not isinstance(files, str):
        return None
    where = Path(files).parent  # .../wandb/offline-run-<time>-<id>/files
    if getattr(experiment, "offline", False) or where.name.startswith("offline-run-"):
        return f"wandb offline run {logger_id(logger)}: {where} (upload it with: wandb sync {where})"
    url = getattr(experiment, "url", None)
    return f"wandb run {logger_id(logger)}: {url or where}"


def _finite(value) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def log_metrics(logger, metrics: dict, step: int) -> None:
    """Log every finite scalar of `metrics` at `step` (no-op without a logger).

    wandb gets one history row at the global step `step` (frames): a resumed run keeps
    its run id and continues at the checkpoint's frames, so its steps keep rising and
    no step is logged twice by one run.
    """
    if logger is None:
        return
    values = {name: v for name, v in ((n, _finite(x)) for n, x in metrics.items()) if v is not None}
    if hasattr(logger, "_step_registry"):  # torchrl's WandbLogger
        if values:
            logger.log_metrics(values, step=int(step), override_global_step=True)
        return
    for name, value in values.items():
        logger.log_scalar(name, value, step=step)


def finish_logger(logger) -> None:
    """Close a wandb run so that the next job of a multirun starts a fresh one."""
    experiment = getattr(logger, "experiment", None)
    if experiment is not None and hasattr(experiment, "finish"):
        experiment.finish()


def keep_csv_scalars(src: str | Path, dst: str | Path, last_step: int) -> None:
    """Copy (or, with ``src == dst``, truncate) a `CSVLogger` folder's scalars to ``step <= last_step``.

    A resumed run redoes the updates after its checkpoint; their rows, and a line torn by
    the kill, are dropped so that each step is in each file once. ``src`` and ``dst`` are
    the ``csv`` folders of the checkpoint's run and of the resumed one; files of another
    run in ``dst`` are removed.

    Raises:
        OSError: a file cannot be read or written.
    """
    src, dst = Path(src), Path(dst)
    kept: set[Path] = set()
    for file in sorted(src.rglob("*.csv")) if src.is_dir() else []:
        lines = []
        for line in _whole_lines(file.read_bytes()):
            step, _, value = line.partition(",")
            if step.strip().lstrip("-").isdigit() and int(step) <= last_step and value:
                lines.append(line)
        target = dst / file.relative_to(src)
        write_atomic(target, "".join(f"{line}\n" for line in lines))
        kept.add(target)
    for file in dst.rglob("*.csv") if dst.is_dir() and dst != src else []:
        if file not in kept:
            file.unlink()


class Progress:
    """A tqdm bar with metrics on a terminal; one plain line every `every_s` seconds otherwise.

    The plain lines go to stdout and, when `log_file` is given, to that file too (also
    while a bar is shown, so the file always holds the run's progress). A terminal that
    reports 0 columns gets plain lines: tqdm would draw nothing there.

    Args:
        total: total frames.
        initial: frames already done (resume).
        mode: a `PROGRESS_MODES` value (or a `PROGRESS_ALIASES` spelling): ``auto`` (bar
            when stderr is a terminal), ``bar`` or ``lines``.
        every_s: seconds between plain lines.
        log_file: file the plain lines are appended to (None: stdout only).

    Raises:
        ValueError: `mode` is not a progress mode.
    """

    def __init__(self, total: int, initial: int = 0, mode: str = "auto", every_s: float = 10.0,
                 log_file: str | Path | None = None):
        mode = progress_mode(mode)
        self.total, self.done, self.every_s = total, initial, every_s
        self.log_file = None if log_file is None else Path(log_file)
        use_bar = mode == "bar" or (mode == "auto" and sys.stderr.isatty())
        self._bar = None
        if use_bar and terminal_columns(sys.stderr) != 0:
            from tqdm import tqdm

            self._bar = tqdm(total=total, initial=initial, unit="frames", dynamic_ncols=True)
        self._last = -float("inf")  # the first update prints
        self._t0 = time.perf_counter()

    def update(self, frames: int, metrics: dict) -> None:
        """Count `frames` more and show `metrics` (a dict of scalars)."""
        self.done += frames
        short = {k.split("/")[-1]: f"{float(v):.3g}" for k, v in metrics.items()}
        if self._bar is not None:
            self._bar.update(frames)
            self._bar.set_postfix(short, refresh=False)
        now = time.perf_counter()
        if now - self._last >= self.every_s or self.done >= self.total:
            self._last = now
            text = " ".join(f"{k}={v}" for k, v in short.items())
            line = f"[{self.done}/{self.total} frames, {now - self._t0:.0f}s] {text}"
            if self._bar is None:
                say(line, self.log_file)
            elif self.log_file is not None:
                append_line(self.log_file, line)

    def close(self) -> None:
        """Close the bar (if any)."""
        if self._bar is not None:
            self._bar.close()


def terminal_columns(stream) -> int | None:
    """The width that `stream`'s terminal reports (``COLUMNS`` where it reports none), or None."""
    try:
        return os.get_terminal_size(stream.fileno()).columns
    except (AttributeError, OSError, ValueError):  # not a terminal, or no file descriptor
        pass
    columns = os.environ.get("COLUMNS", "")
    return int(columns) if columns.isdigit() else None


def say(line: str, log_file: str | Path | None = None) -> None:
    """Print `line` on stdout (flushed) and append it to `log_file` when given."""
    print(line, flush=True)
    if log_file is not None:
        append_line(log_file, line)


# ----------------------------------------------------------------------------- rows (*.jsonl)


def json_line(row: dict) -> str:
    """`row` as one line of strict JSON (a non-finite float becomes null), without the newline."""
    return json.dumps({k: v if not isinstance(v, float) or math.isfinite(v) else None
                       for k, v in row.items()})


def append_line(path: str | Path, line: str) -> None:
    """Append `line` and a newline to `path` in one ``write`` (``O_APPEND``).

    A kill can then at worst cut the line short, never interleave or reorder it with
    others; `read_rows` recognises a cut line by its missing newline.
    """
    data = (line + "\n").encode()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        while data:
            data = data[os.write(fd, data):]
    finally:
        os.close(fd)


def append_row(path: str | Path, row: dict) -> None:
    """Append `row` to a ``*.jsonl`` file as one whole line (`json_line`, `append_line`)."""
    append_line(path, json_line(row))


def _whole_lines(data: bytes) -> list[str]:
    """The newline-terminated lines of `data`; a last line without its newline is dropped."""
    text = data.decode("utf-8", errors="replace")
    whole = text[:text.rfind("\n") + 1] if "\n" in text else ""
    return [line for line in whole.split("\n")[:-1] if line.strip()]


def read_rows(path: str | Path) -> list[dict]:
    """The rows of a ``*.jsonl`` file written by `append_row`.

    A last line without its newline is a row whose write a kill cut short: it is dropped,
    as if it had never been written.

    Raises:
        ValueError: a whole line is not a JSON object (the message names the file and line).
    """
    path = Path(path)
    rows = []
    for number, line in enumerate(_whole_lines(path.read_bytes()), 1):
        try:
            row = json.loads(line)
        except ValueError:
            row = None
        if not isinstance(row, dict):
            raise ValueError(f"{path}, line {number}: not a JSON row: {line[:60]!r}")
        rows.append(row)
    return rows


def write_atomic(path: str | Path, text: str) -> None:
    """Replace `path` with `text` atomically (temporary file, flushed to disk, renamed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


# ----------------------------------------------------------------------------- checkpoints


def save_checkpoint(path: str | Path, state: dict) -> None:
    """Write `state` (tensors, numbers, strings, lists, dicts) atomically to `path`.

    The temporary file is flushed to disk before it is renamed over `path`: a kill (or a
    crash of the machine) leaves either the previous checkpoint or the new one.
    """
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load_checkpoint(path: str | Path) -> dict:
    """Read a checkpoint written by `save_checkpoint`, with ``weights_only=True``.

    Raises:
        CheckpointError: the file is missing, is no torch file (empty, cut short, garbage),
            holds objects that a weights-only load refuses (such a pickle is never run), or
            holds something other than a dict. The message names the file in one line.
    """
    import warnings

    import torch

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        with warnings.catch_warnings():  # torch warns about old pickle protocols first
            warnings.simplefilter("ignore")
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unreadable file is the same user error
        if "Weights only load failed" in str(err):
            why = "the weights-only loader refused it: it holds more than tensors and plain values; none of it was run"
        elif isinstance(err, OSError):
            why = str(err).splitlines()[0]
        else:
            why = "empty, cut short or not a torch file"
        raise CheckpointError(f"cannot read {path} as a checkpoint ({why}; {type(err).__name__})") from err
    if not isinstance(state, dict):
        raise CheckpointError(f"{path} holds a {type(state).__name__}, not a checkpoint")
    return state


def rng_state() -> dict:
    """RNG states of torch and numpy's legacy global generator, checkpoint-safe types only."""
    import numpy as np
    import torch

    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {"torch": torch.get_rng_state(), "numpy_keys": torch.from_numpy(keys.astype("int64")),
            "numpy_pos": int(pos), "numpy_gauss": [int(has_gauss), float(cached)]}


def set_rng_state(state: dict) -> None:
    """Restore what `rng_state` saved."""
    import numpy as np
    import torch

    torch.set_rng_state(state["torch"])
    keys = state["numpy_keys"].numpy().astype("uint32")
    np.random.set_state(("MT19937", keys, state["numpy_pos"], *state["numpy_gauss"]))
