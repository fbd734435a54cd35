"""Per target, generated against real rollouts of the same policy: termination, rollout length, forward velocity
and reward per step, from a `diagnose.py` output directory.

    PYTHONPATH=. python experiments/diagnosis/gait_table.py experiments/results/diagnosis/hopper_cpu_s1

Reads `summary.json` (values, terminated fractions, mean lengths) and `arrays.npz` (`gen_mean` / `real_mean`
[P, T, S+A]: the mean row over the rollouts alive at step t; `gen_alive` / `real_alive` [P, T]: the fraction
alive; `gen_reward` / `real_reward` [P, T]: the mean reward over all rollouts, 0 once ended). Forward velocity is the
observation's qvel[0] (brax's [qpos[1:], qvel] layout: hopper 5, walker2d 8, halfcheetah 8), averaged over the
alive rows of the first `--steps` steps (default 200: γ = 0.99 gives those steps 87 % of a long rollout's weight);
reward per alive step likewise. Writes `gait.md` and `gait.json` beside the inputs.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

FORWARD_VELOCITY = {"hopper": 5, "walker2d": 8, "halfcheetah": 8}
"""Index of qvel[0] in the brax observation [qpos[1:], qvel]."""


def alive_weighted(values, alive, steps: int) -> np.ndarray:
    """`[P, T]` per-step means over alive rollouts and `[P, T]` alive fractions -> `[P]` means over the alive rows of
    the first `steps` steps (NaN for a target with no alive row there)."""
    v, w = values[:, :steps], alive[:, :steps]
    total = w.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, (np.nan_to_num(v) * w).sum(1) / total, np.nan)


def gait_rows(summary: dict, arrays, steps: int) -> list[dict]:
    task = summary["task"]
    if task not in FORWARD_VELOCITY:
        raise ValueError(f"no forward-velocity index for task {task!r}; known: {', '.join(FORWARD_VELOCITY)}")
    i = FORWARD_VELOCITY[task]
    if steps < 1:
        raise ValueError(f"--steps must be >= 1, got {steps}")
    vel = {who: alive_weighted(arrays[f"{who}_mean"][..., i], arrays[f"{who}_alive"], steps) for who in ("gen", "real")}
    # gen_reward / real_reward average over every rollout (0 once ended): divide by the alive fraction per step
    per_step = {}
    for who in ("gen", "real"):
        alive = arrays[f"{who}_alive"]
        with np.errstate(invalid="ignore", divide="ignore"):
            per_alive = np.where(alive > 0, arrays[f"{who}_reward"] / alive, np.nan)
        per_step[who] = alive_weighted(per_alive, alive, steps)
    rows = []
    for p, t in enumerate(summary["targets"]):
        rows.append({"target": t["target"], "oracle": t["oracle"], "generated": t["estimate"], "real": t["real_value"],
                     "terminated_gen": t["terminated_gen"], "terminated_real": t["terminated_real"],
                     "length_gen": t["length_gen_mean"], "length_real": t["length_real_mean"],
                     "velocity_gen": float(vel["gen"][p]), "velocity_real": float(vel["real"][p]),
                     "reward_per_step_gen": float(per_step["gen"][p]),
                     "reward_per_step_real": float(per_step["real"][p])})
    return rows


def markdown(rows: list[dict], task: str, steps: int) -> str:
    lines = [f"# {task}: generated vs real rollouts per target", "",
             f"Terminated: fraction of rollouts that end before the horizon. Forward velocity and reward per step: "
             f"means over the alive rows of the first {steps} steps.", "",
             "| target | oracle | generated | real | terminated gen / real | length gen / real | "
             "forward velocity gen / real | reward per step gen / real |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['target']} | {r['oracle']:.1f} | {r['generated']:.1f} | {r['real']:.1f} | "
                     f"{r['terminated_gen']:.2f} / {r['terminated_real']:.2f} | {r['length_gen']:.0f} / "
                     f"{r['length_real']:.0f} | {r['velocity_gen']:.2f} / {r['velocity_real']:.2f} | "
                     f"{r['reward_per_step_gen']:.2f} / {r['reward_per_step_real']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("diagnosis", help="a diagnose.py output directory (summary.json, arrays.npz)")
    parser.add_argument("--steps", type=int, default=200, help="steps averaged for velocity and reward (default 200)")
    args = parser.parse_args(argv)
    out = pathlib.Path(args.diagnosis)
    for name in ("summary.json", "arrays.npz"):
        if not (out / name).is_file():
            parser.error(f"{out / name} not found: give a diagnose.py output directory")
    summary = json.loads((out / "summary.json").read_text())
    with np.load(out / "arrays.npz") as arrays:
        rows = gait_rows(summary, dict(arrays), args.steps)
    (out / "gait.json").write_text(json.dumps({"steps": args.steps, "targets": rows}, indent=1))
    text = markdown(rows, summary["task"], args.steps)
    (out / "gait.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
