"""One table of settings measured over several denoiser seeds: mean ± SE over seeds and the paired difference
against a base setting, from the run directories of `experiments/sweeps/switch_sweep.py` (or `python -m stitch_jax
evaluate`) named `<setting>_s<seed>`:

    python experiments/sweeps/seed_table.py runs/cpu --base base --out experiments/results/diagnosis/hopper_cpu.md

Every `results.json` under the root is read; each (setting, seed) contributes its per-trial-mean metrics of every
estimator it ran (a setting's own STITCH-OPE row is named by the setting; the other estimators' rows by their
names, so the baselines that a `base` run fitted appear once per seed). The base's seeds pair the differences:
Δ = setting − base on the same seed, mean ± SE over the seeds both have. Seconds are the mean over seeds of
fit / compile / estimate. `--json` writes the same numbers as JSON.
"""

import argparse
import json
import math
import pathlib
import re

METRICS = (("log_rmse", "Log-RMSE ↓"), ("spearman", "Spearman ↑"), ("regret_at_1", "Regret@1 ↓"))
RUN_NAME = re.compile(r"^(?P<setting>.+)_s(?P<seed>\d+)$")


def mean_se(values) -> tuple:
    """(mean, standard error over the values; nan for one value)."""
    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return mean, math.nan
    var = sum((v - mean) ** 2 for v in values) / (n - 1)
    return mean, math.sqrt(var / n)


def collect(root: pathlib.Path) -> dict:
    """{row name: {seed: {metric: value, "seconds": (fit, compile, estimate)}}} from every `<setting>_s<seed>`."""
    rows: dict = {}
    for path in sorted(root.glob("*/results.json")):
        match = RUN_NAME.match(path.parent.name)
        if not match:
            continue
        setting, seed = match["setting"], int(match["seed"])
        for name, record in json.loads(path.read_text())["estimators"].items():
            row = setting if name == "stitch" else name
            values = {key: record["metrics"][key]["mean"] for key, _ in METRICS}
            values["seconds"] = (record.get("fit_s", math.nan), record.get("compile_s", math.nan),
                                 record.get("estimate_s", math.nan))
            rows.setdefault(row, {})[seed] = values
    return rows


def summarise(rows: dict, base: str) -> list:
    """One dict per row: per-seed Log-RMSE, mean ± SE over seeds per metric, paired Δ Log-RMSE vs `base`."""
    out = []
    for name, seeds in rows.items():
        entry = {"setting": name, "seeds": sorted(seeds),
                 "log_rmse_per_seed": [seeds[s]["log_rmse"] for s in sorted(seeds)]}
        for key, _ in METRICS:
            entry[key] = mean_se([seeds[s][key] for s in sorted(seeds)])
        entry["seconds"] = tuple(sum(seeds[s]["seconds"][i] for s in seeds) / len(seeds) for i in range(3))
        paired = [seeds[s]["log_rmse"] - rows[base][s]["log_rmse"] for s in sorted(seeds)
                  if base in rows and s in rows[base]]
        entry["delta_log_rmse"] = mean_se(paired) if paired and name != base else None
        out.append(entry)
    return out


def _pm(pair) -> str:
    mean, se = pair
    return f"{mean:.3f}" if math.isnan(se) else f"{mean:.3f} ± {se:.3f}"


def markdown(entries: list, base: str) -> str:
    head = ("| setting | seeds | Log-RMSE per seed | " + " | ".join(label for _, label in METRICS)
            + f" | Δ Log-RMSE vs {base} (paired) | fit / compile / estimate s |")
    lines = [head, "|" + "---|" * (len(METRICS) + 5)]
    for e in entries:
        delta = "–" if e["delta_log_rmse"] is None else _pm(e["delta_log_rmse"])
        per_seed = " / ".join(f"{v:.3f}" for v in e["log_rmse_per_seed"])
        seconds = " / ".join(f"{s:.0f}" for s in e["seconds"])
        lines.append(f"| {e['setting']} | {','.join(map(str, e['seeds']))} | {per_seed} | "
                     + " | ".join(_pm(e[key]) for key, _ in METRICS) + f" | {delta} | {seconds} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("root", type=pathlib.Path, help="folder holding <setting>_s<seed>/results.json run directories")
    p.add_argument("--base", default="base", help="the setting the differences are paired against")
    p.add_argument("--out", type=pathlib.Path, help="write the markdown table here (default: print it)")
    p.add_argument("--json", type=pathlib.Path, help="also write the numbers as JSON")
    args = p.parse_args(argv)
    rows = collect(args.root)
    if not rows:
        raise SystemExit(f"no <setting>_s<seed>/results.json under {args.root}")
    entries = summarise(rows, args.base)
    table = markdown(entries, args.base)
    if args.out:
        args.out.write_text(table)
    else:
        print(table, end="")
    if args.json:
        args.json.write_text(json.dumps(entries, indent=1) + "\n")


if __name__ == "__main__":
    main()
