"""`EvalConfig`: the settings of one evaluation run, read from JSON and changed by `--set KEY=VALUE` overrides.

A config file is a JSON object of `EvalConfig`'s fields (any subset; `task` is required). An override names a
dotted key of that object (`fit.stitch.n_samples`) and gives its value as text: JSON (numbers, true/false, null,
lists, objects) or else the plain string, converted to the type of the value it replaces (`parse_value`). Every
key along the path must exist, except a new fit keyword under `fit.<estimator>`, a GuidanceConfig field under
`fit.<estimator>.guidance`, and `fit.<estimator>` itself for a known estimator. A bad key or value is a
ValueError naming it.

The dict functions (`DEFAULTS`, `load_config`, `merge_config`, `validate_config`, `apply_override`) are the same
schema and grammar for callers that keep the config as a plain dict.
"""

from __future__ import annotations

import copy
import dataclasses
import json

from stitch_jax import paths
from stitch_jax.estimators import ESTIMATORS

ESTIMATOR_NAMES = tuple(ESTIMATORS)
"""Every estimator the runner knows, in table order (`stitch_jax.estimators.ESTIMATORS`)."""

RUN_KEYS = ("task", "seed", "trials", "top_k", "dataset_transitions", "dataset_seed")
"""Settings shared by every estimator of a run: a resumed run must match them."""


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


@dataclasses.dataclass(frozen=True, kw_only=True)
class FigureSettings:
    """Figures drawn per estimator: `rollout_samples` generated and real rollouts of the best target (0: no
    rollout figure) and the state dimensions `rollout_dims` of its rows."""

    rollout_samples: int = 4
    rollout_dims: tuple[int, ...] = (0, 1, 2)

    def __post_init__(self):
        if not _is_int(self.rollout_samples) or self.rollout_samples < 0:
            raise ValueError(f"figures.rollout_samples must be an int >= 0, got {self.rollout_samples!r}")
        dims = self.rollout_dims
        if not isinstance(dims, (list, tuple)) or not all(_is_int(d) and d >= 0 for d in dims):
            raise ValueError(f"figures.rollout_dims must be a list of state indices, got {dims!r}")
        object.__setattr__(self, "rollout_dims", tuple(dims))

    @classmethod
    def from_dict(cls, raw: dict) -> "FigureSettings":
        known = [f.name for f in dataclasses.fields(cls)]
        bad = sorted(set(raw) - set(known))
        if bad:
            raise ValueError(f"unknown figures key(s) {', '.join(map(repr, bad))}; known: {', '.join(known)}")
        return cls(**raw)

    def to_dict(self) -> dict:
        return {"rollout_samples": self.rollout_samples, "rollout_dims": list(self.rollout_dims)}


