"""The command line's own syntax, parsed into what the library takes: ``--sweep
KEY=LO:HI:N`` (or ``KEY=a,b,c``), the region axes ``--x``/``--y KEY[+KEY...]=LO:HI:N`` and
the Monte Carlo distributions ``--uniform``/``--normal``/``--lognormal KEY[+KEY...]=A:B``."""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from fracjoint.derive.errors import InputError

from ..core.scenario import KEYS, key_hint, parse_assignment

if TYPE_CHECKING:  # annotations only: the analyses load SciPy and CasADi
    from ..analysis.montecarlo import Distribution
    from ..analysis.region import Axis

MAX_SWEEP_RUNS = 100_000  # runs in one --sweep grid (every run's scenario is held at once)


def parse_sweep(texts: Iterable[str]) -> list[list[tuple[str, Any]]]:
    """``KEY=LO:HI:N`` (or ``KEY=a,b,c``) for each text -> the grid of override lists."""
    axes, runs = [], 1
    for text in texts:
        key, sep, spec = text.partition("=")
        if key not in KEYS or not sep:
            raise InputError("--sweep", key or text, "KEY=LO:HI:N with a scenario key"
                             + (key_hint(key) if sep else ""))
        parts = spec.split(":")
        try:
            if len(parts) == 3:
                lo, hi, count = float(parts[0]), float(parts[1]), int(parts[2])
                if count < 1 or not (math.isfinite(lo) and math.isfinite(hi)):
                    raise ValueError
                if runs * count > MAX_SWEEP_RUNS:
                    raise InputError("--sweep", key, f"a grid of at most {MAX_SWEEP_RUNS} runs "
                                     "in all", f"{runs * count} runs")
                values = list(np.linspace(lo, hi, count))
            elif len(parts) == 1:
                values = [parse_assignment(f"{key}={v}")[1] for v in spec.split(",")]
            else:
                raise ValueError
        except ValueError:
            raise InputError("--sweep", key, "LO:HI:N (finite numbers, N >= 1) or a,b,c",
                             spec) from None
        runs *= len(values)
        if runs > MAX_SWEEP_RUNS:
            raise InputError("--sweep", key, f"a grid of at most {MAX_SWEEP_RUNS} runs in all",
                             f"{runs} runs")
        axes.append([(key, float(v) if isinstance(v, np.floating) else v) for v in values])
    return [list(point) for point in itertools.product(*axes)]


def parse_axis(text: str, flag: str) -> Axis:
    """``KEY[+KEY...]=LO:HI:N`` -> a :class:`~fracjoint.sim.analysis.region.Axis`."""
    from ..analysis.region import Axis  # the stability analysis: only for a region map

    key, sep, spec = text.partition("=")
    keys = tuple(k for k in key.split("+") if k)
    bad = [k for k in keys if k not in KEYS]
    if not sep or not keys or bad:
        raise InputError(flag, (bad or [key or text])[0], "KEY=LO:HI:N with scenario keys (join "
                         "several with +)")
    try:
        lo, hi, n = spec.split(":")
        lo, hi, n = float(lo), float(hi), int(n)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi and n >= 2):
            raise ValueError
    except ValueError:
        raise InputError(flag, key, "LO:HI:N with finite LO < HI and N >= 2", spec) from None
    return Axis(keys, np.linspace(lo, hi, n))


def parse_distribution(kind: str, text: str) -> Distribution:
    """``KEY[+KEY...]=A:B`` for ``--uniform``, ``--normal`` or ``--lognormal`` -> a
    :class:`~fracjoint.sim.analysis.montecarlo.Distribution`."""
    from ..analysis.montecarlo import SPEC, Distribution  # SciPy: only for a study

    flag, spec_name = f"--{kind}", SPEC[kind]
    key, sep, spec = text.partition("=")
    keys = tuple(k.strip() for k in key.split("+") if k.strip())
    bad = [k for k in keys if k not in KEYS or k.startswith("robust.")]
    if not sep or not keys or bad:
        raise InputError(flag, (bad or [key.strip() or text])[0],
                         f"KEY={spec_name} with scenario keys (join several with +)")
    try:
        a, b = (float(v) for v in spec.split(":"))
    except ValueError:
        raise InputError(flag, key, f"{spec_name} with two finite numbers", spec) from None
    if not (math.isfinite(a) and math.isfinite(b)):
        raise InputError(flag, key, f"{spec_name} with two finite numbers", spec)
    if kind == "uniform" and not a < b:
        raise InputError(flag, key, "LO:HI with LO < HI", spec)
    if kind == "normal" and not b > 0:
        raise InputError(flag, key, "MEAN:SD with SD > 0", spec)
    if kind == "lognormal" and not (a > 0 and b > 0):
        raise InputError(flag, key, "MEDIAN:SIGMA with MEDIAN > 0 and SIGMA > 0", spec)
    return Distribution(kind, keys, a, b)


def parse_distributions(texts: dict[str, Sequence[str]]) -> tuple[Distribution, ...]:
    """All distributions, in the order uniform, normal, lognormal (each as given); a key may
    belong to one distribution only."""
    from ..analysis.montecarlo import KINDS  # SciPy: only for a study

    dists = tuple(parse_distribution(kind, t) for kind in KINDS for t in texts.get(kind, ()))
    if not dists:
        raise InputError("command line", "--uniform/--normal/--lognormal",
                         "at least one distribution KEY=A:B")
    seen: dict[str, str] = {}
    for d in dists:
        for k in d.keys:
            if k in seen:
                raise InputError(f"--{d.kind}", k, f"a key in one distribution only (it is in "
                                 f"--{seen[k]} too)")
            seen[k] = d.kind
    return dists
