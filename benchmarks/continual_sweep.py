"""A seeded sweep of ``recipes/continual_soc.py``: methods x seeds on one sequence, N jobs at once.

Each run lives in ``benchmarks/runs/<sequence>/<method>/seed<k>`` (``resume=true``: a killed sweep
continues where it stopped, finished runs are skipped) and its ``results.json`` is copied to
``benchmarks/results/<sequence>/<method>/seed<k>.json`` (small files, kept in the repo) so that
the comparison can be regenerated with one command::

    python benchmarks/continual_sweep.py --sequence reversed_actuator --seeds 0 1 2 --jobs 2
    python -m torchrl_options.evaluation.compare benchmarks/results/reversed_actuator --out DIR

A method is named as the recipe names it in ``results.json`` (``method``): an algo, then
``+``-joined protocol changes: ``modular``, ``perfect_memory``, ``reservoir``, ``oracle``
(observable mode), ``context`` (transition context), ``state_only_actor`` (the context hidden
from the actor), ``reset_optimizer``, ``reset_alpha``, ``reset_exploration`` — e.g. ``sac+perfect_memory``.
Two jobs with one torch thread each use both cores of a 2-core machine. Runs are eager
(``compile.compile=false``, as the README's seeded tables were made) unless the overrides say
``compile.compile=true``: about 1.7x faster, other random trajectories.
"""

from __future__ import annotations

import itertools
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from _common import EAGER, RECIPE, ROOT, make_parser, one_thread_env

DEFAULT_METHODS = ["sac", "sac+perfect_memory", "sac+reservoir", "sac_mer", "soc", "soc_moe",
                   "soc_moe_mer"]  # fmt: skip
SUFFIXES = {
    "modular": "modular=true",
    "perfect_memory": "continual.replay=perfect_memory",
    "reservoir": "continual.replay=reservoir",
    "oracle": "env.observable_mode=true",
    "context": "env.transition_context=true",
    "state_only_actor": "model.actor_reads_context=false",
    "reset_optimizer": "continual.reset_optimizer=true",
    "reset_alpha": "continual.reset_alpha=true",
    "reset_exploration": "continual.reset_exploration=true",
}


def method_overrides(method: str) -> list[str]:
    """The recipe overrides of a method label, e.g. ``sac+reservoir`` -> algo=sac + replay."""
    algo, *suffixes = method.split("+")
    unknown = [s for s in suffixes if s not in SUFFIXES]
    if unknown:
        raise SystemExit(
            f"unknown method suffix {unknown} in {method!r}; accepted: {list(SUFFIXES)}"
        )
    return [f"algo={algo}", *(SUFFIXES[s] for s in suffixes)]


def run_one(sequence: str, method: str, seed: int, extra: list[str], runs: Path, results: Path):
    run_dir = runs / sequence / method / f"seed{seed}"
    target = results / sequence / method / f"seed{seed}.json"
    if target.exists():
        return method, seed, "done before", 0.0
    run_dir.mkdir(parents=True, exist_ok=True)
    # eager unless extra says compile.compile=true: the README's seeded tables were run eager,
    # and a compiled run samples other random numbers
    cmd = [sys.executable, str(RECIPE), f"sequence={sequence}", f"seed={seed}",
           *method_overrides(method), f"hydra.run.dir={run_dir}", "resume=true",
           "logger.backend=csv", *EAGER, *extra]  # fmt: skip
    env = one_thread_env()
    started = time.time()
    with open(run_dir / "sweep.log", "a") as out:
        proc = subprocess.run(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
    elapsed = time.time() - started
    if proc.returncode != 0 or not (run_dir / "results.json").exists():
        return (
            method,
            seed,
            f"failed (exit {proc.returncode}, see {run_dir / 'sweep.log'})",
            elapsed,
        )
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(run_dir / "results.json", target)
    return method, seed, "ok", elapsed


def main(argv: list[str] | None = None) -> int:
    parser = make_parser(__doc__, threads=False)
    parser.add_argument("--sequence", required=True, help="a recipes/config/sequence name")
    parser.add_argument("--methods", nargs="+", default=DEFAULT_METHODS)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--jobs", type=int, default=2, help="runs at once (one thread each)")
    parser.add_argument("--runs", type=Path, default=ROOT / "benchmarks" / "runs")
    parser.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results")
    parser.add_argument("overrides", nargs="*", help="extra recipe overrides for every run")
    args = parser.parse_args(argv)
    for method in args.methods:
        method_overrides(method)  # every label checked before anything runs
    # seed-major order: every method gets seed 0 before any gets seed 2, so a sweep cut short
    # still compares all methods on equal seeds
    jobs = [(m, s) for s, m in itertools.product(args.seeds, args.methods)]
    failed = 0
    with ThreadPoolExecutor(args.jobs) as pool:
        futures = [
            pool.submit(run_one, args.sequence, m, s, args.overrides, args.runs, args.results)
            for m, s in jobs
        ]
        for future in futures:
            method, seed, status, elapsed = future.result()
            failed += not status.startswith(("ok", "done"))
            print(f"{args.sequence} {method} seed{seed}: {status} ({elapsed:.0f} s)", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