@dataclasses.dataclass(frozen=True, kw_only=True)
class EvalConfig:
    """One evaluation run: which suite, seeds, trials, dataset, estimators and their fit keywords.

    task: the suite (`load_suite(task, suite_root)`; suite_root None: the suites shipped in the package). seed:
    the run seed (estimator keys, not the dataset). trials: estimates per target and estimator. top_k: the regret@k
    of the metrics. dataset_transitions: the behavior dataset's size (None: the suite's recipe). dataset_seed: None
    for the suite's own dataset stream (the data every committed result used), an int k for another dataset of the
    same behavior policy (`runner.dataset_key`). estimators: names, in order. fit: {estimator: JSON fit keywords}
    (`runner.fit_keywords` turns `diffusion`, `guidance` and `sampler` into objects). figures: `FigureSettings`.
    jobs: estimators run at once, each in a worker process. keep_going: an estimator that fails is recorded and the
    run goes on.
    Invalid settings are a ValueError naming the key.
    """

    description: str = ""
    task: str
    suite_root: str | None = None
    seed: int = 0
    trials: int = 5
    top_k: int = 2
    dataset_transitions: int | None = None
    dataset_seed: int | None = None
    estimators: tuple[str, ...] = ESTIMATOR_NAMES
    fit: dict = dataclasses.field(default_factory=dict)
    figures: FigureSettings = dataclasses.field(default_factory=FigureSettings)
    jobs: int = 1
    keep_going: bool = False

    def __post_init__(self):
        if not isinstance(self.task, str) or not self.task:
            raise ValueError(f"eval config 'task' must name a suite (e.g. 'pendulum'), got {self.task!r}")
        for key in ("trials", "top_k", "jobs"):
            _positive_int(key, getattr(self, key))
        if not isinstance(self.keep_going, bool):
            raise ValueError(f"eval config 'keep_going' must be true or false, got {self.keep_going!r}")
        if not _is_int(self.seed):
            raise ValueError(f"eval config 'seed' must be an int, got {self.seed!r}")
        if self.dataset_transitions is not None:
            _positive_int("dataset_transitions", self.dataset_transitions)
        if self.dataset_seed is not None and (not _is_int(self.dataset_seed) or self.dataset_seed < 0):
            raise ValueError(f"eval config 'dataset_seed' must be null or an int >= 0, got {self.dataset_seed!r}")
        names = self.estimators
        if not isinstance(names, (list, tuple)) or not names or not all(isinstance(n, str) for n in names):
            raise ValueError(f"eval config 'estimators' must be a non-empty list of names, got {names!r}")
        if len(set(names)) != len(names):
            raise ValueError(f"eval config 'estimators' lists a name twice: {list(names)}")
        if not isinstance(self.fit, dict) or not all(isinstance(v, dict) for v in self.fit.values()):
            raise ValueError("eval config 'fit' must map estimator names to dicts of fit keywords")
        figures = self.figures
        if isinstance(figures, dict):
            figures = FigureSettings.from_dict(figures)
        elif not isinstance(figures, FigureSettings):
            raise ValueError(f"eval config 'figures' must be a dict of figure settings, got {figures!r}")
        object.__setattr__(self, "estimators", tuple(names))
        object.__setattr__(self, "fit", copy.deepcopy(self.fit))
        object.__setattr__(self, "figures", figures)
        for name in names:
            spec = self.fit.get(name, {}).get("diffusion")
            if isinstance(spec, str) and spec in ESTIMATOR_NAMES:
                if spec not in names or names.index(spec) > names.index(name):
                    raise ValueError(f"fit.{name}.diffusion = {spec!r} reuses the denoiser of estimator {spec!r}: "
                                     f"list {spec!r} before {name!r} in 'estimators'")
                if self.jobs > 1:
                    raise ValueError(f"fit.{name}.diffusion = {spec!r} reuses another estimator's denoiser, which "
                                     f"needs jobs 1 (got jobs {self.jobs})")

    # ------------------------------------------------------------------------------------------ reading, writing
    @classmethod
    def from_dict(cls, raw: dict) -> "EvalConfig":
        """The config of a dict of fields (missing ones take their defaults; an unknown key is a ValueError)."""
        if not isinstance(raw, dict):
            raise ValueError(f"an eval config must be a JSON object, got {type(raw).__name__}")
        known = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(raw) - set(known))
        if unknown:
            raise ValueError(f"unknown eval config key(s) {', '.join(map(repr, unknown))}; known: {', '.join(known)}")
        raw = copy.deepcopy(raw)
        if isinstance(raw.get("figures"), dict):
            raw["figures"] = FigureSettings.from_dict(raw["figures"])
        return cls(**{"task": None, **raw})

    @classmethod
    def load(cls, path) -> "EvalConfig":
        """The config in the JSON file `path` (`paths.resolve`: the user's file, else the shipped one)."""
        path = paths.resolve(path)
        with open(path) as f:
            raw = json.load(f)
        if not isinstance(raw, dict):
            raise ValueError(f"{path}: an eval config must be a JSON object, got {type(raw).__name__}")
        return cls.from_dict(raw)

    @classmethod
    def for_task(cls, task: str) -> "EvalConfig":
        """The shipped eval config of `task` (`paths.EVAL_CONFIGS/<task>.json`)."""
        path = paths.EVAL_CONFIGS / f"{task}.json"
        if not path.is_file():
            shipped = sorted(p.stem for p in paths.EVAL_CONFIGS.glob("*.json"))
            raise FileNotFoundError(f"no eval config for task {task!r} in {paths.EVAL_CONFIGS} (shipped: "
                                    f"{', '.join(shipped)})")
        return cls.load(path)

    def to_dict(self) -> dict:
        """The JSON form (results.json's `config`): every field, tuples as lists."""
        out = {}
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, FigureSettings):
                value = value.to_dict()
            elif isinstance(value, tuple):
                value = list(value)
            out[field.name] = copy.deepcopy(value)
        return out

    def replace(self, **changes) -> "EvalConfig":
        """A copy with fields replaced (validated again)."""
        return dataclasses.replace(self, **changes)

    # ------------------------------------------------------------------------------------------ overrides
    def override(self, dotted: str, text: str) -> "EvalConfig":
        """A copy with the nested key `dotted` ("fit.stitch.n_samples") set to `parse_value(text)` (see the
        module doc for which keys may be new)."""
        return EvalConfig.from_dict(_override_dict(self.to_dict(), dotted, text))

    def with_overrides(self, assignments) -> "EvalConfig":
        """A copy with each `"KEY=VALUE"` of `assignments` applied in order (`override`)."""
        config = self
        for text in assignments:
            config = config.override(*split_assignment(text))
        return config


def _positive_int(key: str, value) -> None:
    if not _is_int(value) or value < 1:
        raise ValueError(f"eval config {key!r} must be a positive int, got {value!r}")


