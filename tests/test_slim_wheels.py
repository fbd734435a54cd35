"""experiments/gpu/slim_wheels.py: the carried wheels lose mujoco's experimental/ and mjx's test_data/ folders and
their RECORD lines, keep everything else byte for byte, and a second run changes nothing."""

import pathlib
import subprocess
import sys
import zipfile

SCRIPT = pathlib.Path(__file__).resolve().parents[1] / "experiments" / "gpu" / "slim_wheels.py"


def make_wheel(path, files):
    with zipfile.ZipFile(path, "w") as wheel:
        for name, data in files.items():
            wheel.writestr(name, data)


def test_slim_wheels_drops_only_the_unused_folders(tmp_path):
    record = "mujoco/__init__.py,sha256=a,1\nmujoco/experimental/studio.so,sha256=b,2\nmujoco/mjx/test_data/x.stl,,\n"
    make_wheel(tmp_path / "mujoco-1-py3-none-any.whl", {
        "mujoco/__init__.py": "import mujoco._structs\n", "mujoco/experimental/studio.so": b"\0" * 1000,
        "mujoco/mjx/test_data/x.stl": "mesh", "mujoco/mjx/_src/io.py": "pass\n",
        "mujoco-1.dist-info/RECORD": record})
    make_wheel(tmp_path / "brax-1-py3-none-any.whl", {"brax/envs/hopper.py": "pass\n"})
    brax_before = (tmp_path / "brax-1-py3-none-any.whl").read_bytes()
    done = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path)], capture_output=True, text=True, check=True)
    assert "(2 entries dropped)" in done.stdout and "(0 entries dropped)" in done.stdout
    with zipfile.ZipFile(tmp_path / "mujoco-1-py3-none-any.whl") as wheel:
        assert sorted(wheel.namelist()) == ["mujoco-1.dist-info/RECORD", "mujoco/__init__.py", "mujoco/mjx/_src/io.py"]
        assert wheel.read("mujoco/__init__.py") == b"import mujoco._structs\n"
        assert wheel.read("mujoco-1.dist-info/RECORD") == b"mujoco/__init__.py,sha256=a,1\n"
    assert (tmp_path / "brax-1-py3-none-any.whl").read_bytes() == brax_before  # untouched: nothing to drop
    assert not list(tmp_path.glob("*.partial"))
    again = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path)], capture_output=True, text=True, check=True)
    assert again.stdout.count("(0 entries dropped)") == 2


def test_slim_wheels_refuses_a_folder_without_wheels(tmp_path):
    done = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path)], capture_output=True, text=True)
    assert done.returncode != 0 and "no *.whl in" in done.stderr
