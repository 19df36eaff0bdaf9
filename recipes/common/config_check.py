"""Checking a recipe's whole config before any work, and the stored config of each step.

Two guards, both run at the very start of a recipe, before anything is built or written:

* :func:`validate_config` checks every key of the config against a declarative
  :class:`Schema` (one :class:`Rule` per dotted key, plus :class:`CrossRule` for keys that
  constrain each other) and raises one :class:`ConfigError` naming every bad key, its value
  and the accepted values;
* :func:`check_stored_config` keeps, in ``<run_dir>/<step>/config.yaml``, the values a step's
  results depend on, and refuses a rerun in the same ``run_dir`` with other values unless
  ``resume="force"``.

The recipes' schemas and the keys each step stores are in :mod:`recipes.common.config_schemas`.
"""

from __future__ import annotations

import math
import os
import re
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from recipes.common.checkpoint import DamagedRunError, write_text_atomic

__all__ = [
    "RESUME_MODES",
    "ConfigError",
    "CrossRule",
    "Rule",
    "Schema",
    "boolean",
    "check_stored_config",
    "integer",
    "int_list",
    "one_of",
    "optional",
    "real",
    "real_list",
    "string",
    "string_list",
    "torch_device",
    "validate_config",
]

#: ``resume``'s values: ``"auto"`` refuses a changed config, ``"force"`` goes on with it.
RESUME_MODES = ("auto", "force")
#: the stored config's file name, in each step's folder.
STORED_NAME = "config.yaml"
# the stored config's last line: a file cut short lacks it
_END_LINE = "# end of the stored config\n"
# sections of a config that are never validated nor compared: hydra's own settings
IGNORED_SECTIONS = ("hydra",)


class ConfigError(ValueError):
    """A recipe's config is refused: bad values, or values that differ from a run's stored ones.

    The message lists every offending key; nothing has run when it is raised.
    """


# -- rules -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Rule:
    """The accepted values of one config key: a test, and how to say what it accepts.

    Args:
        accepts (callable): ``accepts(value) -> bool``, on the resolved plain value (lists
            as Python lists).
        description (str): what is accepted, completing "must be ...", e.g. ``"an int >= 1"``.

    Examples:
        >>> rule = integer(minimum=1)
        >>> rule.accepts(3), rule.accepts(0), rule.accepts(True), rule.description
        (True, False, False, 'an int >= 1')
    """

    accepts: Callable[[Any], bool]
    description: str


@dataclass(frozen=True)
class CrossRule:
    """A constraint between keys, checked once each of them passed its own :class:`Rule`.

    Args:
        keys (tuple of str): the dotted keys, in the order ``accepts`` takes them.
        accepts (callable): ``accepts(*values) -> bool``.
        description (str): the requirement, e.g. ``"frames_per_batch must be <= total_frames"``.
    """

    keys: tuple[str, ...]
    accepts: Callable[..., bool]
    description: str


@dataclass(frozen=True)
class Schema:
    """A recipe's config, declared: a :class:`Rule` per dotted key, and the cross-key rules.

    A key may hold ``*`` for one whole segment (``"baselines.*.enabled"``): it then matches
    any name there and is not required. Every other key of the schema must be in the config,
    and every key of the config (but the ``hydra`` section) must be in the schema.

    Args:
        rules (mapping): dotted key -> :class:`Rule`.
        cross (sequence of CrossRule): the constraints between keys. Default none.
    """

    rules: Mapping[str, Rule]
    cross: Sequence[CrossRule] = field(default=())


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_real(value) -> bool:
    return (_is_int(value) or isinstance(value, float)) and math.isfinite(value)


def integer(minimum: int | None = None) -> Rule:
    """An int (not a bool), ``>= minimum`` if given."""
    words = "an int" if minimum is None else f"an int >= {minimum}"
    return Rule(lambda v: _is_int(v) and (minimum is None or v >= minimum), words)


