"""Study configuration: a TOML sweep, checked completely before any work starts.

A study crosses layouts (methods × marker counts), solvers, noise
conditions, actors, test takes and seeds; every combination is a *cell*.
The file (see ``samples/study_sample.toml``)::

    [study]
    name = "robustness"
    actors = ["sample:0", "sample:1"]        # rig files, or sample actors "sample:SEED"
    takes = ["performance:7"]                # curve files, or synthetic "performance:SEED"
    seeds = [0, 1, 2]                        # noise draws (or a count: seeds = 3)
    model_rigs = ["self", "generic.glb"]     # optional factor: models of the actor's rig, or of another rig

    [rom]                                    # training / layout ROM: synth.rom, or file = "rom.csv"
    seconds = 30.0

    [layouts]
    methods = ["kmeans", "greedy", "robust"] # mocaptools.layouts entry points (plugins too)
    n_markers = [12, 20, 28]
    trained_on = ["self", "others"]          # optional factor: chosen on the actor, or on the other actors
    [layouts.greedy]                         # estimator keywords of one method
    prior = "rom"
    [layouts.robust_bayes]                   # a variant under a name of its own, listed in methods
    method = "robust"
    estimator = "bayes"

    [solvers]
    names = ["ridge"]                        # mocaptools.solvers entry points

    [[noise]]                                # one table per noise model, applied together
    name = "jitter"
    sigma_mm = 0.5
    [[noise]]
    name = "misplacement"
    levels.sigma_mm = [0.0, 1.0, 2.0]        # a factor: one noise condition per level

Swept parameters (``levels``) of all noise tables are crossed; each
combination is a noise condition. Paths are relative to the config file.
Every mistake raises :class:`~mocaptools.errors.ConfigError` as one line
``FILE:LINE: reason`` — tomllib gives no key positions, so the line is found
by searching the raw text for the key (and the offending value) inside its
table.
"""

from __future__ import annotations

import inspect
import itertools
import json
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, MocapError
from ..io import json_default
from ..untrusted import loads_toml
from .schema import (
    EMPIRICAL,
    MATCH_NOISE,
    OWN_RIG,
    TRAINED_ON,
    Cell,
    LayoutSpec,
    NoiseCondition,
    RomSpec,
    SolverSpec,
    Source,
    StudyConfig,
    _freeze,
    factor_axis,
    factor_text,
    file_fingerprint,
    stable_hash,
)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10 needs the tomli backport
    try:
        import tomli as tomllib
    except ImportError:  # the error is raised when a config is read
        tomllib = None

#: Limits on what a config can make the study generate (checked before anything is built).
MAX_CELLS = 1_000_000
MAX_SAMPLE_VERTICES = 100_000
SOLVE_WITH = ("auto", "direct", "session")
#: Noise models the direct path cannot handle (missing samples, head motion, wrong labels).
NEEDS_SESSION = ("head", "gaps", "dropout", "swap")

_SECTIONS: dict[str | None, tuple[str, ...]] = {
    None: ("study", "rom", "layouts", "solvers", "noise", "session", "cluster"),
    "study": ("name", "actors", "takes", "seeds", "rate", "take_seconds", "take_fps", "sample_vertices",
              "solve_with", "evaluate_region", "model_rigs"),
    "rom": ("seconds", "fps", "seed", "file"),
    "cluster": ("scheduler",),
}


# -- where a key is in the raw text ---------------------------------------------------

_HEADER = re.compile(r"^\s*(\[\[?)\s*([^\[\]]+?)\s*\]\]?\s*(#.*)?$")


def _norm(name: str) -> str:
    return ".".join(p.strip().strip("\"'") for p in name.split("."))


