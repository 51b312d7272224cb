"""Name -> implementation tables for methods and dataset kinds, resolved lazily.

Entries point at ``"module:function"`` so that listing methods never imports GTSAM, OpenCV or the
peers, and a method whose optional dependency is missing fails only when it is used, with the
extra to install named.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import inspect
import numbers
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class Entry:
    name: str
    target: str  # "package.module:function"
    summary: str
    extra: str | None = None  # pip extra providing its optional dependencies
    # "module:function" doing the method's one-time work (e.g. loading its compiled kernels), so
    # that a benchmark can run and time it apart from the estimate itself
    setup: str | None = None
    # "module:function" called as f(sequence, name, **params) for the method's whole result (an
    # object with a ``track``), e.g. the smoother's SmootherResult; None: none
    full: str | None = None
    # how far past t its estimate at t reads (s): 0 for a causal filter, inf for an offline method
    # (the whole recording); None: the method says it on its track (a fixed lag); stamped on the
    # track by :func:`fgfusion.estimators.run` (OrientationTrack.lookahead_s, causal)
    lookahead_s: float | None = None

    def load(self) -> Callable:
        return self._resolve(self.target)

    def load_full(self) -> Callable:
        """The function giving the whole result (``full``); ValueError when there is none."""
        if self.full is None:
            raise ValueError(f"method {self.name}: no full result")
        return self._resolve(self.full)

    def run_setup(self) -> None:
        """Import the method and do its one-time setup (nothing more when it declares none)."""
        self.load()
        if self.setup:
            self._resolve(self.setup)()

    def _resolve(self, target: str) -> Callable:
        module_name, _, func_name = target.partition(":")
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name and not exc.name.startswith(("fgfusion", "kalman_baseline")) and self.extra:
                raise RuntimeError(
                    f"{self.name} needs the optional package {exc.name!r}: "
                    f"pip install 'fgfusion[{self.extra}]'") from None
            raise
        return getattr(module, func_name)


def parse_options(text: str) -> dict[str, object]:
    """``"a=1,b=x,c=true"`` -> ``{"a": 1, "b": "x", "c": True}`` (int, float, bool or str)."""
    out: dict[str, object] = {}
    if not text:
        return out
    for item in text.split(","):
        if not item:
            continue
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"option {item!r}: expected key=value")
        out[key.strip()] = parse_value(value.strip())
    return out


def parse_value(value: str) -> object:
    low = value.lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    if low in ("none", "null"):
        return None
    for cast in (int, float):
        try:
            return cast(value)
        except ValueError:
            pass
    return value


def check_keywords(func: Callable, given: dict, what: str, noun: str = "parameter") -> None:
    """Raise ``ValueError`` naming the keywords ``func`` does not take (and those it does)."""
    params = list(inspect.signature(func).parameters.values())
    if any(p.kind is p.VAR_KEYWORD for p in params):
        return
    accepted = [p.name for p in params[1:]]  # the first is the sequence / path
    unknown = sorted(set(given) - set(accepted))
    if unknown:
        raise ValueError(f"{what}: unknown {noun}(s) {', '.join(unknown)}; "
                         f"accepted: {', '.join(accepted) or 'none'}")


def check_fields(cls, given: dict, what: str, noun: str = "parameter", hidden: tuple = ()) -> None:
    """Raise ``ValueError`` naming the keys of ``given`` that are not fields of dataclass ``cls``
    (and the fields that are, less ``hidden``)."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(given) - names)
    if unknown:
        raise ValueError(f"{what}: unknown {noun}(s) {', '.join(unknown)}; "
                         f"accepted: {', '.join(sorted(names - set(hidden)))}")


def check_types(func: Callable, given: dict, what: str) -> None:
    """Raise ``ValueError`` naming the first keyword whose value is not of the kind ``func``
    annotates it with (int, float, str, bool, optionally None; see :func:`check_value`)."""
    params = inspect.signature(func).parameters
    for key, value in given.items():
        p = params.get(key)
        if p is not None and p.annotation is not p.empty:
            try:
                check_value(key, str(p.annotation), value)
            except ValueError as exc:
                raise ValueError(f"{what}: {exc}") from None


_KINDS = {"int": (numbers.Integral, "an integer"), "float": (numbers.Real, "a number"),
          "str": (str, "a string"), "bool": (bool, "true or false")}


@functools.cache
def _annotation_kinds(annotation: str) -> tuple[str, ...] | None:
    """The kinds an annotation such as ``"float | None"`` names, None where it names another type
    (parsed once per annotation: a SmootherParams validates its 84 fields on every copy)."""
    kinds = tuple(k.strip() for k in annotation.split("|"))
    return kinds if all(k in _KINDS or k == "None" for k in kinds) else None


def check_value(name: str, annotation: str, value) -> None:
    """``ValueError`` unless ``value`` fits an annotation such as ``"int"`` or ``"float | None"``
    (a bool is not a number here: ``keyframe_every=true`` is a mistake). Annotations naming other
    types (a path, a dict, a tuple) are not checked."""
    kinds = _annotation_kinds(annotation)
    if kinds is None:
        return
    if value is None:
        if "None" in kinds:
            return
    elif any(k in _KINDS and isinstance(value, _KINDS[k][0])
             and (k == "bool" or not isinstance(value, bool)) for k in kinds):
        return
    want = " or ".join(_KINDS[k][1] if k in _KINDS else "unset (none)" for k in kinds)
    raise ValueError(f"{name}: expected {want}, got {value!r}")
