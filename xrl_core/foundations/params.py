"""Parameters declared as data, so a UI can draw a widget for each with no per-metric code.

Radical terms, Q-estimators and episode filters list their parameters as
:class:`ParamSpec` tuples; values a user gives are checked and completed with the defaults by
:func:`resolve_params`. A foundation: the metrics, the data's filters and the front-ends all read it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from xrl_core.foundations.errors import InvalidParameterError

KINDS = ("float", "int", "choice", "optional_float", "float_pair")


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: its name, default and limits.

    ``kind`` is ``float``, ``int``, ``choice`` (one of ``choices``), ``optional_float`` (a float
    or ``None``, where ``None`` means "derived from the data", said in ``help``) or
    ``float_pair`` (``None`` or two floats, low and high).
    """

    name: str
    kind: str
    default: object
    min: float | None = None
    max: float | None = None
    choices: tuple[str, ...] | None = None
    help: str = ""
    below: str | None = None  # the name of the parameter this one must be strictly below (a low end's high end)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"parameter {self.name}: unknown kind {self.kind!r}")
        if self.kind == "choice" and not self.choices:
            raise ValueError(f"parameter {self.name}: a choice needs choices")

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "kind": self.kind,
            "default": self.default,
            "min": self.min,
            "max": self.max,
            "choices": list(self.choices) if self.choices else None,
            "help": self.help,
        }

    def validate(self, value, owner: str = ""):
        """``value`` coerced to the parameter's type, or :class:`InvalidParameterError`."""
        where = f"{owner} parameter {self.name!r}" if owner else f"parameter {self.name!r}"
        if self.kind == "choice":
            value = str(value)
            if value not in self.choices:
                raise InvalidParameterError(f"{where} must be one of {', '.join(self.choices)}; got {_shown(value)}")
            return value
        if self.kind == "float_pair":
            if value is None:
                return None
            if isinstance(value, str):
                value = value.split(",")
            try:
                low, high = (float(v) for v in value)
            except (TypeError, ValueError):
                raise InvalidParameterError(f"{where} must be two numbers 'low,high'; got {_shown(value)}") from None
            if not (math.isfinite(low) and math.isfinite(high)) or low >= high:
                raise InvalidParameterError(f"{where} needs finite low < high; got ({low}, {high})")
            return (low, high)
        if value is None or (isinstance(value, str) and value.lower() in ("none", "auto", "")):
            if self.kind == "optional_float":
                return None
            raise InvalidParameterError(f"{where} needs a number")
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise InvalidParameterError(f"{where} must be a number; got {_shown(value)}") from None
        if not math.isfinite(number):
            raise InvalidParameterError(f"{where} must be finite; got {_shown(value)}")
        if self.kind == "int":
            if number != int(number):
                raise InvalidParameterError(f"{where} must be a whole number; got {_shown(value)}")
            number = int(number)
        if self.min is not None and number < self.min:
            raise InvalidParameterError(f"{where} must be at least {self.min}; got {_shown(value)}")
        if self.max is not None and number > self.max:
            raise InvalidParameterError(f"{where} must be at most {self.max}; got {_shown(value)}")
        return number


def _shown(value) -> str:
    """A given value as an error line quotes it: its repr, cut to 40 characters (a URL or a file may give 10,000)."""
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def resolve_params(specs: Sequence[ParamSpec], given: Mapping | None, owner: str) -> dict:
    """Every declared parameter with its validated value; an undeclared name is an error."""
    given = dict(given or {})
    names = [s.name for s in specs]
    unknown = [k for k in given if k not in names]
    if unknown:
        valid = ", ".join(names) if names else "none"
        raise InvalidParameterError(f"{owner} has no parameter {_shown(unknown[0])}; its parameters: {valid}")
    values = {s.name: s.validate(given[s.name], owner) if s.name in given else s.default for s in specs}
    check_ordered(specs, values, owner)
    return values


def check_ordered(specs: Sequence[ParamSpec], values: Mapping, owner: str) -> None:
    """Each declared low end strictly below its high end (``ParamSpec.below``), where both have values: an
    inverted or empty range (``v_min=5,v_max=1``) is refused in one line, never computed with."""
    for s in specs:
        if s.below is None:
            continue
        low, high = values.get(s.name), values.get(s.below)
        if low is None or high is None:
            continue
        if not low < high or not math.isfinite(high - low):
            what = "empty" if low == high else "inverted" if low > high else "too wide to compute with"
            raise InvalidParameterError(f"{owner}: {s.name}={low!r} and {s.below}={high!r} make an {what} range;"
                                        f" give {s.name} < {s.below}")


def parse_assignments(items: Sequence[str] | None, what: str = "--param") -> dict[str, str]:
    """``["a=1", "b=x"]`` as ``{"a": "1", "b": "x"}`` (values stay strings; specs coerce them)."""
    out: dict[str, str] = {}
    for item in items or ():
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise InvalidParameterError(f"{what} takes NAME=VALUE; got {_shown(item)}")
        if name.strip() in out and out[name.strip()] != value.strip():
            raise InvalidParameterError(f"{what} {name.strip()} is given twice ({out[name.strip()]!r} and"
                                        f" {value.strip()!r}); give it once")
        out[name.strip()] = value.strip()
    return out