class Locator:
    """Finds the line of a key (and of one of its values) in a TOML text."""

    def __init__(self, text: str) -> None:
        self.lines = text.splitlines()
        self.headers: list[tuple[int, str]] = []
        for i, line in enumerate(self.lines):
            m = _HEADER.match(line)
            if m and not line.lstrip().startswith("#"):
                self.headers.append((i, _norm(m.group(2))))

    def span(self, section: str | None, index: int | None = None) -> tuple[int, int] | None:
        """0-based [start, end) lines of a table (``index``: which ``[[array]]`` entry)."""
        if section is None:
            end = self.headers[0][0] if self.headers else len(self.lines)
            return 0, end
        found = [k for k, (_, name) in enumerate(self.headers) if name == section]
        if not found:
            return None
        k = found[index if index is not None and index < len(found) else 0]
        start = self.headers[k][0]
        end = self.headers[k + 1][0] if k + 1 < len(self.headers) else len(self.lines)
        return start, end

    def line(self, section: str | None = None, key: str | None = None, value: Any = None,
             index: int | None = None) -> int:
        """1-based line of ``key`` in ``section`` (at ``value`` if given); falls back to the table header, then 1."""
        span = self.span(section, index)
        if span is None and section and "." in section:
            parent, leaf = section.rsplit(".", 1)
            return self.line(parent, leaf, None, index) if key is None else self.line(parent, key, value, index)
        if span is None:
            return 1
        start, end = span
        if key is None:
            return start + 1 if section else 1
        pat = re.compile(r"(^|[\s.{,])[\"']?" + re.escape(key) + r"[\"']?\s*=")
        for i in range(start, end):
            if pat.search(self.lines[i].split("#", 1)[0]):
                if value is not None:
                    hit = self._value_line(i, end, value)
                    if hit is not None:
                        return hit + 1
                return i + 1
        return start + 1 if section else 1

    def _value_line(self, start: int, end: int, value: Any) -> int | None:
        if isinstance(value, str):
            tokens = [re.compile(re.escape(f'"{value}"')), re.compile(re.escape(f"'{value}'"))]
        else:
            forms = {str(value), repr(value)}
            if isinstance(value, float) and value.is_integer():
                forms.add(str(int(value)))
            tokens = [re.compile(r"(?<![\w.])" + re.escape(f) + r"(?![\w.])") for f in forms]
        for i in range(start, end):
            text = self.lines[i].split("#", 1)[0]
            if any(t.search(text) for t in tokens):
                return i
        return None


# -- reading and checking ----------------------------------------------------------------

class _Checker:
    """Raises the one-line errors, with the line found by :class:`Locator`."""

    def __init__(self, path: Path, text: str) -> None:
        self.path = path
        self.where = Locator(text)

    def fail(self, reason: str, section: str | None = None, key: str | None = None, value: Any = None,
             index: int | None = None) -> ConfigError:
        return ConfigError(f"{self.path}:{self.where.line(section, key, value, index)}: {reason}")

    def table(self, data: Any, section: str) -> dict[str, Any]:
        if not isinstance(data, dict):
            raise self.fail(f"[{section}] must be a table", section.rsplit(".", 1)[0] if "." in section else None,
                            section.rsplit(".", 1)[-1])
        return data

    def known(self, data: dict[str, Any], section: str | None, allowed: tuple[str, ...], index: int | None = None) -> None:
        for key in data:
            if key not in allowed:
                where = f"[{section}]" if section else "the top level"
                raise self.fail(f"unknown key {key!r} in {where} (expected one of: {', '.join(allowed)})",
                                section, key, None, index)

    def strings(self, data: dict[str, Any], section: str, key: str, *, required: bool = True) -> list[str]:
        if key not in data:
            if required:
                raise self.fail(f"[{section}] needs {key!r}", section)
            return []
        value = data[key]
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise self.fail(f"{key!r} must be a list of strings, got {value!r}", section, key)
        if not value:
            raise self.fail(f"{key!r} is empty: the sweep would have no cells", section, key)
        dup = sorted({v for v in value if value.count(v) > 1})
        if dup:
            raise self.fail(f"{key!r} lists {dup[0]!r} twice", section, key, dup[0])
        return value

    def integers(self, data: dict[str, Any], section: str, key: str, *, low: int) -> list[int]:
        if key not in data:
            raise self.fail(f"[{section}] needs {key!r}", section)
        value = data[key]
        if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            raise self.fail(f"{key!r} must be a list of whole numbers, got {value!r}", section, key)
        if not value:
            raise self.fail(f"{key!r} is empty: the sweep would have no cells", section, key)
        for v in value:
            if v < low:
                raise self.fail(f"{key!r} holds {v}: values must be >= {low}", section, key, v)
        dup = sorted({v for v in value if value.count(v) > 1})
        if dup:
            raise self.fail(f"{key!r} lists {dup[0]} twice", section, key, dup[0])
        return value

    def number(self, data: dict[str, Any], section: str, key: str, default: float | None, *, low: float = 0.0,
               open_low: bool = True, integer: bool = False) -> Any:
        if key not in data:
            return default
        v = data[key]
        ok = isinstance(v, int) if integer else isinstance(v, (int, float))
        if isinstance(v, bool) or not ok:
            kind = "a whole number" if integer else "a number"
            raise self.fail(f"{key!r} must be {kind}, got {v!r}", section, key)
        if v < low or (open_low and v == low):
            raise self.fail(f"{key!r} must be {'>' if open_low else '>='} {low:g}, got {v!r}", section, key)
        return v


