"""The evaluation runner: one suite, one shared oracle, the same data, horizon and γ for every estimator.

`run_evaluation(config, run_dir)` loads the suite of `config.task`, regenerates its behavior dataset once, and for
each selected estimator: fits it (`build_estimator`: `Cls.fit(data, suite.policy, key, task=, behavior=,
horizon=, gamma=, progress=, **config.fit[name])`), compiles and runs `estimate` on every target policy for
`trials` trials, and scores the estimates against the suite's oracle (`stitch_jax.metrics.summarize`). After each
estimator it rewrites

    run_dir/results.json   per-policy per-trial estimates, metrics, fit / compile / estimate seconds and the device
                           that measured them, settings, versions, device, skipped estimators
    run_dir/results.md     one row per estimator: Log-RMSE, Spearman, Regret@1 (mean ± SE over trials; the best
                           of each column in bold, whichever estimator it is), then the per-policy means
    run_dir/figures/       scatter_<name>.png (estimate vs oracle, y = x) and, for estimators with a
                           `rollouts(target_params, key)` method, rollouts_<name>.png (generated beside real
                           rollouts of the same target policy)

so a run cut short keeps what finished; `resume=True` skips estimators already finished with the same settings,
and a denoiser trained here resumes from its checkpoint under `run_dir/<name>/denoiser`. With `jobs` > 1 the
estimators run in worker processes with the same keys, hence the same estimates (`execution`).

Config: `EvalConfig` (JSON fields, `--set` overrides; `config`). Fit keywords are JSON, converted for every
estimator where they name a model: `diffusion` as a DiffusionConfig JSON, the user's path or a shipped one by name
(`denoisers/<name>.json`; trained here, resumable; `diffusion_overrides` replaces fields), or as a trained run
directory (loaded), or the name of an estimator earlier in the run whose denoiser is reused (e.g. DWM on STITCH's
window model: `"diffusion": "stitch"`, jobs 1 only); `guidance` as a dict of GuidanceConfig fields and `sampler` as
a dict of SamplerConfig fields (e.g. `{"method": "ddim", "steps": 8}`). `preset` (e.g. `"original"`,
`stitch_jax.estimators.stitch_preset`) is passed on to the estimator's fit, and its DiffusionConfig fields are set in
a denoiser trained here from a config path; a field that the config file, `diffusion_overrides`, `guidance` or
`sampler` names with another value than the preset's is a ValueError.

Modules: `config` (EvalConfig and the `--set` grammar), `build` (estimator classes from the estimator table,
keys, denoisers, `build_estimator`), `results` (results dict, provenance, results.json / .md, tables),
`execution` (`run_evaluation`: sequential, parallel workers, resume, figures). Every public name is here.
"""

from stitch_jax.runner.build import (PURPOSE, EstimatorUnavailable, build_estimator, cached_dataset, config_dataset,
                                     dataset_key, diffusion_config, estimator_classes, estimator_key, fit_keywords,
                                     horizon_keywords, resolve_estimator, trained_denoiser)
from stitch_jax.runner.config import (DEFAULTS, ESTIMATOR_NAMES, RUN_KEYS, EvalConfig, FigureSettings,
                                      apply_override, as_eval_config, load_config, merge_config, parse_value,
                                      split_assignment, validate_config)
from stitch_jax.runner.execution import (LONGEST_FIRST, SINGLE_THREADED_XLA, clear_run, has_rollouts,
                                         run_estimator, run_evaluation, start_order)
from stitch_jax.runner.results import (FIGURES, METRICS, RESULTS_JSON, RESULTS_MD, best_rows, device, format_stat,
                                       new_results, per_policy_table, print_summary, results_table, versions,
                                       write_atomic, write_results)

__all__ = [
    "PURPOSE", "EstimatorUnavailable", "build_estimator", "cached_dataset", "config_dataset", "dataset_key",
    "diffusion_config", "estimator_classes", "estimator_key", "fit_keywords", "horizon_keywords", "resolve_estimator",
    "trained_denoiser",
    "DEFAULTS", "ESTIMATOR_NAMES", "RUN_KEYS", "EvalConfig", "FigureSettings", "apply_override", "as_eval_config",
    "load_config", "merge_config", "parse_value", "split_assignment", "validate_config",
    "LONGEST_FIRST", "SINGLE_THREADED_XLA", "clear_run", "has_rollouts", "run_estimator", "run_evaluation",
    "start_order",
    "FIGURES", "METRICS", "RESULTS_JSON", "RESULTS_MD", "best_rows", "device", "format_stat", "new_results",
    "per_policy_table", "print_summary", "results_table", "versions", "write_atomic", "write_results",
]
