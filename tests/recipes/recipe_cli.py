"""Run ``recipes/continual_soc.py``'s command line for many cases in one interpreter.

Each case of the "bad config is one ``error:`` line and exit code 2" tests used to start its own
``python recipes/continual_soc.py``: 5-6 s each, almost all of it importing torch, TorchRL and
hydra, for a refusal that takes a fraction of a second. :func:`run_cli_cases` starts one
interpreter that imports the script's modules once, then forks a child per case that runs the
script as ``__main__`` with the case's ``sys.argv``, working directory and environment, its
stdout and stderr on files: each child's exit code and output are those of a process started
from a fresh command line, except that the imports ran in the parent (with the parent's
environment). So that a warning printed at import time still shows, every case's stderr starts
with what the imports printed. A case past its time limit is killed with its process group.

``tests/recipes/test_continual_soc_cli.py`` checks the harness against a plain subprocess on
two cases (same exit code, same stderr), and on cases that run, crash and hang.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

# The child side, run as ``python -c DRIVER script cases.json``: a list of cases, each
# {"argv": [...], "cwd": str, "env": {name: value or None}, "out": str, "err": str,
#  "timeout": seconds}. Prints the exit codes ("timeout" for a killed case) as JSON.
DRIVER = r"""
import atexit, json, os, runpy, signal, sys, tempfile, time, traceback
script, cases_path = sys.argv[1], sys.argv[2]
cases = json.loads(open(cases_path).read())
sys.path[0] = os.path.dirname(os.path.abspath(script))  # as `python script.py` sets it
# the imports' own stderr, as a fresh process would print it before anything else
import_err = tempfile.TemporaryFile()
saved_err = os.dup(2)
os.dup2(import_err.fileno(), 2)
runpy.run_path(script, run_name="recipe_imports")  # the module body, without its main
sys.stderr.flush()
os.dup2(saved_err, 2)
os.close(saved_err)
import_err.seek(0)
prefix = import_err.read()
import_err.close()
codes = []
for case in cases:
    sys.stdout.flush(); sys.stderr.flush()
    pid = os.fork()
    if pid == 0:
        os.setpgid(0, 0)  # its own process group: a timeout kills what it started too
        code = 1
        try:
            with open(case["out"], "wb") as out, open(case["err"], "wb") as err:
                err.write(prefix); err.flush()
                os.dup2(out.fileno(), 1); os.dup2(err.fileno(), 2)
                for name, value in case["env"].items():
                    if value is None:
                        os.environ.pop(name, None)
                    else:
                        os.environ[name] = value
                os.chdir(case["cwd"])
                sys.argv = [script, *case["argv"]]
                try:
                    runpy.run_path(script, run_name="__main__")
                    code = 0
                except SystemExit as exit:  # as the interpreter turns it into an exit status
                    if exit.code is None or isinstance(exit.code, int):
                        code = exit.code or 0
                    else:
                        print(exit.code, file=sys.stderr)
                        code = 1
                except BaseException:
                    traceback.print_exc()
                    code = 1
                atexit._run_exitfuncs()  # as the interpreter does before it exits
        finally:
            sys.stdout.flush(); sys.stderr.flush()
            os._exit(code)
    try:
        os.setpgid(pid, pid)  # (also here: whichever side runs first)
    except OSError:
        pass
    deadline = time.monotonic() + case["timeout"]
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            codes.append(os.waitstatus_to_exitcode(status))
            break
        if time.monotonic() > deadline:
            try:
                os.killpg(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            os.waitpid(pid, 0)
            codes.append("timeout")
            break
        time.sleep(0.02)
print(json.dumps(codes))
"""


@dataclass
class CliResult:
    """What one case's process returned and printed, as :class:`subprocess.CompletedProcess`."""

    returncode: int
    stdout: str
    stderr: str


def run_cli_cases(
    script: Path,
    cases: list[dict],
    work_dir: Path,
    env: dict[str, str],
    timeout: float = 120,
) -> list[CliResult]:
    """Runs ``script`` once per case, forked from one interpreter, and returns the results.

    Args:
        script: the recipe's path; its module body must only define and import (its work
            under ``if __name__ == "__main__":``), as the parent runs it once to import.
        cases: per case ``{"argv": [...], "cwd": path, "env": {name: value or None}}`` (``env``
            sets or, with ``None``, unsets variables on top of ``env`` once the imports ran:
            what the imports read comes from ``env``; ``cwd`` and ``env`` optional).
        work_dir: where the case list and the children's output files are written.
        env: the interpreter's environment.
        timeout: seconds per case; a case still running then is killed with whatever it
            started (its return code ``-9``, a line saying so at the end of its stderr).
    """
    work_dir.mkdir(parents=True, exist_ok=True)
    spec = []
    for index, case in enumerate(cases):
        spec.append(
            {
                "argv": [str(arg) for arg in case["argv"]],
                "cwd": str(case.get("cwd", work_dir)),
                "env": dict(case.get("env", {})),
                "out": str(work_dir / f"case{index}.out"),
                "err": str(work_dir / f"case{index}.err"),
                "timeout": timeout,
            }
        )
    cases_path = work_dir / "cases.json"
    cases_path.write_text(json.dumps(spec))
    done = subprocess.run(
        [sys.executable, "-c", DRIVER, str(script), str(cases_path)],
        capture_output=True,
        text=True,
        env=env,
        timeout=60 + timeout * len(cases),  # the imports, then each case's own limit
    )
    if done.returncode != 0:
        raise RuntimeError(f"the command-line harness failed:\n{done.stderr[-3000:]}")
    results = []
    for code, case in zip(json.loads(done.stdout.strip().splitlines()[-1]), spec):
        stderr = Path(case["err"]).read_text()
        if code == "timeout":
            code, stderr = -signal.SIGKILL, stderr + f"[killed after {timeout} s]\n"
        results.append(CliResult(code, Path(case["out"]).read_text(), stderr))
    return results