def load_config(path: str | Path, *, check_rigs: bool = True) -> StudyConfig:
    """Read and check a study config; every mistake is a one-line :class:`ConfigError`.

    Parameters
    ----------
    path : str or Path
        The TOML file.
    check_rigs : bool, default=True
        Also load every actor rig and check that each marker count fits the
        candidate vertices of each layout method (the only check that reads
        the rigs).
    """
    path = Path(path)
    if tomllib is None:
        raise ConfigError("reading a study config on Python 3.10 needs the 'tomli' package (pip install tomli)")
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a UTF-8 text file") from None
    try:
        data = loads_toml(text, path)
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc)
        m = re.search(r"\(at line (\d+), column \d+\)", msg)
        line = m.group(1) if m else "1"
        reason = re.sub(r" ?\(at line.*", "", msg)
        raise ConfigError(f"{path}:{line}: not valid TOML ({reason})") from None
    ck = _Checker(path, text)
    base = path.resolve().parent
    ck.known(data, None, _SECTIONS[None])
    if "study" not in data:
        raise ck.fail("no [study] table (it names the actors, takes and seeds)")
    st = ck.table(data["study"], "study")
    ck.known(st, "study", _SECTIONS["study"])
    sample_vertices = ck.number(st, "study", "sample_vertices", 3000, low=800, open_low=False, integer=True)
    if sample_vertices > MAX_SAMPLE_VERTICES:
        raise ck.fail(f"'sample_vertices' must be at most {MAX_SAMPLE_VERTICES}, got {sample_vertices}", "study",
                      "sample_vertices")
    actors = [_source(ck, base, s, "actors", "sample") for s in ck.strings(st, "study", "actors")]
    takes = [_source(ck, base, s, "takes", "performance") for s in ck.strings(st, "study", "takes")]
    seeds = _seeds(ck, st)
    rate = ck.number(st, "study", "rate", None)
    take_seconds = float(ck.number(st, "study", "take_seconds", 20.0))
    take_fps = float(ck.number(st, "study", "take_fps", 30.0))
    _check_length(ck, "study", "take_seconds", take_seconds, take_fps, "take")
    solve_with = st.get("solve_with", "auto")
    if solve_with not in SOLVE_WITH:
        raise ck.fail(f"'solve_with' must be one of {', '.join(SOLVE_WITH)}, got {solve_with!r}", "study", "solve_with")
    region = st.get("evaluate_region", "face")
    if region is not None and not isinstance(region, str):
        raise ck.fail(f"'evaluate_region' must be a rig region name, got {region!r}", "study", "evaluate_region")
    name = st.get("name", path.stem)
    if not isinstance(name, str):
        raise ck.fail(f"'name' must be a string, got {name!r}", "study", "name")

    model_rigs = _model_rigs(ck, base, st)
    rom = _rom(ck, base, data.get("rom", {}))
    layouts = _layouts(ck, data)
    trained_on = _trained_on(ck, data["layouts"], len(actors))
    solvers, training_jitter = _solvers(ck, data)
    noise, noise_text, noise_fixed = _noise(ck, data)
    if solve_with == "auto":
        needs = any(n in NEEDS_SESSION for c in noise for n in c.names())
        solve_with = "session" if needs else "direct"
    session = _session(ck, data.get("session", {}))
    if solve_with == "session" and any(r is not None for r in model_rigs):
        raise ck.fail("'model_rigs' solves each take with the model rig's neutral put in place of the actor's, on "
                      "the direct path; it cannot be combined with noise that needs the session (head motion, "
                      "gaps, dropouts, swaps) or solve_with = \"session\"", "study", "model_rigs")
    scheduler = None
    if "cluster" in data:
        cl = ck.table(data["cluster"], "cluster")
        ck.known(cl, "cluster", _SECTIONS["cluster"])
        scheduler = cl.get("scheduler")
        if not isinstance(scheduler, str) or not scheduler:
            raise ck.fail(f"'scheduler' must be a Dask scheduler address (\"tcp://host:8786\") or \"local\", got {scheduler!r}",
                          "cluster", "scheduler")
    n_cells = (len(actors) * len(takes) * len(layouts) * len(solvers) * len(noise) * len(seeds) * len(trained_on)
               * len(model_rigs))
    if n_cells > MAX_CELLS:
        raise ck.fail(f"the sweep has {n_cells} cells; a study has at most {MAX_CELLS}", "study", "seeds")
    cfg = StudyConfig(path, name, actors, takes, rom, layouts, solvers, noise, seeds, rate, take_seconds, take_fps,
                      int(sample_vertices), solve_with, region, session, scheduler, text, noise_text, training_jitter,
                      noise_fixed, trained_on, model_rigs)
    if check_rigs:
        _check_rigs(ck, cfg)
    return cfg


