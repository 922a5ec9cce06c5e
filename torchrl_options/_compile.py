"""``torch.compile`` helpers shared by the compiled update steps and the compiled policy.

:func:`compile_kwargs` reads a ``compile`` switch; :func:`compile_unavailable_reason` says
whether inductor can build kernels for a device on this machine; :func:`with_inductor_options` and
:func:`default_inductor_options` add the inductor options this package compiles with (the four
public in ``torchrl_options.objectives``). :func:`uniform_tensordict` makes inputs look
alike to ``torch.compile``: one compiled graph for every batch.

Dynamo guards on the Python structure of a tensordict argument: its number of keys, its
``device`` attribute, the type of its dim names. Batches that hold the same tensors but differ
there compile a function once per variant (each compile costs seconds to a minute on a CPU,
and every later call checks every cache entry). Where they come from in a TorchRL pipeline:

- keys: a replay buffer's sample carries ``index`` (and a priority's keys); a collector's
  carrier grows keys during its first steps (reset output, then the step's);
- device: a storage's sample says ``"cpu"``; a batch built by hand says ``None``;
- names: a collector's batch is named ``["time"]``; a storage's sample is not.

Private module; :func:`uniform_tensordict` serves
:class:`~torchrl_options.objectives.MetaExperienceReplay` and
:class:`~torchrl_options.modules.CompiledPolicy`.
"""

from __future__ import annotations

import functools
import os
import shutil
import sys
import sysconfig
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn

__all__ = [
    "compile_kwargs",
    "compile_unavailable_reason",
    "default_inductor_options",
    "uniform_tensordict",
    "with_inductor_options",
]


def compile_kwargs(
    compile: bool | dict[str, Any], mode: str | None = None, *, module: nn.Module | None = None
) -> dict | None:
    """``torch.compile`` keyword arguments from a ``compile`` switch, or ``None`` when off.

    ``compile`` is ``False`` (eager), ``True`` (``torch.compile`` defaults, inductor) or a dict
    of ``torch.compile`` keyword arguments (e.g. ``{"backend": "aot_eager"}``); ``mode`` is
    ``torch.compile``'s ``mode`` (``None``/``"default"``, ``"reduce-overhead"``,
    ``"max-autotune"``...). With ``module`` (what will be compiled), inductor also gets
    :func:`default_inductor_options` for it, where the caller set none of its own.

    Examples:
        >>> compile_kwargs(False) is None
        True
        >>> compile_kwargs(True, mode="max-autotune")
        {'mode': 'max-autotune'}
        >>> compile_kwargs(True, module=torch.nn.Linear(2, 2))
        {'options': {'cpp_wrapper': True}}
    """
    if compile is False or compile is None:
        return None
    if compile is True:
        kwargs: dict[str, Any] = {}
    elif isinstance(compile, dict):
        kwargs = dict(compile)
    else:
        raise ValueError(
            f"compile must be a bool or a dict of torch.compile kwargs, got {compile!r}."
        )
    if mode not in (None, "default"):
        kwargs["mode"] = mode
    if module is not None:
        kwargs = with_inductor_options(kwargs, **default_inductor_options(module))
    return kwargs


def default_inductor_options(module: nn.Module) -> dict[str, Any]:
    """Inductor options this package compiles ``module`` with, from its parameters' device.

    On a CPU, ``{"cpp_wrapper": True}``: inductor writes the graph's wrapper (the code that
    allocates buffers and calls each kernel) in C++ and builds the graph as one shared library,
    instead of a Python wrapper and one library per kernel. Each build pays about half a second
    of loading torch's precompiled header, so the default recipe's four graphs (34 kernels)
    build in 5 compiler runs instead of 34 (20-23 s of compiler time instead of 36 s), and a
    call skips the Python wrapper's per-kernel dispatch: the compiled default recipe ran 4.5 %
    faster side by side on a 2-core CPU, 5 s of it compile (README, "Compiled updates"). The
    kernels are the same, so are the values. Elsewhere (CUDA, no parameters): nothing. A
    caller's own ``options={"cpp_wrapper": False}`` wins.

    Examples:
        >>> default_inductor_options(torch.nn.Linear(2, 2))
        {'cpp_wrapper': True}
    """
    device = next((p.device for p in module.parameters()), None)
    if device is not None and device.type == "cpu":
        return {"cpp_wrapper": True}
    return {}