def real(
    low: float | None = None,
    high: float | None = None,
    *,
    low_open: bool = False,
    high_open: bool = False,
) -> Rule:
    """A finite real (an int is accepted too) in the interval from ``low`` to ``high``.

    ``low_open``/``high_open`` exclude the bound: ``real(0, low_open=True)`` is ``> 0``.
    """

    def accepts(v) -> bool:
        if not _is_real(v):
            return False
        if low is not None and (v <= low if low_open else v < low):
            return False
        return high is None or (v < high if high_open else v <= high)

    if low is not None and high is not None:
        words = f"a real in {'(' if low_open else '['}{low}, {high}{')' if high_open else ']'}"
    elif low is not None:
        words = f"a real {'>' if low_open else '>='} {low}"
    elif high is not None:
        words = f"a real {'<' if high_open else '<='} {high}"
    else:
        words = "a finite real"
    return Rule(accepts, words)


def boolean() -> Rule:
    """``true`` or ``false`` (not 0/1)."""
    return Rule(lambda v: isinstance(v, bool), "true or false")


def one_of(*values) -> Rule:
    """One of ``values`` (compared with ``==``, so ``None`` may be one)."""
    return Rule(lambda v: any(v == x and type(v) is type(x) for x in values), _choices(values))


def _choices(values) -> str:
    return "one of " + ", ".join("null" if v is None else repr(v) for v in values)


def string(*, nonempty: bool = True) -> Rule:
    """A string, non-empty unless ``nonempty=False``."""
    words = "a non-empty string" if nonempty else "a string"
    return Rule(lambda v: isinstance(v, str) and (bool(v) or not nonempty), words)


def string_list() -> Rule:
    """A list of strings (possibly empty)."""
    return Rule(
        lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v), "a list of strings"
    )


def int_list(minimum: int = 1, *, nonempty: bool = False) -> Rule:
    """A list of ints ``>= minimum``; empty unless ``nonempty`` (a linear net has no hidden
    layers)."""

    def accepts(v) -> bool:
        return (
            isinstance(v, list)
            and (bool(v) or not nonempty)
            and all(_is_int(x) and x >= minimum for x in v)
        )

    words = f"a {'non-empty ' if nonempty else ''}list of ints >= {minimum}"
    if not nonempty:
        words += " (possibly empty)"
    return Rule(accepts, words)


def real_list(low: float | None = None, *, low_open: bool = False, nonempty: bool = False) -> Rule:
    """A list of finite reals ``>= low`` (``> low`` with ``low_open``); empty unless
    ``nonempty``."""
    item = real(low, low_open=low_open)

    def accepts(v) -> bool:
        return isinstance(v, list) and (bool(v) or not nonempty) and all(map(item.accepts, v))

    # "a real > 0" -> "a non-empty list of reals > 0"
    words = item.description.replace("a real", "reals").replace("a finite real", "finite reals")
    return Rule(accepts, f"a {'non-empty ' if nonempty else ''}list of {words}")


def angle_list() -> Rule:
    """A list of distinct, nonzero angles in degrees, each in ``(-180, 180]``; possibly empty."""
    item = real(-180, 180, low_open=True)

    def accepts(v) -> bool:
        return (
            isinstance(v, list)
            and all(map(item.accepts, v))
            and all(x != 0 for x in v)
            and len(set(v)) == len(v)
        )

    return Rule(accepts, "a list of distinct, nonzero degrees in (-180, 180] (possibly empty)")


def optional(rule: Rule) -> Rule:
    """``null`` (Python ``None``) or what ``rule`` accepts."""
    return Rule(lambda v: v is None or rule.accepts(v), f"null or {rule.description}")


def torch_device() -> Rule:
    """``null`` (the default device) or a string that :class:`torch.device` parses."""

    def accepts(v) -> bool:
        if v is None:
            return True
        if not isinstance(v, str):
            return False
        try:
            torch.device(v)
        except (RuntimeError, ValueError):
            return False
        return True

    return Rule(accepts, "null or a torch device such as 'cpu' or 'cuda:0'")