def _source(ck: _Checker, base: Path, spec: str, key: str, generator: str) -> Source:
    kind, sep, seed = spec.partition(":")
    if sep and kind in ("sample", "performance"):
        if kind != generator:
            raise ck.fail(f"{key!r} entry {spec!r}: use {generator}:SEED here, or a file", "study", key, spec)
        if not seed.isdigit():
            raise ck.fail(f"{key!r} entry {spec!r}: the seed after '{generator}:' must be a whole number >= 0",
                          "study", key, spec)
        from ..sample import SAMPLE_VERSION

        tag = f"{generator}:{int(seed)}" + (f":v{SAMPLE_VERSION}" if generator == "sample" else "")
        return Source(spec, None, int(seed), tag)
    p = Path(spec)
    p = p if p.is_absolute() else base / p
    if not p.is_file():
        raise ck.fail(f"{key!r} entry {spec!r}: no such file ({p})", "study", key, spec)
    from .. import io

    try:
        io.find("rig" if key == "actors" else "curves", p)
    except MocapError as exc:
        raise ck.fail(f"{key!r} entry {spec!r}: {exc}", "study", key, spec) from None
    return Source(spec, p, None, f"file:{file_fingerprint(p)}")


def _model_rigs(ck: _Checker, base: Path, st: dict[str, Any]) -> list[Source | None]:
    """``model_rigs``: "self" (the actor's own rig) or rig files the models are trained on instead (the character)."""
    specs = ck.strings(st, "study", "model_rigs", required=False) or [OWN_RIG]
    return [None if s == OWN_RIG else _source(ck, base, s, "model_rigs", "sample") for s in specs]


def _trained_on(ck: _Checker, lt: dict[str, Any], n_actors: int) -> list[str]:
    """``[layouts] trained_on``: where each layout is chosen (:data:`TRAINED_ON`)."""
    values = ck.strings(lt, "layouts", "trained_on", required=False) or ["self"]
    for v in values:
        if v not in TRAINED_ON:
            raise ck.fail(f"'trained_on' must hold {', '.join(repr(t) for t in TRAINED_ON)}, got {v!r}",
                          "layouts", "trained_on", v)
    if "others" in values and n_actors < 2:
        raise ck.fail("trained_on = \"others\" chooses each actor's layout on the other actors: it needs at "
                      f"least 2 actors, {n_actors} given", "layouts", "trained_on", "others")
    return values


def _seeds(ck: _Checker, st: dict[str, Any]) -> list[int]:
    value = st.get("seeds", [0])
    if isinstance(value, int) and not isinstance(value, bool):
        if value < 1:
            raise ck.fail(f"'seeds' as a count must be >= 1, got {value}", "study", "seeds")
        if value > MAX_CELLS:
            raise ck.fail(f"'seeds' = {value}: a study has at most {MAX_CELLS} cells", "study", "seeds")
        return list(range(value))
    return ck.integers({"seeds": value}, "study", "seeds", low=0)