def as_eval_config(config) -> EvalConfig:
    """`config` as an EvalConfig: an EvalConfig as it is, a dict of fields through `EvalConfig.from_dict`."""
    return config if isinstance(config, EvalConfig) else EvalConfig.from_dict(config)


def split_assignment(text: str) -> tuple[str, str]:
    """`KEY=VALUE` -> (dotted key, value text); ValueError without `=` or key."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise ValueError(f"--set expects KEY=VALUE (e.g. fit.stitch.n_samples=16), got {text!r}")
    return key.strip(), value


def parse_value(text: str, current=None):
    """`--set` value text as JSON (numbers, true/false, null, lists, dicts), else the plain string; converted to
    the type of `current` when there is one (int -> float allowed; over a str, a JSON string gives its text,
    `"reference"` and `reference` alike, anything else the plain text), else TypeError/ValueError."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        value = text
    if current is None or value is None:
        return value
    if isinstance(current, str):
        return value if isinstance(value, str) else text
    if isinstance(current, bool):
        if not isinstance(value, bool):
            raise ValueError(f"expected true or false, got {text!r}")
        return value
    if isinstance(current, float) and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if isinstance(current, int) and isinstance(value, int) and not isinstance(value, bool):
        return value
    if isinstance(current, (list, dict)) and isinstance(value, type(current)):
        return value
    raise ValueError(f"expected a {type(current).__name__} like {json.dumps(current)}, got {text!r}")


def _guidance_fields() -> set:
    from stitch_jax.diffusion.guidance import GuidanceConfig

    return {f.name for f in dataclasses.fields(GuidanceConfig)}


def _override_dict(config: dict, dotted: str, text: str) -> dict:
    """A copy of the JSON-form `config` with `dotted` set to `parse_value(text)` (not validated)."""
    parts = dotted.split(".")
    if not dotted or any(not p for p in parts):
        raise ValueError(f"--set key {dotted!r} must be dotted names like fit.stitch.n_samples")
    config = copy.deepcopy(config)
    node, where = config, []
    for i, part in enumerate(parts):
        last = i == len(parts) - 1
        if not isinstance(node, dict):
            raise ValueError(f"--set {dotted}: {'.'.join(where)} is a {type(node).__name__}, not a section")
        if part not in node:
            if where == ["fit"] and part in (ESTIMATOR_NAMES + tuple(config["estimators"])):
                node[part] = {}
            elif not (len(where) == 2 and where[0] == "fit" and last) and not (
                    last and len(where) == 3 and where[0] == "fit" and where[2] == "guidance"
                    and part in _guidance_fields()):
                section = ".".join(where) or "the top level"
                raise ValueError(f"--set {dotted}: unknown key {part!r} in {section}; known: "
                                 f"{', '.join(map(str, node)) or '(none)'}")
        if last:
            try:
                node[part] = parse_value(text, node.get(part))
            except ValueError as err:
                raise ValueError(f"--set {dotted}={text}: {err}") from None
        else:
            node = node[part]
        where.append(part)
    return config


# ---------------------------------------------------------------------------------------------- the dict form
DEFAULTS = {**EvalConfig(task="-").to_dict(), "task": None}
"""Every config key with its default (the JSON form of `EvalConfig`'s defaults; `task` has none)."""


def load_config(path) -> dict:
    """The JSON config at `path` merged onto `DEFAULTS` and validated: `EvalConfig.load(path).to_dict()`."""
    return EvalConfig.load(path).to_dict()


def merge_config(raw: dict) -> dict:
    """`DEFAULTS` with `raw`'s keys on top (`figures` merged key by key); unknown keys -> ValueError."""
    known = list(DEFAULTS)
    unknown = sorted(set(raw) - set(known))
    if unknown:
        raise ValueError(f"unknown eval config key(s) {', '.join(map(repr, unknown))}; known: {', '.join(known)}")
    config = copy.deepcopy(DEFAULTS)
    for key, value in raw.items():
        if key == "figures" and isinstance(value, dict):
            bad = sorted(set(value) - set(DEFAULTS["figures"]))
            if bad:
                raise ValueError(f"unknown figures key(s) {', '.join(map(repr, bad))}; known: "
                                 f"{', '.join(DEFAULTS['figures'])}")
            config["figures"].update(copy.deepcopy(value))
        else:
            config[key] = copy.deepcopy(value)
    return config


def validate_config(config: dict) -> dict:
    """Check a merged config dict (ValueError naming the offending key); returns it."""
    EvalConfig.from_dict(config)
    return config


def apply_override(config: dict, dotted: str, text: str) -> dict:
    """A copy of the config dict `config` with `dotted` set from `text` (`EvalConfig.override`), validated."""
    return validate_config(_override_dict(config, dotted, text))