# -- validation ------------------------------------------------------------------------------
_ABSENT = object()  # a key that one of two compared configs lacks


def _show(value) -> str:
    if value is _ABSENT:
        return "(absent)"
    return "null" if value is None else repr(value)


def _flatten(tree: Mapping, prefix: str = "") -> dict[str, Any]:
    """``tree``'s leaves by dotted key, in order (lists and empty sections are leaves)."""
    flat: dict[str, Any] = {}
    for name, value in tree.items():
        key = f"{prefix}{name}"
        if isinstance(value, Mapping) and value:
            flat.update(_flatten(value, key + "."))
        else:
            flat[key] = value
    return flat


def _plain(value):
    """A resolved config node as plain Python (lists, dicts, scalars)."""
    if OmegaConf.is_config(value):
        return OmegaConf.to_container(value, resolve=True)
    return value


def _pattern(key: str) -> re.Pattern:
    return re.compile(r"\.".join("[^.]+" if s == "*" else re.escape(s) for s in key.split(".")))


def validate_config(cfg: DictConfig, schema: Schema, *, recipe: str) -> None:
    """Checks every key of ``cfg`` against ``schema``; raises one error naming all bad keys.

    Each key is resolved (``${...}`` interpolations included) and tested by its
    :class:`Rule`; keys the schema lacks (a misspelt ``+key=...``), keys the config lacks
    and values that do not resolve are errors too. The :class:`CrossRule` constraints are
    tested on the keys that passed their own rules. The ``hydra`` section is left alone.

    Args:
        cfg (DictConfig): the composed config, e.g. the one ``@hydra.main`` gives.
        schema (Schema): the recipe's schema.

    Keyword Args:
        recipe (str): the recipe's name, for the message.

    Raises:
        ConfigError: one line per bad key, ``key=value: must be <accepted values>``.

    Examples:
        >>> from omegaconf import OmegaConf
        >>> schema = Schema(
        ...     {"planner.num_candidates": integer(minimum=1),
        ...      "planner.proposal": one_of("free", "uniform")}
        ... )
        >>> validate_config(OmegaConf.create(
        ...     {"planner": {"num_candidates": 8, "proposal": "free"}}), schema, recipe="demo")
        >>> cfg = OmegaConf.create({"planner": {"num_candidates": -5, "proposal": "bogus"}})
        >>> try:
        ...     validate_config(cfg, schema, recipe="demo")
        ... except ConfigError as err:
        ...     print(err)
        demo: 2 bad config keys (nothing has run):
          planner.num_candidates=-5: must be an int >= 1
          planner.proposal='bogus': must be one of 'free', 'uniform'
    """
    tree = OmegaConf.to_container(cfg, resolve=False)
    # unresolved: an interpolation that fails is reported below, with its key
    present = [k for k in _flatten(tree) if k.split(".", 1)[0] not in IGNORED_SECTIONS]
    patterns = [(key, _pattern(key), rule) for key, rule in schema.rules.items()]
    problems: list[str] = []
    values: dict[str, Any] = {}  # the keys that passed their rule
    for key in present:
        rule = next((r for _, p, r in patterns if p.fullmatch(key)), None)
        if rule is None:
            problems.append(f"{key}: unknown key (the {recipe} recipe does not read it)")
            continue
        try:
            value = _plain(OmegaConf.select(cfg, key, throw_on_missing=True))
        except Exception as err:  # omegaconf's resolution and missing-value errors
            problems.append(f"{key}: cannot be read ({type(err).__name__}: {err})")
            continue
        if rule.accepts(value):
            values[key] = value
        else:
            problems.append(f"{key}={_show(value)}: must be {rule.description}")
    for key in schema.rules:
        if "*" not in key and key not in present:
            problems.append(f"{key}: missing (must be {schema.rules[key].description})")
    for cross in schema.cross:
        if all(k in values for k in cross.keys) and not cross.accepts(
            *(values[k] for k in cross.keys)
        ):
            shown = ", ".join(f"{k}={_show(values[k])}" for k in cross.keys)
            problems.append(f"{shown}: {cross.description}")
    if problems:
        count = f"{len(problems)} bad config key{'s' if len(problems) > 1 else ''}"
        raise ConfigError(f"{recipe}: {count} (nothing has run):\n  " + "\n  ".join(problems))


