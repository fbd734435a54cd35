"""What of a suite's benchmark has landed in experiments/results/<task>/, for experiments/gpu/benchmark.sh.

Reads JSON only (no jax), so planning a queue entry costs a fraction of a second. A row of results.json has landed
when the runner finished it with the eval config's settings (`fit.<name>`, as the runner compares them on resume)
or recorded it as failed; a phase other than eval has landed when its <phase>.json is there (benchmark.py writes it
when the phase is complete).

    python3 experiments/gpu/landed.py left TASK PHASES [ESTIMATORS]
        the phases of PHASES (comma list) not landed, space-separated: eval while an estimator of ESTIMATORS
        (comma list; default the eval config's list) has not landed
    python3 experiments/gpu/landed.py seed-eval TASK ESTIMATORS DEST
        writes DEST, the landed results.json for the eval phase to resume from, and prints the estimator list
        (JSON) to run it with: the landed rows and ESTIMATORS, in the eval config's order. An estimator whose
        denoiser one still to run reuses (`fit.<name>.diffusion` naming it: DWM on STITCH-OPE's model) is listed
        too and its row left out of DEST, so that it runs again and trains that denoiser in the same run
    python3 experiments/gpu/landed.py covers TASK RESULTS
        exit 0 when RESULTS (a results.json) holds every row that has landed, else 1
"""

import json
import pathlib
import sys

RESULTS_ROOT = pathlib.Path("experiments/results")
CONFIGS = pathlib.Path("stitch_jax/configs/eval")
RUN_KEYS = ("task", "seed", "trials", "top_k", "dataset_transitions", "dataset_seed")
"""The runner's settings shared by every estimator of a run (stitch_jax.runner.RUN_KEYS)."""


def eval_config(task: str) -> dict:
    return json.loads((CONFIGS / f"{task}.json").read_text())


def names_arg(text: str, config: dict) -> list:
    names = [n.strip() for n in text.split(",") if n.strip()] if text else list(config["estimators"])
    unknown = [n for n in names if n not in config["estimators"]]
    if unknown:
        raise SystemExit(f"landed.py: {', '.join(unknown)} not in the {config['task']} eval config's estimators "
                         f"{config['estimators']}")
    return names


def landed_results(task: str, config: dict) -> dict | None:
    """The landed results.json of `task`, or None when there is none or it is of other run settings."""
    path = RESULTS_ROOT / task / "results.json"
    if not path.exists():
        return None
    results = json.loads(path.read_text())
    if any(key in config and results["config"].get(key) != config[key] for key in RUN_KEYS):
        print(f"landed.py: {path} has other run settings than the eval config; nothing of it is kept",
              file=sys.stderr)
        return None
    return results


def landed_rows(results: dict | None, config: dict) -> set:
    if results is None:
        return set()
    finished = {name for name, record in results["estimators"].items()
                if record.get("settings") == config["fit"].get(name, {})}
    return finished | set(results.get("failed", {}))


def left(task: str, phases: str, names: str = "") -> list:
    config = eval_config(task)
    out = []
    for phase in phases.split(","):
        if phase == "eval":
            done = landed_rows(landed_results(task, config), config)
            if any(name not in done for name in names_arg(names, config)):
                out.append(phase)
        elif not (RESULTS_ROOT / task / f"{phase}.json").exists():
            out.append(phase)
    return out


def seed_eval(task: str, names: str, dest: str) -> list:
    config = eval_config(task)
    results = landed_results(task, config)
    done = landed_rows(results, config)
    wanted = names_arg(names, config)
    to_run = [name for name in wanted if name not in done]
    redo = {config["fit"].get(name, {}).get("diffusion") for name in to_run}
    keep = done - redo
    if results is not None:
        seed = {**results, "estimators": {n: r for n, r in results["estimators"].items() if n in keep},
                "failed": {n: e for n, e in results.get("failed", {}).items() if n in keep}}
        pathlib.Path(dest).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(dest).write_text(json.dumps(seed, indent=1))
    return [name for name in config["estimators"] if name in done or name in wanted or name in redo]


def covers(task: str, path: str) -> bool:
    config = eval_config(task)
    landed = landed_rows(landed_results(task, config), config)
    mine = json.loads(pathlib.Path(path).read_text())
    return landed <= set(mine["estimators"]) | set(mine.get("failed", {}))


def main(argv):
    if len(argv) >= 3 and argv[0] == "left":
        print(" ".join(left(*argv[1:4])))
    elif len(argv) == 4 and argv[0] == "seed-eval":
        print(json.dumps(seed_eval(*argv[1:])))
    elif len(argv) == 3 and argv[0] == "covers":
        return 0 if covers(*argv[1:]) else 1
    else:
        raise SystemExit(__doc__)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