def _rom(ck: _Checker, base: Path, data: Any) -> RomSpec:
    data = ck.table(data, "rom")
    ck.known(data, "rom", _SECTIONS["rom"])
    seconds = float(ck.number(data, "rom", "seconds", 60.0))
    fps = float(ck.number(data, "rom", "fps", 30.0))
    seed = int(ck.number(data, "rom", "seed", 0, low=0, open_low=False, integer=True))
    if "file" in data:
        f = data["file"]
        if not isinstance(f, str):
            raise ck.fail(f"'file' must be a path, got {f!r}", "rom", "file")
        p = Path(f) if Path(f).is_absolute() else base / f
        if not p.is_file():
            raise ck.fail(f"ROM file {f!r}: no such file ({p})", "rom", "file")
        return RomSpec(seconds, fps, seed, p, f"file:{file_fingerprint(p)}")
    if seconds * fps < 2:
        raise ck.fail(f"a {seconds:g} s ROM at {fps:g} fps has fewer than 2 frames", "rom", "seconds")
    _check_length(ck, "rom", "seconds", seconds, fps, "ROM")
    return RomSpec(seconds, fps, seed)


def _layouts(ck: _Checker, data: dict[str, Any]) -> list[LayoutSpec]:
    from .. import registry

    if "layouts" not in data:
        raise ck.fail("no [layouts] table (methods and n_markers)")
    lt = ck.table(data["layouts"], "layouts")
    sets = _sets(ck, lt)
    if sets and "methods" not in lt:
        return sets
    methods = ck.strings(lt, "layouts", "methods")
    counts = ck.integers(lt, "layouts", "n_markers", low=1)
    installed = registry.names("mocaptools.layouts")
    for m in methods:
        aliased = isinstance(lt.get(m), dict) and "method" in lt[m]
        if m not in installed and not aliased:
            raise ck.fail(f"unknown layout method {m!r} (installed: {', '.join(installed)})", "layouts", "methods", m)
    tables: dict[str, dict[str, Any]] = {}
    for key, value in lt.items():
        if key in ("methods", "n_markers", "trained_on", "sets"):
            continue
        if not isinstance(value, dict):
            raise ck.fail(f"unknown key {key!r} in [layouts] (expected methods, n_markers, trained_on, or a "
                          "[layouts.METHOD] table)",
                          "layouts", key)
        if key not in methods:
            raise ck.fail(f"[layouts.{key}] sets parameters of {key!r}, which is not in 'methods'", f"layouts.{key}")
        tables[key] = dict(value)
    entries: dict[str, str] = {}
    for m in methods:
        entry = tables.get(m, {}).pop("method", m)
        if not isinstance(entry, str) or entry not in installed:
            where = ("layouts." + m, "method", entry) if entry != m else ("layouts", "methods", m)
            raise ck.fail(f"unknown layout method {entry!r} (installed: {', '.join(installed)})", *where)
        entries[m] = entry
    out = []
    for m in methods:
        params = tables.get(m, {})
        cls = _load(ck, "mocaptools.layouts", entries[m], "layouts", "methods")
        for k in counts:
            est = _construct(ck, cls, f"layouts.{m}", params, n_markers=k)
            out.append(LayoutSpec(m, k, _freeze_params(est, params, skip=("n_markers",)),
                                  entries[m] if entries[m] != m else ""))
    return sets + out


def _sets(ck: _Checker, lt: dict[str, Any]) -> list[LayoutSpec]:
    """``[layouts] sets``: bundled empirical sets, placed on each actor from its 68 landmarks (no marker count)."""
    from ..layout import empirical

    known = empirical.names()
    out = []
    for name in ck.strings(lt, "layouts", "sets", required=False) or []:
        if name not in known:
            raise ck.fail(f"unknown empirical set {name!r} (bundled: {', '.join(known)})", "layouts", "sets", name)
        out.append(LayoutSpec(name, empirical.definition(name).n_markers, (), EMPIRICAL))
    return out


