"""The default recipe end to end, eager vs ``compile.compile=true``, side by side (issue 13).

Each round runs ``recipes/continual_soc.py`` twice at once, one torch thread each (both cores of
a 2-core machine): with ``compile.compile=false`` and with ``compile.compile=true``, whatever
the yaml's default. It prints each run's time in the
training loop (``results.json``'s ``wall_time_s``: compile time included) and their ratio, the
same for the whole processes (start-up, imports and the final plots included), the
ratio after warm-up (between the evaluations at ``--warm-frames`` and the last one, from
``results.json``'s ``eval_wall_s``), and each run's average performance. The compiled runs share one inductor cache
(``TORCHINDUCTOR_CACHE_DIR``, empty at the start unless ``--cache-dir`` names a filled one), so
round 1 pays a cold compile and later rounds show what the FX-graph cache saves::

    python benchmarks/end_to_end.py --rounds 2
    python benchmarks/end_to_end.py --rounds 1 sequence=reversed_actuator   # any recipe override
    python benchmarks/end_to_end.py --versus-sac   # default algo vs algo=sac, both compiled

The run folders are under ``--runs`` (default ``benchmarks/runs/end_to_end``), replaced each time.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import EAGER, RECIPE, ROOT, make_parser, one_thread_env


def after_warm_up(eval_wall_s: list[list[float]], warm_frames: int) -> tuple[int, int, float]:
    """``(first frame, last frame, seconds)`` between the first evaluation at or after
    ``warm_frames`` and the last one, from ``results.json``'s ``eval_wall_s`` (``[frames,
    training-loop seconds]`` of each evaluation point)."""
    times = {int(frames): float(seconds) for frames, seconds in eval_wall_s}
    frames = sorted(f for f in times if f >= warm_frames)
    if len(frames) < 2:
        raise SystemExit(
            f"fewer than two evaluations after frame {warm_frames}: lower --warm-frames"
        )
    return frames[0], frames[-1], times[frames[-1]] - times[frames[0]]


def summary(run_dir: Path, warm_frames: int) -> dict:
    """A finished run's in-loop seconds, seconds and frames after warm-up, average performance."""
    results = json.loads((run_dir / "results.json").read_text())
    first, last, seconds = after_warm_up(results["eval_wall_s"], warm_frames)
    return {
        "loop_s": results["wall_time_s"],
        "warm_s": seconds,
        "frames": (first, last),
        "average_performance": results["metrics"]["average_performance"],
    }


def start(run_dir: Path, overrides: list[str], cache_dir: Path, log) -> subprocess.Popen:
    shutil.rmtree(run_dir, ignore_errors=True)
    run_dir.mkdir(parents=True)
    env = one_thread_env(TORCHINDUCTOR_CACHE_DIR=str(cache_dir))
    cmd = [sys.executable, str(RECIPE), *overrides, f"hydra.run.dir={run_dir}", "resume=false"]
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=ROOT)


def run_round(index: int, args, cache_dir: Path) -> None:
    if args.versus_sac:  # both compiled: the default algo's cost per frame over SAC's
        compiled = [*args.overrides, "compile.compile=true"]
        variants = {"default": compiled, "sac": [*compiled, "algo=sac"]}
    else:
        variants = {
            "eager": [*EAGER, *args.overrides],
            "compiled": [*args.overrides, "compile.compile=true"],
        }
    procs, logs = {}, {}
    for name, overrides in variants.items():
        run_dir = args.runs / f"round{index}_{name}"
        logs[name] = open(args.runs / f"round{index}_{name}.out", "w")
        procs[name] = (start(run_dir, overrides, cache_dir, logs[name]), run_dir)
    started = time.monotonic()
    codes, process_s = {}, {}
    while len(codes) < len(procs):  # both, even if one fails; each one's exit time
        for name, (proc, _) in procs.items():
            if name not in codes and proc.poll() is not None:
                codes[name], process_s[name] = proc.returncode, time.monotonic() - started
        time.sleep(0.5)
    for log in logs.values():
        log.close()
    failed = [
        f"{name} (exit {code}, see {logs[name].name})" for name, code in codes.items() if code
    ]
    if failed:
        raise SystemExit(f"run failed: {', '.join(failed)}")
    if args.versus_sac:
        report_versus_sac(index, *(summary(procs[n][1], args.warm_frames) for n in variants))
        return
    eager, comp = (summary(procs[name][1], args.warm_frames) for name in ("eager", "compiled"))
    whole_eager, whole_comp = process_s["eager"], process_s["compiled"]
    first, last = eager["frames"]
    print(
        f"round {index}: in the loop eager {eager['loop_s']:.0f} s, compiled {comp['loop_s']:.0f} s "
        f"-> {eager['loop_s'] / comp['loop_s']:.2f}x end to end (compile time included); whole "
        f"process {whole_eager:.0f} s vs {whole_comp:.0f} s -> {whole_eager / whole_comp:.2f}x; "
        f"frames {first}-{last}: {eager['warm_s']:.0f} s vs {comp['warm_s']:.0f} s -> "
        f"{eager['warm_s'] / comp['warm_s']:.2f}x after warm-up; average performance eager "
        f"{eager['average_performance']:.3f}, compiled {comp['average_performance']:.3f}",
        flush=True,
    )


def report_versus_sac(index: int, default: dict, sac: dict) -> None:
    first, last = default["frames"]
    print(
        f"round {index}, both compiled: in the loop default {default['loop_s']:.0f} s, sac "
        f"{sac['loop_s']:.0f} s -> {default['loop_s'] / sac['loop_s']:.2f}x per frame; frames "
        f"{first}-{last}: {default['warm_s']:.0f} s vs {sac['warm_s']:.0f} s -> "
        f"{default['warm_s'] / sac['warm_s']:.2f}x per frame after warm-up; average performance "
        f"default {default['average_performance']:.3f}, sac {sac['average_performance']:.3f}",
        flush=True,
    )


def main() -> None:
    parser = make_parser(__doc__, threads=False)
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument(
        "--warm-frames", type=int, default=4000, help="frame after which warm-up is over"
    )
    parser.add_argument(
        "--cache-dir", type=Path, default=None, help="inductor cache (default: a new empty one)"
    )
    parser.add_argument(
        "--versus-sac",
        action="store_true",
        help="instead: the default algo and algo=sac, both compiled (cost per frame over SAC's)",
    )
    parser.add_argument("--runs", type=Path, default=ROOT / "benchmarks" / "runs" / "end_to_end")
    parser.add_argument("overrides", nargs="*", help="recipe overrides for both runs")
    args = parser.parse_args()
    args.runs.mkdir(parents=True, exist_ok=True)
    cache_dir = args.cache_dir or Path(tempfile.mkdtemp(prefix="inductor_cache_"))
    print(f"inductor cache {cache_dir}; runs in {args.runs}", flush=True)
    for index in range(1, args.rounds + 1):
        run_round(index, args, cache_dir)


if __name__ == "__main__":
    main()