# -- stored config ---------------------------------------------------------------------------
def _snapshot(cfg: DictConfig, keys: Sequence[str]) -> dict[str, Any]:
    """The resolved values of ``keys`` (whole sections or single keys), flattened to leaves."""
    flat: dict[str, Any] = {}
    for key in keys:
        value = _plain(OmegaConf.select(cfg, key, throw_on_missing=True))
        flat.update(_flatten(value, key + ".") if isinstance(value, Mapping) else {key: value})
    return flat


def _nested(flat: Mapping[str, Any]) -> DictConfig:
    conf = OmegaConf.create({})
    for key, value in flat.items():
        OmegaConf.update(conf, key, value, force_add=True)
    return conf


def _read_stored(path: Path) -> dict[str, Any] | None:
    """The flattened stored config at ``path``, ``None`` if there is none; a damaged one
    (unparsable, or cut short: its end line is missing) is a
    :class:`~recipes.common.checkpoint.DamagedRunError`."""
    if not path.exists():
        return None
    fix = "To go on, use a new run_dir, or resume=force to store the current config in its place."
    try:
        text = path.read_text()
        tree = OmegaConf.to_container(OmegaConf.create(text), resolve=True)
    except Exception as err:  # yaml, omegaconf or decoding errors: all unusable
        raise DamagedRunError(
            f"{path}: the stored config cannot be read ({type(err).__name__}: {err}). {fix}"
        ) from err
    if not text.endswith(_END_LINE) or not isinstance(tree, dict):
        raise DamagedRunError(f"{path}: the stored config is cut short or damaged. {fix}")
    return _flatten(tree)


def _started(step_dir: Path) -> bool:
    """Whether the step left anything besides its stored config (a checkpoint, data,
    artifacts): only then do its stored values bind a rerun."""
    if not step_dir.is_dir():
        return False
    return any(not p.name.startswith(STORED_NAME) for p in step_dir.iterdir())