def _solvers(ck: _Checker, data: dict[str, Any]) -> tuple[list[SolverSpec], float | str]:
    from .. import registry

    if "solvers" not in data:
        raise ck.fail("no [solvers] table (names = [\"ridge\"], ...)")
    sv = ck.table(data["solvers"], "solvers")
    names = ck.strings(sv, "solvers", "names")
    installed = registry.names("mocaptools.solvers")
    for n in names:
        if n not in installed:
            raise ck.fail(f"unknown solver {n!r} (installed: {', '.join(installed)})", "solvers", "names", n)
    for key, value in sv.items():
        if key in ("names", "training_jitter_mm"):
            continue
        if not isinstance(value, dict):
            raise ck.fail(f"unknown key {key!r} in [solvers] (expected names, training_jitter_mm, or a [solvers.NAME] table)",
                          "solvers", key)
        if key not in names:
            raise ck.fail(f"[solvers.{key}] sets parameters of {key!r}, which is not in 'names'", f"solvers.{key}")
    out = []
    for n in names:
        params = sv.get(n, {})
        cls = _load(ck, "mocaptools.solvers", n, "solvers", "names")
        est = _construct(ck, cls, f"solvers.{n}", params)
        if hasattr(est, "_parameter_constraints"):  # scikit-learn's check (a plugin without the table is checked at fit)
            try:
                est._validate_params()
            except (ValueError, TypeError, MocapError) as exc:
                key = _quoted_key(str(exc), params)
                raise ck.fail(f"solver {n!r}: {exc}", f"solvers.{n}", key) from None
        out.append(SolverSpec(n, _freeze_params(est, params)))
    from ..solve.params import TYPICAL_NOISE_MM

    if sv.get("training_jitter_mm") == MATCH_NOISE:
        return out, MATCH_NOISE
    jitter = float(ck.number(sv, "solvers", "training_jitter_mm", TYPICAL_NOISE_MM, open_low=False))
    return out, jitter


def _load(ck: _Checker, group: str, name: str, section: str, key: str) -> Any:
    from .. import registry

    try:
        return registry.get(group, name)
    except ConfigError as exc:
        raise ck.fail(str(exc), section, key, name) from None


def _construct(ck: _Checker, cls: Any, section: str, params: dict[str, Any], **fixed: Any) -> Any:
    """An estimator from config keywords: unknown names and bad values are refused at their line."""
    try:
        inspect.signature(cls).bind(**fixed, **params)
    except TypeError as exc:
        bad = [k for k in params if k not in inspect.signature(cls).parameters]
        key = bad[0] if bad else None
        allowed = [p for p in inspect.signature(cls).parameters if p not in fixed]
        what = f"unknown parameter {key!r}" if key else str(exc)
        raise ck.fail(f"{cls.__name__}: {what} (it takes: {', '.join(allowed)})", section, key) from None
    try:
        est = cls(**fixed, **params)
        check = getattr(est, "_validate", None)
        if callable(check):
            check()
    except (ValueError, TypeError, MocapError) as exc:
        key = _quoted_key(str(exc), params)
        raise ck.fail(f"{exc}", section, key) from None
    return est


def _quoted_key(message: str, params: dict[str, Any]) -> str | None:
    for m in re.finditer(r"'([A-Za-z_][\w]*)'", message):
        if m.group(1) in params:
            return m.group(1)
    return None


def _freeze_params(est: Any, given: dict[str, Any], skip: tuple[str, ...] = ()) -> tuple[tuple[str, Any], ...]:
    """Every hyperparameter (defaults included), so that spelling a default changes no hash."""
    params = dict(est.get_params(deep=False)) if hasattr(est, "get_params") else dict(given)
    params.update(given)
    return tuple(sorted((k, _freeze(_plain(v))) for k, v in params.items() if k not in skip))