def compile_unavailable_reason(device: torch.device | str) -> str | None:
    """Why inductor (``torch.compile``'s default backend) cannot build kernels for ``device``
    here, or ``None`` where it can.

    Inductor's kernels are built on the machine, on first use: without the toolchain the first
    compiled call fails, minutes into a run. On a CPU they are C++ Python extensions: a C++
    compiler (inductor runs ``$CXX``, else ``g++``; ``clang++`` on macOS) and the interpreter's
    ``Python.h`` (Debian / Ubuntu: ``python3-dev``). On CUDA they are Triton kernels: the
    ``triton`` package, a GPU of compute capability 7.0 or newer, and a C compiler (``$CC``,
    else ``gcc`` or ``clang``) plus ``Python.h`` for Triton's launcher. Other devices (MPS, ...):
    a reason, as inductor's support there is partial. The check runs the C++ compiler's
    ``--version`` (~40 ms) once per compiler search list and ``PATH``.

    Examples:
        >>> reason = compile_unavailable_reason("cpu")  # None with g++ and Python.h installed
        >>> reason is None or reason.startswith("no ")
        True
        >>> compile_unavailable_reason("mps")
        "inductor's support for mps devices is partial"
    """
    device = torch.device(device)
    if device.type == "cuda":
        return _triton_unavailable_reason(device) or _python_headers_missing()
    if device.type != "cpu":
        return f"inductor's support for {device.type} devices is partial"
    from torch._inductor import config as inductor_config  # imports inductor: only when asked

    search = inductor_config.cpp.cxx
    search = tuple(search) if isinstance(search, (list, tuple)) else (search,)
    if not _cpp_compiler_found(search, os.environ.get("PATH", "")):
        return (
            "no C++ compiler for inductor's CPU kernels ($CXX, else g++; clang++ on macOS): "
            "install one (e.g. apt install g++)"
        )
    return _python_headers_missing()


@functools.lru_cache(maxsize=8)
def _cpp_compiler_found(search: tuple, path: str) -> bool:
    """Whether inductor finds a C++ compiler, probed once per search list and ``PATH``: the
    probe runs the compiler (~40 ms), and a run asks at every build and checkpoint."""
    from torch._inductor import cpp_builder, exc

    try:
        cpp_builder.get_cpp_compiler()  # searches inductor's config.cpp.cxx, i.e. ``search``
    except exc.InvalidCxxCompiler:
        return False
    return True


def _triton_unavailable_reason(device: torch.device) -> str | None:
    if not torch.cuda.is_available():
        return "no CUDA device is available"
    from torch.utils._triton import has_triton_package

    if not has_triton_package():
        return "no Triton for inductor's CUDA kernels: install it (pip install triton)"
    major, minor = torch.cuda.get_device_capability(device)
    if major < 7:
        return f"Triton needs a GPU of compute capability 7.0 or newer, this one is {major}.{minor}"
    # what Triton's launcher build looks for (triton/runtime/build.py)
    compilers = [os.environ.get("CC"), "gcc", "clang"]
    if not any(shutil.which(cc) for cc in compilers if cc):
        return "no C compiler for Triton's launcher ($CC, else gcc or clang): install one"
    return None


def _python_headers_missing() -> str | None:
    include = Path(sysconfig.get_path("include"))
    # (a macOS framework Python keeps it elsewhere, which inductor finds on its own)
    if sys.platform != "darwin" and not (include / "Python.h").exists():
        return (
            f"no Python.h in {include} to build the compiled kernels: install Python's headers "
            "(e.g. apt install python3-dev)"
        )
    return None


def with_inductor_options(kwargs: dict[str, Any], **defaults: Any) -> dict[str, Any]:
    """``torch.compile`` kwargs with ``defaults`` added to inductor's ``options``.

    Only for the inductor backend (the default), and only the options the caller did not set
    (theirs win). ``torch.compile`` takes ``mode`` or ``options``, not both: a ``mode`` is
    replaced by the inductor options it stands for (``torch._inductor.list_mode_options``).

    Examples:
        >>> with_inductor_options({}, cpp_wrapper=True)
        {'options': {'cpp_wrapper': True}}
        >>> with_inductor_options({"options": {"cpp_wrapper": False}}, cpp_wrapper=True)
        {'options': {'cpp_wrapper': False}}
        >>> with_inductor_options({"backend": "aot_eager"}, cpp_wrapper=True)
        {'backend': 'aot_eager'}
    """
    if kwargs.get("backend", "inductor") != "inductor":
        return kwargs
    options = dict(kwargs.get("options") or {})
    missing = {key: value for key, value in defaults.items() if key not in options}
    if not missing:
        return kwargs
    kwargs = dict(kwargs)
    mode = kwargs.pop("mode", None)
    if mode not in (None, "default"):
        options = {**torch._inductor.list_mode_options(mode, kwargs.get("dynamic")), **options}
    kwargs["options"] = {**options, **missing}
    return kwargs


def uniform_tensordict(tensordict: TensorDictBase, keys: Sequence | None) -> TensorDictBase:
    """A shallow copy of ``tensordict`` with ``keys`` only (all when ``None``), no device, no names.

    No tensor is copied or moved; the tensordicts are new objects, so the caller's own keeps
    its keys, device and names. Modules that take their device from their parameters (TorchRL's
    losses and modules do) compute the same values on the copy.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict(a=torch.zeros(3), index=torch.arange(3), batch_size=[3], device="cpu")
        >>> td.names = ["time"]
        >>> out = uniform_tensordict(td, ["a"])
        >>> list(out.keys()), out.device, out.names, td.names
        (['a'], None, [None], ['time'])
    """
    if keys is not None:
        tensordict = tensordict.select(*keys, strict=False)
    # copy(): select shares a nested tensordict that it keeps whole; ours are changed below
    tensordict = tensordict.copy().clear_device_()
    tensordict.names = None
    for value in tensordict.values(include_nested=True):
        if isinstance(value, TensorDictBase):
            value.names = None
    return tensordict
