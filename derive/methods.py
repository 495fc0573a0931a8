"""The operator registry: every ``operator.method`` declared once, for everything to iterate.

A :class:`Method` says all there is to know about one approximation of D^α:

- the ``[operator]`` keys it reads (:attr:`Method.keys`; their rules are :data:`KEY_RULES`)
  and what they must satisfy together with the run (:meth:`Method.check`);
- its sampled operator, whose CasADi step the closed loop runs and whose
  :meth:`~fracjoint.derive.operators.SampledOperator.c_record` the C harness reads
  (:meth:`Method.build`);
- its memory per run (:meth:`Method.memory_bytes`) and its entries in the manifest's
  embedded footprint (:meth:`Method.footprints`);
- what the FMU and the embedded step do with it (:attr:`Method.fmu_weights`,
  :attr:`Method.embedded`).

The C harness's operator kinds (``FJ_GL``, ``FJ_FILTER``, ...) are registered here too
(:func:`register_c_kind`), with their memory per signal. :func:`register` adds a method; the
scenario's validation, the resource check, the closed loop, both backends, the manifest,
the C ABI and the exports find it in :data:`METHODS`.

A caller that needs a particular method for a purpose names its role
(:data:`DEFAULT_METHOD`, :data:`FULL_MEMORY`, :data:`SHORT_MEMORY`, :data:`FIXED_MEMORY`,
:data:`REFERENCE_RATIONAL`), not the method.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from .errors import InputError
from .gl import block_memory_reals
from .operators import (
    CRecord,
    FilterOperator,
    GLOperator,
    OperatorSpec,
    SampledOperator,
    SOEOperator,
)
from .rational import (
    DISCRETIZATIONS,
    FilterDesign,
    RationalApprox,
    approximate,
    matsuda,
    oustaloup,
    oustaloup_refined,
)
from .soe import fit_tail
from .tomlfile import is_finite, is_positive

SOE_WINDOW = 8  # exact weights w_0 .. w_7 of gl-soe

# ---- roles ----------------------------------------------------------------------------

#: The method of an ``[operator]`` table without ``method`` (``OperatorSpec``'s default).
DEFAULT_METHOD = OperatorSpec.method
#: Grünwald–Letnikov over the whole run: the reference, whose memory grows with the run.
FULL_MEMORY = "gl"
#: Grünwald–Letnikov over the last ``memory`` seconds (a fixed window).
SHORT_MEMORY = "gl-short"
#: Grünwald–Letnikov's full memory in fixed memory (a sum of exponentials for the tail).
FIXED_MEMORY = "gl-soe"
#: The classic rational filter (Oustaloup's); :func:`.rational.oustaloup_coefficients` gives
#: its coefficients as CasADi expressions of the order.
REFERENCE_RATIONAL = "oustaloup"

# ---- C kinds --------------------------------------------------------------------------

#: The harness's operator kinds (C enum ``FJ_<KIND>``), name -> code, in code order.
C_KINDS: dict[str, int] = {}
_C_MEMORY: dict[str, Callable[[int, int, int], int]] = {}


def register_c_kind(name: str, memory_reals: Callable[[int, int, int], int]) -> int:
    """Add a C operator kind (the harness's C needs its case too).

    Parameters
    ----------
    name : str
        The kind, as records and ``FJ_<NAME>`` name it.
    memory_reals : callable
        ``(rows, terms, channels) -> int``: what ``fj_operator_memory_size`` gives for it.

    Returns
    -------
    int
        Its code in the C enum (the next free one).
    """
    C_KINDS.setdefault(name, len(C_KINDS))
    _C_MEMORY[name] = memory_reals
    return C_KINDS[name]


def unregister_c_kind(name: str) -> None:
    """Remove the last registered C kind (a test's toy; the codes of the others stay).

    Parameters
    ----------
    name : str
        The kind.
    """
    if name != list(C_KINDS)[-1]:
        raise ValueError(f"only the last C kind can be removed, not {name}")
    del C_KINDS[name], _C_MEMORY[name]


def c_memory_reals(record: CRecord, channels: int) -> int:
    """``fj_operator_memory_size`` of a C record.

    Parameters
    ----------
    record : CRecord
        The operator as the harness reads it.
    channels : int
        Signals it runs on (joints).

    Returns
    -------
    int
        Reals of memory.
    """
    return _C_MEMORY[record.kind](record.rows, record.terms, channels)


register_c_kind("gl", lambda rows, terms, ch: rows * ch)  # the ring of past inputs
register_c_kind("filter", lambda rows, terms, ch: rows * ch)  # the modal states
register_c_kind("gl_full", lambda rows, terms, ch: block_memory_reals(rows + 1, ch, terms))
register_c_kind("gl_soe", lambda rows, terms, ch: (rows + terms) * ch)

# ---- scenario keys --------------------------------------------------------------------

_is_int = lambda v: isinstance(v, int) and not isinstance(v, bool)  # noqa: E731

#: The ``[operator]`` table's rules: key -> (check(value) -> bool, what is expected); the
#: ``method`` rule follows :data:`METHODS` (:func:`register` keeps it current).
KEY_RULES: dict[str, tuple[Callable[[object], bool], str]] = {
    "method": (lambda v: isinstance(v, str) and v in METHODS, ""),
    "memory": (is_positive, "a finite positive memory length (s)"),
    "band": (lambda v: isinstance(v, list) and len(v) == 2 and all(map(is_positive, v))
             and v[0] < v[1], "[LO, HI] with 0 < LO < HI (rad/s)"),
    "order": (lambda v: _is_int(v) and v >= 1, "an integer N >= 1"),
    "discretization": (lambda v: isinstance(v, str) and v in DISCRETIZATIONS,
                       "one of " + ", ".join(repr(d) for d in DISCRETIZATIONS)),
    "tolerance": (lambda v: is_finite(v) and 1e-10 <= v <= 1e-2,
                  "a gl-soe tolerance in [1e-10, 1e-2] (relative to sum |w_j| max |u|)"),
    "horizon": (lambda v: is_positive(v) and v <= 1e9, "a finite positive gl-soe horizon of "
                "at most 1e9 s; default: simulation.T"),
}

# ---- methods --------------------------------------------------------------------------


@dataclass(frozen=True)
class Method:
    """One ``operator.method``: its keys, operator, memory and targets (see the module)."""

    name: str
    keys: tuple[str, ...] = ()  # the [operator] keys it reads (besides method)
    below_one: bool = False  # fractional orders must stay below 1 (lambda1, lambda2 < 1)
    fmu_weights: bool = False  # the FMU computes its weights from the (tunable) orders
    embedded: bool = True  # fracjoint embed builds it
    fixed_memory_alternative: str | None = None  # a method to suggest when the history grows

    def build(self, alpha: float, h: float, spec: OperatorSpec, samples: int
              ) -> SampledOperator:
        """The sampled D^α for step ``h`` over a run of ``samples`` samples."""
        raise NotImplementedError

    def check(self, spec: OperatorSpec, dt: float, source: str) -> None:
        """Raise :class:`InputError` unless ``spec`` suits a run of step ``dt``."""

    def admits(self, alpha: float) -> tuple[bool, str]:
        """Whether it approximates D^α at this order, and the bound it states."""
        return abs(alpha) <= 2, "<= 2"

    def memory_bytes(self, spec: OperatorSpec, samples: int, dt: float, n: int) -> int:
        """One operator's memory and coefficients on ``n`` signals for a run of ``samples``,
        the larger of the two backends' figures."""
        raise NotImplementedError

    def footprints(self) -> tuple[tuple[str, OperatorSpec], ...]:
        """The manifest's embedded-footprint entries: (label, settings)."""
        return ()


@dataclass(frozen=True)
class GLFull(Method):
    """``gl``: Grünwald–Letnikov, full memory (a window as long as the run)."""

    def build(self, alpha, h, spec, samples):
        return GLOperator(alpha, h, max(samples, 2), full=True)

    def memory_bytes(self, spec, samples, dt, n):
        return 8 * (4 * samples + block_memory_reals(samples, n))  # weights, block convolution


@dataclass(frozen=True)
class GLShort(Method):
    """``gl-short``: Grünwald–Letnikov over the last ``memory`` seconds."""

    @staticmethod
    def window(spec: OperatorSpec, h: float, samples: int) -> int:
        """Weights in the window (``memory`` may be huge: at most the run's samples)."""
        return min(samples, round(min(spec.memory / h, samples)) + 1)

    def build(self, alpha, h, spec, samples):
        return GLOperator(alpha, h, max(2, self.window(spec, h, samples)), full=False)

    def check(self, spec, dt, source):
        if spec.memory < 2 * dt:
            raise InputError(source, "operator.memory", "at least two steps of memory (s)",
                             spec.memory)

    def memory_bytes(self, spec, samples, dt, n):
        window = self.window(spec, dt, samples)
        return 8 * (4 * window + n * window)


@dataclass(frozen=True)
class GLSOE(Method):
    """``gl-soe``: full memory in fixed memory, the tail a sum of exponentials."""

    horizons: tuple[float, ...] = (10.0, 1e4)  # the manifest's footprint entries (s)

    def build(self, alpha, h, spec, samples):
        n = samples if spec.horizon is None else round(spec.horizon / h) + 1
        return SOEOperator(alpha, h, fit_tail(float(alpha), SOE_WINDOW, max(n, 2),
                                              float(spec.tolerance)))

    def admits(self, alpha):  # the weights are completely monotone for -1 <= alpha < 1
        return -1 <= alpha < 1, "< 1 (or alpha = -1)"

    def memory_bytes(self, spec, samples, dt, n):
        return 8 * (4 * 4096 + (SOE_WINDOW + 80) * (n + 2))

    def footprints(self):
        return tuple((f"{self.name}, horizon {h:g} s", OperatorSpec(self.name, horizon=h))
                     for h in self.horizons)


@dataclass(frozen=True, kw_only=True)
class Rational(Method):
    """A rational approximation over ``band`` (:mod:`.rational`), Tustin or ZOH."""

    design: FilterDesign  # its zeros, poles and gain

    def approx(self, alpha: float, band: tuple[float, float], order: int) -> RationalApprox:
        """The continuous filter of s^α over ``band`` with parameter N = ``order``."""
        return approximate(self.name, self.design, alpha, band, order)

    def build(self, alpha, h, spec, samples):
        if spec.discretization not in DISCRETIZATIONS:
            raise ValueError(f"discretization must be one of {DISCRETIZATIONS}")
        return FilterOperator.rational(self.approx(alpha, spec.band, spec.order), h,
                                       spec.discretization)

    def admits(self, alpha):
        return abs(alpha) < 1, "< 1"

    def memory_bytes(self, spec, samples, dt, n):
        return 8 * (2 * spec.order + 3) ** 2 * 4

    def footprints(self):
        return ((self.name, OperatorSpec(self.name)),)


#: The registered methods by name, in the order they are offered.
METHODS: dict[str, Method] = {}


def register(method: Method) -> Method:
    """Add (or replace) a method; every user of the registry sees it from now on.

    Parameters
    ----------
    method : Method
        The method, under its ``name``.

    Returns
    -------
    Method
        The same method.
    """
    METHODS[method.name] = method
    _method_rule()
    return method


def unregister(name: str) -> None:
    """Remove a registered method (a test's toy).

    Parameters
    ----------
    name : str
        Its name.
    """
    del METHODS[name]
    _method_rule()


def _method_rule() -> None:
    KEY_RULES["method"] = (KEY_RULES["method"][0],
                           "one of " + ", ".join(repr(m) for m in METHODS))


_RATIONAL_KEYS = ("band", "order", "discretization")
register(GLFull(FULL_MEMORY, fixed_memory_alternative=FIXED_MEMORY, fmu_weights=True))
register(GLShort(SHORT_MEMORY, keys=("memory",), fmu_weights=True))
register(GLSOE(FIXED_MEMORY, keys=("tolerance", "horizon")))
for _name, _design in ((REFERENCE_RATIONAL, oustaloup), ("oustaloup-refined", oustaloup_refined),
                       ("matsuda", matsuda)):  # the approximations of :mod:`.rational`
    register(Rational(_name, keys=_RATIONAL_KEYS, below_one=True, design=_design))

#: The built-in methods (:data:`METHODS` holds any registered later too).
OPERATOR_METHODS = tuple(METHODS)
#: The built-in rational approximations.
RATIONAL_METHODS = tuple(m.name for m in METHODS.values() if isinstance(m, Rational))


def method(name: str) -> Method:
    """The registered method of a name.

    Parameters
    ----------
    name : str
        An ``operator.method``.

    Returns
    -------
    Method
        Its declaration (a ``ValueError`` for an unknown name).
    """
    if name not in METHODS:
        raise ValueError(f"method must be one of {tuple(METHODS)}")
    return METHODS[name]


def rational_approx(name: str, alpha: float, band: tuple[float, float], order: int
                    ) -> RationalApprox:
    """A registered rational approximation of s^α.

    Parameters
    ----------
    name : str
        Its ``operator.method``.
    alpha : float
        The order (0 < |α| < 1).
    band : tuple of float
        (ωb, ωh), the band it approximates s^α over (rad/s).
    order : int
        N: 2N+1 pole/zero pairs (Matsuda: degree 2N+1).

    Returns
    -------
    RationalApprox
        The continuous filter (a ``ValueError`` for bad arguments or a name that is not a
        rational method).
    """
    approx = METHODS.get(name)
    if not isinstance(approx, Rational):
        rational = tuple(m.name for m in METHODS.values() if isinstance(m, Rational))
        raise ValueError(f"method must be one of {rational}")
    return approx.approx(alpha, band, order)


def make_operator(alpha: float, h: float, spec: OperatorSpec, horizon: int) -> SampledOperator:
    """The sampled D^α of a scenario's ``[operator]`` settings.

    Parameters
    ----------
    alpha : float
        The order α (the controller's integrals have α = -λ).
    h : float
        The sample step (s).
    spec : OperatorSpec
        The method and its settings.
    horizon : int
        Samples in the run (full memory spans them; gl-soe is fitted over them unless
        ``spec.horizon`` says otherwise).

    Returns
    -------
    SampledOperator
        The operator, its CasADi step and its C record.
    """
    return method(spec.method).build(alpha, h, spec, horizon)


def operator_fields(op: SampledOperator) -> CRecord:
    """An operator as the C harness reads it.

    Parameters
    ----------
    op : SampledOperator
        The operator.

    Returns
    -------
    CRecord
        (kind, rows, terms, coefficients) of its ``fj_operator``.
    """
    return op.c_record()


def footprint_operators(h: float = 1e-3, alpha: float = -0.5
                        ) -> dict[str, SampledOperator]:
    """The operators of the manifest's embedded footprint.

    Parameters
    ----------
    h : float
        The sample step (s).
    alpha : float
        The order.

    Returns
    -------
    dict of str to SampledOperator
        By label, grouped by C kind (in :data:`C_KINDS` order) and within a kind in registry
        order; the integer controller's integrator after the methods of its kind.
    """
    ops = {label: make_operator(alpha, h, spec, 2) for m in METHODS.values()
           for label, spec in m.footprints()}
    ops["integrator"] = FilterOperator.integrator(h)
    return dict(sorted(ops.items(), key=lambda item: C_KINDS[operator_fields(item[1]).kind]))