def _plain(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    if isinstance(v, list):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v


def _noise(ck: _Checker, data: dict[str, Any]) -> tuple[list[NoiseCondition], list[str], list[str]]:
    """The noise conditions (levels of all tables crossed), a description of each table, and of its fixed part."""
    from ..simulate.noise import from_settings

    entries = data.get("noise", [])
    if isinstance(entries, dict):
        raise ck.fail("noise models are [[noise]] tables (double brackets), one per model", "noise")
    if not isinstance(entries, list):
        raise ck.fail("'noise' must be a list of [[noise]] tables", None, "noise")
    per_entry: list[list[tuple[str, tuple[tuple[str, float], ...]]]] = []
    descriptions: list[str] = []
    fixed_parts: list[str] = []
    for i, entry in enumerate(entries):
        if not isinstance(entry, dict):
            raise ck.fail("each noise entry must be a [[noise]] table", "noise", None, None, i)
        name = entry.get("name")
        if not isinstance(name, str):
            raise ck.fail("a [[noise]] table needs name = \"jitter\" (or drift, misplacement, gaps, head...)",
                          "noise", None, None, i)
        levels = entry.get("levels", {})
        if not isinstance(levels, dict):
            raise ck.fail("'levels' must be a table: levels.sigma_mm = [0.0, 1.0]", "noise", "levels", None, i)
        fixed = {k: v for k, v in entry.items() if k not in ("name", "levels")}
        for k, vals in levels.items():
            if not isinstance(vals, list):
                raise ck.fail(f"levels.{k} must be a list of values, got {vals!r}", "noise", k, None, i)
            if not vals:
                raise ck.fail(f"levels.{k} is empty: the sweep would have no cells", "noise", k, None, i)
            if k in fixed:
                raise ck.fail(f"{k!r} is both fixed and swept in this [[noise]] table", "noise", k, None, i)
            for v in vals:
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    raise ck.fail(f"levels.{k} must hold numbers, got {v!r}", "noise", k, v, i)
                if v < 0:
                    raise ck.fail(f"negative noise: levels.{k} holds {v!r} for {name!r} (values must be >= 0)",
                                  "noise", k, v, i)
            dup = sorted({v for v in vals if vals.count(v) > 1})
            if dup:
                raise ck.fail(f"levels.{k} lists {dup[0]} twice", "noise", k, dup[0], i)
        keys = list(levels)
        combos = []
        for values in itertools.product(*(levels[k] for k in keys)):
            settings = {"name": name, **fixed, **dict(zip(keys, values))}
            try:
                model = from_settings(settings)
            except ConfigError as exc:
                key = _quoted_key(str(exc), {**fixed, **levels}) or ("name" if "unknown" in str(exc) else None)
                value = name if key == "name" else None
                raise ck.fail(f"noise {name!r}: {exc}", "noise", key, value, i) from None
            canon = json.dumps(model.settings() if hasattr(model, "settings") else settings, sort_keys=True,
                               default=json_default)
            combos.append((canon, tuple((f"{name}.{k}", float(v)) for k, v in zip(keys, values))))
        per_entry.append(combos)
        parts = [factor_text(f"{name}.{k}", v) if isinstance(v, (int, float)) and not isinstance(v, bool)
                 else f"{name} {k}={v}" for k, v in fixed.items()]
        fixed_parts.append(", ".join(parts) if parts or keys else f"{name} (defaults)")
        parts += [f"{factor_axis(f'{name}.{k}')} swept" for k in keys]
        descriptions.append(", ".join(parts) if parts else f"{name} (defaults)")
    conditions = []
    for combo in itertools.product(*per_entry):
        models = tuple(c[0] for c in combo)
        factors = tuple(f for c in combo for f in c[1])
        conditions.append(NoiseCondition(models, factors))
    return conditions or [NoiseCondition(())], descriptions, [f for f in fixed_parts if f]


def _session(ck: _Checker, data: Any) -> dict[str, Any]:
    from dataclasses import fields

    from ..session import SessionOptions

    data = ck.table(data, "session")
    allowed = tuple(f.name for f in fields(SessionOptions))
    ck.known(data, "session", allowed)
    try:
        SessionOptions(**data).check(1e9)
    except (ConfigError, TypeError) as exc:
        key = _quoted_key(str(exc), data) or next(iter(data), None)
        raise ck.fail(f"[session]: {exc}", "session", key) from None
    return dict(data)


def _check_length(ck: _Checker, section: str, key: str, seconds: float, fps: float, what: str) -> None:
    """A synthetic take or ROM no longer than :data:`mocaptools.synth.MAX_FRAMES`, refused before it is built."""
    from ..synth import MAX_FRAMES

    if seconds * fps > MAX_FRAMES:
        raise ck.fail(f"a {seconds:g} s {what} at {fps:g} fps is {seconds * fps:.0f} frames; synthetic takes are at "
                      f"most {MAX_FRAMES} frames", section, key)


def _check_shared_mesh(ck: _Checker, cfg: StudyConfig) -> None:
    """A layout chosen on other actors, or a model of another rig, needs one mesh and one shape set for all."""
    from .inputs import load_actor

    cross = [a for a in cfg.model_rigs if a is not None]
    if not cross and cfg.trained_on == ["self"]:
        return
    key = "model_rigs" if cross else "trained_on"
    section = "study" if cross else "layouts"
    rigs = []
    for src in [*cfg.actors, *cross]:
        try:
            rigs.append((src, load_actor(src, cfg.sample_vertices)))
        except MocapError as exc:
            raise ck.fail(f"rig {src.spec!r}: {exc}", "study", "model_rigs" if src in cross else "actors",
                          src.spec) from None
    (s0, r0) = rigs[0]
    for src, r in rigs[1:]:
        same = r.n_vertices == r0.n_vertices and r.n_triangles == r0.n_triangles
        if not same or not np.array_equal(r.triangles, r0.triangles):
            raise ck.fail(f"{key}: {src.spec!r} ({r.n_vertices} vertices) and {s0.spec!r} ({r0.n_vertices}) do not "
                          "share one mesh: a layout moves between rigs by triangle and barycentric coordinates",
                          section, key)
        if list(r.shape_names) != list(r0.shape_names):
            raise ck.fail(f"{key}: {src.spec!r} and {s0.spec!r} have different blendshapes (the weights a model "
                          "solves must mean the same on both)", section, key)


def _check_rigs(ck: _Checker, cfg: StudyConfig) -> None:
    """Each actor's rig, ROM and takes can be made; marker counts fit its candidate vertices; the region exists."""
    from ..layout.constraints import candidate_vertices
    from .inputs import load_actor, load_rom, load_take

    _check_shared_mesh(ck, cfg)
    for actor in cfg.actors:
        try:
            rig = load_actor(actor, cfg.sample_vertices)
        except MocapError as exc:
            raise ck.fail(f"actor {actor.spec!r}: {exc}", "study", "actors", actor.spec) from None
        try:
            load_rom(cfg, rig)
        except MocapError as exc:
            raise ck.fail(f"ROM for actor {actor.spec!r}: {exc}", "rom", "file" if cfg.rom.path else "seconds") from None
        for take in cfg.takes:
            try:
                load_take(cfg, take, rig)
            except MocapError as exc:
                raise ck.fail(f"take {take.spec!r} for actor {actor.spec!r}: {exc}", "study", "takes", take.spec) from None
        if cfg.evaluate_region is not None and cfg.evaluate_region not in rig.regions:
            raise ck.fail(f"actor {actor.spec!r} has no region {cfg.evaluate_region!r} to evaluate on "
                          f"(it has: {', '.join(sorted(rig.regions)) or 'none'})", "study", "evaluate_region")
        seen: dict[tuple[Any, ...], int] = {}
        for spec in cfg.layouts:
            if spec.entry == EMPIRICAL:
                if len(rig.landmarks.get("multipie68", ())) != 68:
                    raise ck.fail(f"empirical set {spec.method!r}: actor {actor.spec!r} has no 68 'multipie68' "
                                  "landmarks to place it from", "layouts", "sets", spec.method)
                continue
            p = spec.kwargs()
            region = p.get("region", "face")
            exclude = tuple(p.get("exclude", ()) or ())
            threshold = p.get("move_threshold_mm", 1.0)
            key = (region, exclude, threshold)
            if key not in seen:
                try:
                    seen[key] = int(candidate_vertices([rig], region=region, exclude=list(exclude),
                                                       move_threshold_mm=threshold).size)
                except MocapError as exc:
                    raise ck.fail(f"layout {spec.method!r} on actor {actor.spec!r}: {exc}", f"layouts.{spec.method}") from None
            n_stab = len(p.get("stabilisation", ()) or ())
            if spec.n_markers - n_stab > seen[key]:
                raise ck.fail(
                    f"impossible sweep: {spec.n_markers} markers for {spec.method!r} but actor {actor.spec!r} has only "
                    f"{seen[key]} candidate vertices (region {region!r}, moving > {threshold} mm, outside "
                    f"{', '.join(exclude) or 'no zone'})", "layouts", "n_markers", spec.n_markers)
            if spec.n_markers <= n_stab:
                raise ck.fail(f"impossible sweep: {spec.n_markers} markers cannot hold {n_stab} stabilisation markers "
                              "and an expression marker", "layouts", "n_markers", spec.n_markers)


__all__ = ["Cell", "LayoutSpec", "Locator", "factor_axis", "factor_text", "NoiseCondition", "RomSpec", "Source", "SolverSpec", "StudyConfig",
           "load_config", "stable_hash"]
