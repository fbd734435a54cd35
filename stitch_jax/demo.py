"""`make demo`: STITCH-OPE and every baseline on the committed pendulum suite, on CPU, through the runner.

The settings are the shipped `eval/pendulum.json` (the same as `make eval TASK=pendulum`); the run goes to
`runs/demo` (started afresh unless resumed), and the results table and the figures' location are printed.
"""

from stitch_jax import paths

DEMO_CONFIG = paths.EVAL_CONFIGS / "pendulum.json"


def run_demo(out="runs/demo", *, overrides=(), resume: bool = False, progress: bool = True) -> dict:
    """Evaluate every estimator of the demo config on pendulum into `out`; print the table. Returns the results.

    overrides: `(dotted key, value text)` pairs applied with `EvalConfig.override`. Estimators not implemented in
    this checkout are skipped with a note.
    """
    from stitch_jax import runner

    config = runner.EvalConfig.load(DEMO_CONFIG)
    for key, text in overrides:
        config = config.override(key, text)
    state = runner.run_evaluation(config, out, resume=resume, overwrite=True, progress=progress)
    runner.print_summary(state, out)
    return state