def _write_stored(path: Path, step: str, flat: Mapping[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    header = (
        f"# The config values {step}'s results depend on, stored when it started. A rerun in\n"
        "# this run_dir with other values refuses to start unless resume=force.\n"
    )
    write_text_atomic(path, header + OmegaConf.to_yaml(_nested(flat)) + _END_LINE)


def check_stored_config(
    run_dir: str | os.PathLike,
    cfg: DictConfig,
    steps: Mapping[str, Sequence[str]],
    *,
    resume: str = "auto",
    store: str | None = None,
    added: Mapping[str, Any] | None = None,
) -> None:
    """Compares ``cfg`` with the config stored by each step of ``steps`` in ``run_dir``.

    For every ``step -> keys`` of ``steps``, the resolved values of ``keys`` (whole sections
    such as ``"planner"`` or single keys such as ``"network.hidden_sizes"``) are compared with
    ``<run_dir>/<step>/config.yaml``. A step binds a rerun only once it has started (its
    folder holds something besides that file); one that has not started, or has no stored
    config, is never refused. With any difference, ``resume="auto"`` raises one
    :class:`ConfigError` naming every differing key (``old -> new``) of every step;
    ``resume="force"`` warns with the same list and goes on.

    Then, if ``store`` names a step of ``steps``, its values are written (atomically: to a
    temporary file, then renamed) unless they are already there, so that a forced change
    becomes the step's stored config. A finished step (``done.json``) keeps its stored
    config, even forced: it is skipped, so its results stay those of the stored values.

    Args:
        run_dir (path): the run's folder.
        cfg (DictConfig): the current config.
        steps (mapping): step name -> the keys its results depend on.

    Keyword Args:
        resume (str): one of :data:`RESUME_MODES`. Default ``"auto"``.
        store (str, optional): the step that starts now, whose config is stored.
        added (mapping, optional): keys introduced after runs were made, each with the value
            that does what the code did before it existed: a stored config that lacks such a
            key reads as holding that value, so that a new option, off by default, does not
            refuse the runs made before it.

    Examples:
        >>> import tempfile, warnings
        >>> from pathlib import Path
        >>> from omegaconf import OmegaConf
        >>> run_dir = Path(tempfile.mkdtemp())
        >>> cfg = OmegaConf.create({"seed": 0, "collector": {"total_frames": 400}})
        >>> steps = {"step1_free": ["seed", "collector"]}
        >>> check_stored_config(run_dir, cfg, steps, store="step1_free")
        >>> (run_dir / "step1_free" / "checkpoint.pt").touch()  # the step has started
        >>> cfg.collector.total_frames = 800
        >>> try:
        ...     check_stored_config(run_dir, cfg, steps, store="step1_free")
        ... except ConfigError as err:
        ...     print(str(err).splitlines()[1])
          step1_free: collector.total_frames: 400 -> 800
        >>> with warnings.catch_warnings(record=True):
        ...     check_stored_config(run_dir, cfg, steps, resume="force", store="step1_free")
        >>> "800" in (run_dir / "step1_free" / "config.yaml").read_text()
        True
    """
    if resume not in RESUME_MODES:
        raise ValueError(f"resume must be {_choices(RESUME_MODES)}, got {resume!r}.")
    if store is not None and store not in steps:
        raise ValueError(f"store must be None or one of the steps {sorted(steps)}, got {store!r}.")
    run_dir = Path(run_dir)
    current = {step: _snapshot(cfg, keys) for step, keys in steps.items()}
    changed: dict[str, list[str]] = {}
    stored: dict[str, dict[str, Any] | None] = {}  # of the started steps
    for step, new in current.items():
        path = run_dir / step / STORED_NAME
        if not _started(path.parent):
            continue
        try:
            old = stored[step] = _read_stored(path)
        except DamagedRunError as err:
            if resume != "force":
                raise
            stored[step] = None
            changed[step] = [f"(replaced) {err}"]
            continue
        if old is None:  # a run from before stored configs: nothing to compare with
            continue
        old = {**{k: v for k, v in (added or {}).items() if k in new}, **old}
        lines = [
            f"{key}: {_show(old.get(key, _ABSENT))} -> {_show(new.get(key, _ABSENT))}"
            for key in sorted(old.keys() | new.keys())
            if key not in old or key not in new or old[key] != new[key]
        ]
        if lines:
            changed[step] = lines
    if changed:
        listing = "\n".join(f"  {step}: {line}" for step in changed for line in changed[step])
        if resume != "force":
            raise ConfigError(
                f"{run_dir} was made with other values of keys its results depend on "
                f"(nothing has run):\n{listing}\nUse a new run_dir for the new values, or "
                "add resume=force to go on in this run_dir with them."
            )
        warnings.warn(
            f"resume=force: going on in {run_dir} with changed values (a finished step is "
            f"skipped and keeps the results of its stored values):\n{listing}",
            UserWarning,
            stacklevel=2,
        )
    if store is not None:
        path = run_dir / store / STORED_NAME
        finished = (path.parent / "done.json").exists()  # StepArtifacts' completion mark
        previous = stored.get(store)
        if previous != current[store] and not (finished and previous is not None):
            _write_stored(path, store, current[store])
