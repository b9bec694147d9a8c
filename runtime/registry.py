"""Every inference backend by name, in one table: ``BACKENDS``.

Each entry (``BackendSpec``) says what the backend needs installed (its pip extra and the
module that proves it), the precision it runs at, how it is built (``factory``), whether
and in which order ``--backend auto`` considers it, and how the command line spells it.
``Engine``, the ``--backend`` choices of ``superfusion predict`` / ``serve``, the service's
settings and the benchmark read it, so a new backend is one class (``runtime.backends``,
satisfying ``runtime.backends.Backend``) and one entry here; the conformance suite
(tests/test_backend_conformance.py) then runs it.

Names: "ort" (onnxruntime, the reference every other backend is compared with),
"openvino-fp32" and "openvino-bf16" (OpenVINO's CPU plugin at that precision hint),
"ort-int8" and "openvino-int8" (an int8 QDQ export on onnxruntime / on OpenVINO, whose
fp32 hint runs the quantised nodes as its own int8 kernels). The engine reports a running
backend by what it is: onnxruntime is "ort" on any file, OpenVINO on an int8 file is
"openvino-int8"; the "-int8" names are what the benchmark calls its rows on the int8 file.

The ``auto`` rule (``runtime.engine.choose_backend``): onnxruntime and every candidate for
the model's kind (an int8 file: the int8 backends, else the float ones) run the trial
frames; those whose semantic argmax agrees with onnxruntime's on at least
``MIN_AGREEMENT[precision]`` of the cells are timed, and the fastest wins, a tie going
to the lowest ``auto`` rank (``auto_preference``).
"""
from __future__ import annotations

import importlib
import importlib.util
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable

from .errors import InputError, MissingExtraError, ModelError

if TYPE_CHECKING:  # (the classes are imported when one is built: the command line reads this table at parse time)
    from .backends import Backend

#: the precisions a backend runs at
PRECISIONS = ("fp32", "bf16", "int8")
#: ``auto`` takes a candidate only when its semantic argmax agrees with onnxruntime's on at
#: least this share of the trial frames' BEV cells. int8: the int8 kernels of the two
#: runtimes round differently (on the bundled model they agree on 99.2-99.4 % of the cells,
#: each agrees with the fp32 network on 98.6 %, bench/README.md), so the bar is the
#: fp32-vs-int8 agreement, not 0.99
MIN_AGREEMENT = {"fp32": 0.99, "bf16": 0.99, "int8": 0.98}


@dataclass(frozen=True)
class Parity:
    """How close a backend at some precision must come to onnxruntime's fp32 run of the same
    network on the same inputs (the conformance suite's rule): every head within
    ``max_abs`` (None: not compared value by value) and the semantic argmax equal on at
    least ``argmax`` of the cells."""

    max_abs: float | None
    argmax: float


#: the parity each precision is held to: fp32 is the same arithmetic up to summation order;
#: bf16 (8-bit mantissas in the convolutions) and int8 (activations rounded to 1/255 of
#: their calibrated range) move the logits by design, so they are judged by the argmax
PARITY = {"fp32": Parity(1e-4, 0.999), "bf16": Parity(None, 0.98), "int8": Parity(None, 0.98)}

#: the options ``create`` passes on, by backend kind (``BackendSpec.options``)
ORT_OPTIONS = ("graph_optimization", "optimized_cache", "providers")
OPENVINO_OPTIONS = ("loaded",)


def _ort(path: Path, threads: int = 1, graph_optimization: str = "all", optimized_cache: str | Path | None = None,
         providers: list[str] | None = None) -> Backend:
    from .backends import OrtBackend

    return OrtBackend(path, threads, graph_optimization, optimized_cache, providers)


def _openvino(precision: str) -> Callable[..., Backend]:
    def build(path: Path, threads: int = 1, loaded=None) -> Backend:
        from .backends import OpenVinoBackend

        return OpenVinoBackend(path, threads, precision, loaded=loaded)

    return build


@dataclass(frozen=True)
class BackendSpec:
    """One backend: ``name`` (what ``Engine.backend`` and the benchmark call it); ``extra``:
    the pip extra that installs it (None: part of every install); ``module``: the top-level
    module whose import proves it is installed; ``precision``: "fp32", "bf16" or "int8"
    (int8: it runs an int8 QDQ export); ``cli``: its spelling on ``predict`` / ``serve
    --backend``; ``factory(path, threads, **options)`` builds it (``options``: the keyword
    options it takes); ``auto``: its rank in ``auto``'s tie-break (0 first; None: ``auto``
    never considers it); ``reference``: the backend the others are compared with."""

    name: str
    extra: str | None
    module: str
    precision: str
    cli: str
    factory: Callable[..., Backend]
    options: tuple[str, ...] = ()
    auto: int | None = None
    reference: bool = False
    description: str = ""

    @property
    def quantized(self) -> bool:
        """Whether it runs an int8 (QDQ) export rather than the float one."""
        return self.precision == "int8"

    @property
    def min_agreement(self) -> float:
        """``auto``'s argmax-agreement bar for it (``MIN_AGREEMENT``)."""
        return MIN_AGREEMENT[self.precision]

    @property
    def parity(self) -> Parity:
        """The conformance suite's tolerance for it (``PARITY``)."""
        return PARITY[self.precision]

    def install_command(self) -> str | None:
        return None if self.extra is None else f"pip install 'superfusion[{self.extra}]'"


