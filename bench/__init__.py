"""Benchmarks (`make bench` = ``python -m bench.run``): each prints a table and writes JSON."""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence


def write_result(res: dict, path: str, module: str, argv: Sequence[str] | None) -> None:
    """Record the command line in ``res`` and write it as JSON to ``path``.

    Args:
        res: the benchmark's result (``command`` is added to it).
        path: the JSON file.
        module: the benchmark's module, e.g. ``bench.bench_update``.
        argv: the arguments it was called with (None: ``sys.argv[1:]``).
    """
    res["command"] = f"python -m {module} " + " ".join(argv if argv is not None else sys.argv[1:])
    with open(path, "w") as fh:
        json.dump(res, fh, indent=2)
    print(f"wrote {path}")
