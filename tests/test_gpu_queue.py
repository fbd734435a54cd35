"""The GPU measurement queue (experiments/gpu/): the CPU dry run of every entry of QUEUE.md, which must check out,
and fail for the typos it is there to catch; the driver's choice of entries, its manifest and the device's file
limits, on fake entries; the shared shell library's time limits and packing; and what landed.py counts as
landed. The module is one xdist group: its dry runs start many processes, on one worker."""

import json
import os
import pathlib
import re
import subprocess
import sys
import tarfile

import pytest
from experiment_scripts import load_script

pytestmark = pytest.mark.xdist_group("test_gpu_queue")
ROOT = pathlib.Path(__file__).resolve().parents[1]
GPU = ROOT / "experiments" / "gpu"
ENV = {**os.environ, "PATH": f"{pathlib.Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}


def run_queue(out, seconds, *entries, dry, queue=None, timeout=300):
    env = {**ENV, "DRY": "1" if dry else "0", **({"QUEUE": str(queue)} if queue else {})}
    done = subprocess.run(["bash", str(GPU / "run_queue.sh"), str(out), str(seconds), *entries], env=env,
                          capture_output=True, text=True, timeout=timeout)
    manifest = json.loads((out / "manifest.json").read_text())
    return done, manifest


def queue_names(path=GPU / "QUEUE.md"):
    return re.findall(r"^```queue\nname: (\S+)$", path.read_text(), flags=re.M)


@pytest.fixture(scope="module")
def dry_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("dry")
    return (out, *run_queue(out, 0, dry=True))


def test_dry_run_checks_every_entry_of_the_queue(dry_run):
    out, done, manifest = dry_run
    log = (out / "queue.log").read_text()
    assert done.returncode == 0, done.stdout + done.stderr + log
    names = queue_names()
    assert len(names) == (GPU / "QUEUE.md").read_text().count("```queue")
    assert [e["entry"] for e in manifest["entries"]] == names
    assert all(e["status"] == "ran" and e["rc"] == 0 and e["left"] not in ("", "none") for e in manifest["entries"])
    checked = re.search(r"(\d+) of (\d+) commands check out", manifest["check"])
    assert checked and checked[1] == checked[2] and int(checked[2]) >= len(names)
    assert set(re.findall(r"^ok (\S+) / ", log, flags=re.M)) == set(names)
    files = sorted(p.name for p in out.iterdir())  # the device's limits: at most 8 plain files, plain names
    assert len(files) <= 8 and ("more_entries.tar" in files) == (len(names) > 6)
    assert all(re.fullmatch(r"[A-Za-z0-9._-]+", f) and (out / f).is_file() for f in files)


def test_dry_run_fails_on_typos(tmp_path):
    """A misspelt fit keyword, an unknown option of a script and a misspelt shell variable each fail the dry run;
    a correct entry beside them checks out."""
    entries = {
        "good": 'bash experiments/gpu/sweep.sh "$OUT" "$LIMIT" hopper t "a|fit.stitch.score_mode=\\"reference\\""',
        "bad_keyword": 'bash experiments/gpu/sweep.sh "$OUT" "$LIMIT" hopper t "b|fit.stitch.score_mod=\\"reference\\""',
        "bad_option": 'BENCH_ARGS="--bogus 128" bash experiments/gpu/benchmark.sh "$OUT" "$LIMIT" hopper ablations',
        "bad_variable": 'bash experiments/gpu/sweep.sh "$OUT" "$LIMT" hopper t "c"',
    }
    queue = tmp_path / "QUEUE.md"
    queue.write_text("".join(f"```queue\nname: {n}\nseconds: 60\nrun: {r}\n```\n" for n, r in entries.items()))
    done, manifest = run_queue(tmp_path / "out", 0, dry=True, queue=queue)
    log = (tmp_path / "out" / "queue.log").read_text()
    assert done.returncode == 1
    status = {e["entry"]: e["status"] for e in manifest["entries"]}
    assert status == {"good": "ran", "bad_keyword": "ran", "bad_option": "ran", "bad_variable": "plan failed"}
    assert re.search(r"^ok good / sweep", log, flags=re.M)
    assert re.search(r"^FAILED bad_keyword / sweep: ValueError: fit.stitch: StitchOPE.fit takes no keyword score_mod",
                     log, flags=re.M)
    assert re.search(r"^FAILED bad_option / benchmark: SystemExit: 2", log, flags=re.M)
    assert "1 of 3 commands check out" in manifest["check"]


FAKE = ('[ "${{PLAN:-0}}" = 1 ] && {{ echo "left: {left}"; exit 0; }}; {make}')


def test_driver_runs_what_fits_and_keeps_the_file_limits(tmp_path):
    """Entries in queue order: one that is done is skipped, one longer than what is left is passed over for a
    later, shorter one; each runs with its name, limit and OUT; past 8 files the last models are dropped, and a
    file with a bad name is removed."""
    make = ': > "$OUT/$QUEUE_ENTRY.tgz"; for i in 1 2 3 4; do : > "$OUT/$QUEUE_ENTRY.$i.model.tgz"; done; ' \
           'echo "$LIMIT" > "$OUT/$QUEUE_ENTRY.limit"'
    entries = [("first", 20, FAKE.format(left="a b", make=make)),
               ("done", 20, FAKE.format(left="none", make="exit 9")),
               ("too_long", 500, FAKE.format(left="c", make="exit 9")),
               ("fails", 10, FAKE.format(left="d", make=': > "$OUT/bad name"; exit 4')),
               ("last", 30, FAKE.format(left="e", make=make))]
    queue = tmp_path / "QUEUE.md"
    queue.write_text("".join(f"```queue\nname: {n}\nseconds: {s}\nrun: {r}\n```\n" for n, s, r in entries))
    done, manifest = run_queue(tmp_path / "out", 120, dry=False, queue=queue, timeout=60)
    assert done.returncode == 1  # "fails" exited 4
    rows = {e["entry"]: e for e in manifest["entries"]}
    assert {n: r["status"] for n, r in rows.items()} == {"first": "ran", "done": "done", "too_long": "no time",
                                                         "fails": "ran", "last": "ran"}
    assert (rows["first"]["rc"], rows["fails"]["rc"], rows["first"]["left"]) == (0, 4, "a b")
    assert (tmp_path / "out" / "first.limit").read_text().strip() == "20"
    files = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert files == ["first.1.model.tgz", "first.2.model.tgz", "first.limit", "first.tgz", "last.limit", "last.tgz",
                     "manifest.json", "queue.log"]
    assert "bad name (not a plain file with a plain name)" in manifest["dropped"]
    assert sum("over the 8-file limit" in d for d in manifest["dropped"]) == 6


def lib(script, tmp_path, **env):
    return subprocess.run(["bash", "-c", f"source {GPU / 'lib.sh'}; {script}"], cwd=tmp_path, capture_output=True,
                          text=True, timeout=60, env={**ENV, "DRY": "0", "LOG_DIR": str(tmp_path), **env})


def test_step_is_limited_by_the_budget_and_skipped_without_time(tmp_path):
    done = lib('budget_start 3; step slow 100 sleep 20; echo "status $STEP_RC"; step late 100 true; '
               'echo "status $STEP_RC"', tmp_path, MIN_STEP_S="2")  # whole seconds: the limit is 2 or 3
    assert re.findall(r"^status (\d+)$", done.stdout, flags=re.M) == ["124", "75"], done.stdout + done.stderr
    assert re.search(r"== slow \(.*limit [23] s\)", done.stdout) and "== late skipped" in done.stdout
    done = lib('budget_start 100; QUEUE_DEADLINE=$(( $(date +%s) + 6 )) budget_start 100; step capped 50 true',
               tmp_path, MIN_STEP_S="1")
    assert re.search(r"limit [456] s", done.stdout), done.stdout


def test_pack_keeps_repository_paths_and_the_size_limit(tmp_path):
    (tmp_path / "results" / "a").mkdir(parents=True)
    (tmp_path / "results" / "a" / "x.json").write_text("{}")
    (tmp_path / "big").write_bytes(os.urandom(4000))
    done = lib('pack small.tgz results/a missing; echo "status $?"; pack none.tgz missing; echo "status $?"; '
               'MAX_FILE_BYTES=1000 pack big.tgz big; echo "status $?"', tmp_path)
    assert re.findall(r"^status (\d+)$", done.stdout, flags=re.M) == ["0", "1", "1"], done.stdout + done.stderr
    with tarfile.open(tmp_path / "small.tgz") as tar:
        assert tar.getnames() == ["results/a", "results/a/x.json"]
    assert not (tmp_path / "none.tgz").exists() and not (tmp_path / "big.tgz").exists()


def landed_module(tmp_path, monkeypatch):
    landed = load_script("gpu/landed.py")
    monkeypatch.setattr(landed, "RESULTS_ROOT", tmp_path)
    return landed


def test_landed_rows_and_the_eval_seed(tmp_path, monkeypatch):
    """A row with the config's settings or a failed one has landed, one with other settings has not; DWM still to
    run takes STITCH-OPE out of the seed (it retrains the denoiser DWM reuses) but keeps it in the list."""
    landed = landed_module(tmp_path, monkeypatch)
    config = landed.eval_config("hopper")
    results = {"config": {k: config.get(k) for k in ("task", "seed", "trials", "top_k")},
               "estimators": {"stitch": {"settings": config["fit"]["stitch"]},
                              "naive": {"settings": {"other": 1}}, "fqe": {"settings": config["fit"]["fqe"]}},
               "failed": {"pdis": "ValueError: non-finite"}}
    (tmp_path / "hopper").mkdir()
    (tmp_path / "hopper" / "results.json").write_text(json.dumps(results))
    assert landed.left("hopper", "eval,ablations", "stitch,fqe,pdis") == ["ablations"]
    assert landed.left("hopper", "eval", "naive") == ["eval"]
    names = landed.seed_eval("hopper", "dwm", str(tmp_path / "seed.json"))
    assert names == ["stitch", "pdis", "fqe", "dwm"]
    seed = json.loads((tmp_path / "seed.json").read_text())
    assert set(seed["estimators"]) == {"fqe"} and set(seed["failed"]) == {"pdis"}
    assert not landed.covers("hopper", str(tmp_path / "seed.json"))
    seed["estimators"]["stitch"] = {}
    (tmp_path / "seed.json").write_text(json.dumps(seed))
    assert landed.covers("hopper", str(tmp_path / "seed.json"))
    (tmp_path / "hopper" / "results.json").write_text(json.dumps({**results, "config": {"trials": 2}}))
    assert landed.left("hopper", "eval", "fqe") == ["eval"]  # other run settings: nothing of it is kept