#: every backend, in the order the command line lists them
BACKENDS: dict[str, BackendSpec] = {s.name: s for s in (
    BackendSpec("ort", None, "onnxruntime", "fp32", "ort", _ort, ORT_OPTIONS, auto=3, reference=True,
                description="onnxruntime (the reference: fp32, bit-identical on any thread count)"),
    BackendSpec("openvino-fp32", "openvino", "openvino", "fp32", "openvino", _openvino("fp32"), OPENVINO_OPTIONS,
                auto=2, description="OpenVINO's CPU plugin, fp32"),
    BackendSpec("openvino-bf16", "openvino", "openvino", "bf16", "openvino-bf16", _openvino("bf16"),
                OPENVINO_OPTIONS, auto=1,
                description="OpenVINO's CPU plugin, bf16 hint (convolutions and matrix products in bf16 where "
                            "the CPU has bf16 units)"),
    BackendSpec("ort-int8", None, "onnxruntime", "int8", "ort", _ort, ORT_OPTIONS,
                description="onnxruntime on an int8 QDQ export (the engine calls it ort)"),
    BackendSpec("openvino-int8", "openvino", "openvino", "int8", "openvino", _openvino("fp32"), OPENVINO_OPTIONS,
                auto=0, description="OpenVINO's CPU plugin on an int8 QDQ export (its int8 kernels, the rest fp32)"),
)}
#: the commands whose ``--backend`` / ``--backends`` choices come from ``cli_choices``
CLI_KINDS = ("predict", "serve", "bench")


def get(name: str) -> BackendSpec:
    """The spec of ``name``; an InputError naming the known backends for another name."""
    try:
        return BACKENDS[name]
    except KeyError:
        raise InputError("backend", f"one of {', '.join(BACKENDS)}", repr(name)) from None


def reference() -> BackendSpec:
    """The backend every other is compared with (onnxruntime)."""
    return next(s for s in BACKENDS.values() if s.reference)


def cli_choices(kind: str) -> tuple[str, ...]:
    """The command line's backend names, in the same order for every command: ``predict``
    and ``serve`` (``--backend``): "auto", then each engine spelling once ("ort",
    "openvino", "openvino-bf16"); ``bench`` (``--backends``): every backend's name."""
    if kind == "bench":
        return tuple(BACKENDS)
    if kind in ("predict", "serve"):
        return ("auto", *dict.fromkeys(s.cli for s in BACKENDS.values()))
    raise InputError("kind", f"one of {', '.join(CLI_KINDS)}", repr(kind))


def from_cli(spelling: str) -> str:
    """A ``--backend`` spelling -> the backend name ("auto" stays "auto"; "openvino" is
    "openvino-fp32": on an int8 file that runs as "openvino-int8")."""
    if spelling == "auto":
        return "auto"
    for s in BACKENDS.values():
        if s.cli == spelling and not s.quantized:
            return s.name
    raise InputError("--backend", f"one of {', '.join(cli_choices('predict'))}", repr(spelling))


def auto_preference() -> tuple[str, ...]:
    """The backends ``auto`` may choose, in the order that breaks a tie between equal
    median times (lowest ``auto`` rank first)."""
    ranked = sorted((s for s in BACKENDS.values() if s.auto is not None), key=lambda s: s.auto or 0)
    return tuple(s.name for s in ranked)


def auto_candidates(quantized: bool) -> list[BackendSpec]:
    """What ``auto`` times against the reference for a model file: on an int8 file the
    int8 backends, else the float ones (registry order)."""
    return [s for s in BACKENDS.values() if s.auto is not None and not s.reference and s.quantized == quantized]


def _found(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # in sys.modules without a spec: loaded (None there: blocked)
        return sys.modules.get(module) is not None


def missing(name: str) -> str | None:
    """Why backend ``name`` cannot run on this install (its module cannot be found), or None
    when it can; looks the module up without importing it."""
    spec = get(name)
    if _found(spec.module):
        return None
    if spec.extra is None:
        return f"the {spec.module} package is not installed (a dependency of superfusion itself: reinstall it)"
    return f"the {spec.extra} extra is not installed (no {spec.module} package; {spec.install_command()})"


def installed(name: str) -> bool:
    return missing(name) is None


def require(name: str):
    """Import and return backend ``name``'s module; ``MissingExtraError`` (which names the
    extra and its ``pip install`` command) where it is not installed."""
    spec = get(name)
    try:
        return importlib.import_module(spec.module)
    except ImportError:
        if spec.extra is None:
            raise ModelError(f"backend {name!r}: {missing(name) or f'{spec.module} cannot be imported'}") from None
        raise MissingExtraError(spec.module, spec.extra, f"backend {name!r}") from None


def create(name: str, path: str | Path, threads: int = 1, **options) -> Backend:
    """Backend ``name`` on the model file ``path`` with ``threads`` intra-op threads.
    ``options``: onnxruntime's ``graph_optimization``, ``optimized_cache``, ``providers``,
    OpenVINO's ``loaded`` (a ``runtime.backends.read_openvino_model`` result to compile
    again); each backend takes its own and ignores the others, so a caller can pass one
    set to any backend."""
    spec = get(name)
    known = {o for s in BACKENDS.values() for o in s.options}
    unknown = sorted(set(options) - known)
    if unknown:
        raise InputError("options", f"some of {', '.join(sorted(known))}", ", ".join(unknown))
    require(name)
    return spec.factory(Path(path), int(threads), **{k: v for k, v in options.items() if k in spec.options})
